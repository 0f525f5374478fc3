"""Reading (and, for sample data and tests, writing) ROS 2 recordings in MCAP without a ROS install.

Messages are decoded from the schemas stored inside the file (mcap-ros2-support) and read one at
a time in file order, so memory is bounded by the extracted streams, not by the file.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

from pipelines.errors import PdxError, input_error

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64_ARRAY = "std_msgs/msg/Float64MultiArray"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_SEP = "=" * 80 + "\n"
MSGDEFS = {
    JOINT_STATE: "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    + _SEP
    + _HEADER
    + _SEP
    + _TIME,
    POSE_STAMPED: "std_msgs/Header header\ngeometry_msgs/Pose pose\n"
    + _SEP
    + _HEADER
    + _SEP
    + _TIME
    + _SEP
    + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
    + _SEP
    + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    + _SEP
    + "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    FLOAT64_ARRAY: "std_msgs/MultiArrayLayout layout\nfloat64[] data\n"
    + _SEP
    + "MSG: std_msgs/MultiArrayLayout\nstd_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n"
    + _SEP
    + "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n",
}


def normalise_type(name: str) -> str:
    """``sensor_msgs/JointState`` and ``sensor_msgs/msg/JointState`` name the same type."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) in (2, 3) else name


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    type: str
    count: int
    rate_hz: float


def list_topics(path: Path) -> list[TopicInfo]:
    """Every topic of a recording with its type, message count and mean rate (log time)."""
    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    for schema, channel, message in _iter_raw(path):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        types[channel.topic] = normalise_type(schema.name) if schema else "(no schema)"
        first.setdefault(channel.topic, message.log_time)
        last[channel.topic] = message.log_time
    out = []
    for topic in sorted(counts):
        span = (last[topic] - first[topic]) * 1e-9
        rate = (counts[topic] - 1) / span if span > 0 else 0.0
        out.append(TopicInfo(topic, types[topic], counts[topic], rate))
    return out


def _open(path: Path):
    if not path.is_file():
        raise input_error(path, "no such recording")
    return path.open("rb")


def _read(path: Path, items: Callable[[Any], Iterator[Any]]) -> Iterator[Any]:
    """What ``items(reader)`` yields from the recording; a damaged file is a PdxError saying how many messages
    were readable."""
    n = 0
    with _open(path) as f:
        try:
            for item in items(make_reader(f, decoder_factories=[DecoderFactory()])):
                n += 1
                yield item
        except PdxError:
            raise
        except Exception as exc:  # mcap raises many types on damaged files
            raise input_error(
                path, f"truncated or corrupt MCAP ({type(exc).__name__}: {exc}); {n} messages were readable"
            ) from None


def _iter_raw(path: Path) -> Iterator[tuple[Any, Any, Any]]:
    return _read(path, lambda reader: reader.iter_messages(log_time_order=False))


def _decoded_messages(path: Path, topics: list[str], log_time_order: bool) -> Iterator[tuple[str, str, int, Any]]:
    """(type, topic, log time in ns, decoded message) of the messages on ``topics``."""
    items = _read(path, lambda reader: reader.iter_decoded_messages(topics=topics, log_time_order=log_time_order))
    for schema, channel, message, decoded in items:
        yield normalise_type(schema.name) if schema else "(no schema)", channel.topic, message.log_time, decoded


@dataclass
class RawStream:
    """Samples of one topic: times (seconds), values (N, D) and, for JointState, names."""

    topic: str
    type: str
    t: list[float] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)
    names: list[str] | None = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.t, dtype=np.float64), np.asarray(self.values, dtype=np.float64)


def _stamp(msg: Any, log_time_ns: int) -> float:
    header = getattr(msg, "header", None)
    if header is not None:
        sec, nsec = header.stamp.sec, header.stamp.nanosec
        if sec or nsec:
            return sec + nsec * 1e-9
    return log_time_ns * 1e-9


def _wrong_type(path: Path, topic: str, found: str, accepted: tuple[str, ...], role: str) -> PdxError:
    expected = " or ".join(accepted)
    return input_error(path, f"topic {topic} has type {found}, expected {expected} for the {role.split(':')[0]}")


def read_streams(path: Path, roles: dict[str, tuple[str, tuple[str, ...]]]) -> dict[str, RawStream]:
    """Extract the topics named by ``roles`` (role -> (topic, accepted types)).

    Missing topics, wrong types, changing joint-name lists and non-finite values are PdxErrors.
    """
    wanted: dict[str, list[tuple[str, tuple[str, ...]]]] = {}
    for role, (topic, accepted) in roles.items():
        wanted.setdefault(topic, []).append((role, accepted))
    streams: dict[str, RawStream] = {}
    for msg_type, topic, log_time, decoded in _decoded_messages(path, list(wanted), log_time_order=False):
        for role, accepted in wanted[topic]:
            if msg_type not in accepted:
                raise _wrong_type(path, topic, msg_type, accepted, role)
            stream = streams.setdefault(role, RawStream(topic=topic, type=msg_type))
            _append(stream, decoded, log_time, path)
    missing = [f"{topic} ({role})" for role, (topic, _) in roles.items() if role not in streams]
    if missing:
        present = ", ".join(f"{t.topic} [{t.type}]" for t in list_topics(path)) or "none"
        raise input_error(path, f"missing topic {', '.join(missing)}; topics present: {present}")
    return streams


def message_values(msg_type: str, msg: Any) -> tuple[np.ndarray, list[str] | None]:
    """The values of a decoded message: JointState positions (with their names), PoseStamped as
    (x, y, z, qx, qy, qz, qw), Float64MultiArray data."""
    if msg_type == JOINT_STATE and hasattr(msg, "position"):
        return np.asarray(msg.position, dtype=np.float64), list(msg.name)
    if msg_type == POSE_STAMPED:
        p, q = msg.pose.position, msg.pose.orientation
        return np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64), None
    return np.asarray(msg.data, dtype=np.float64), None


def _append(stream: RawStream, msg: Any, log_time_ns: int, path: Path) -> None:
    t = _stamp(msg, log_time_ns)
    values, names = message_values(stream.type, msg)
    if names is not None:
        if stream.names is None:
            stream.names = names
        elif names != stream.names:
            raise input_error(
                path,
                f"topic {stream.topic}: joint names change at t={t:.3f}s "
                f"({len(stream.names)} names before, {len(names)} now; first differ: "
                f"{_first_difference(stream.names, names)})",
            )
        if len(values) != len(names):
            raise input_error(
                path, f"topic {stream.topic}: {len(values)} positions for {len(names)} names at t={t:.3f}s"
            )
    if not np.isfinite(values).all() or not np.isfinite(t):
        raise input_error(path, f"topic {stream.topic}: non-finite value in message {len(stream.t)} at t={t:.3f}s")
    if stream.values and len(values) != len(stream.values[0]):
        raise input_error(
            path,
            f"topic {stream.topic}: message {len(stream.t)} has {len(values)} values, "
            f"earlier ones {len(stream.values[0])}",
        )
    stream.t.append(t)
    stream.values.append(values)


@dataclass(frozen=True)
class Sample:
    """One message of a topic that :func:`iter_samples` reads: its role, stamp (header, else log time;
    seconds), log time (seconds) and values (:func:`message_values`)."""

    role: str
    stamp: float
    log_time: float
    values: np.ndarray
    names: list[str] | None


def iter_samples(path: Path, roles: dict[str, tuple[str, tuple[str, ...]]]) -> Iterator[Sample]:
    """The messages of the topics named by ``roles`` (role -> (topic, accepted types)), one at a time in log-time
    order, for a replay. A missing topic or one of a wrong type is a PdxError before the first message; the
    values are not checked (a live consumer counts what it cannot use)."""
    present = {t.topic: t.type for t in list_topics(path)}
    by_topic: dict[str, str] = {}
    for role, (topic, accepted) in roles.items():
        if topic not in present:
            listed = ", ".join(f"{t} [{k}]" for t, k in present.items()) or "none"
            raise input_error(path, f"missing topic {topic} ({role.split(':')[0]}); topics present: {listed}")
        if present[topic] not in accepted:
            raise _wrong_type(path, topic, present[topic], accepted, role)
        by_topic[topic] = role
    for msg_type, topic, log_time, decoded in _decoded_messages(path, list(by_topic), log_time_order=True):
        values, names = message_values(msg_type, decoded)
        yield Sample(by_topic[topic], _stamp(decoded, log_time), log_time * 1e-9, values, names)


def _first_difference(a: list[str], b: list[str]) -> str:
    for x, y in zip(a, b, strict=False):
        if x != y:
            return f"'{x}' vs '{y}'"
    return "lengths differ"


class RecordingWriter:
    """Write a ROS 2 MCAP recording (used by the sample-data generator, benchmarks and tests)."""

    def __init__(self, path: Path) -> None:
        self._file = path.open("wb")
        self._writer = Writer(self._file)
        self._schemas = {name: self._writer.register_msgdef(name, text) for name, text in MSGDEFS.items()}

    @staticmethod
    def _header(t: float, frame: str) -> dict[str, Any]:
        sec = int(np.floor(t))
        return {"stamp": {"sec": sec, "nanosec": int(round((t - sec) * 1e9)) % 1_000_000_000}, "frame_id": frame}

    def joint_state(
        self, topic: str, t: float, names: list[str], position: np.ndarray, log_time: float | None = None
    ) -> None:
        msg = {
            "header": self._header(t, "base"),
            "name": names,
            "position": [float(x) for x in position],
            "velocity": [],
            "effort": [],
        }
        self._write(topic, JOINT_STATE, msg, log_time if log_time is not None else t)

    def float_array(self, topic: str, t: float, data: np.ndarray) -> None:
        msg = {"layout": {"dim": [], "data_offset": 0}, "data": [float(x) for x in data]}
        self._write(topic, FLOAT64_ARRAY, msg, t)

    def pose(
        self,
        topic: str,
        t: float,
        position: np.ndarray,
        quat_xyzw: np.ndarray,
        frame: str = "camera",
        log_time: float | None = None,
    ) -> None:
        msg = {
            "header": self._header(t, frame),
            "pose": {
                "position": dict(zip("xyz", map(float, position), strict=True)),
                "orientation": dict(zip("xyzw", map(float, quat_xyzw), strict=True)),
            },
        }
        self._write(topic, POSE_STAMPED, msg, log_time if log_time is not None else t)

    def _write(self, topic: str, type_name: str, msg: dict[str, Any], log_time: float) -> None:
        ns = int(round(log_time * 1e9))
        self._writer.write_message(topic, self._schemas[type_name], msg, log_time=ns, publish_time=ns)

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
