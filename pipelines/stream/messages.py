"""The wire formats of ``pdx stream`` (docs/stream.md), defined once: what a ``zmq:`` source sends in
(``pdx.stream.input/1``) and what the publisher sends out per processed frame (``pdx.stream.frame/1``).

Input: one JSON object per ZeroMQ message (UTF-8), stamps in seconds on the sender's clock, positions in
metres, joint values in radians (metres for prismatic joints), quaternions (x, y, z, w) in the frame the
poses are given in (the robot base frame, or the camera frame with ``--extrinsics``)::

    {"format": "pdx.stream.input/1", "type": "joint_state", "stamp": 12.30, "name": [...], "position": [...]}
    {"format": "pdx.stream.input/1", "type": "object_pose", "stamp": 12.28, "object": "can",
     "position": [x, y, z], "orientation": [qx, qy, qz, qw], "tracked": true}

Output: a ZeroMQ multipart message ``[b"pdx.frame", header JSON, eta bytes?]``; the header carries the
format, the frame's sequence number and stamp, the arrival and publish times (UNIX seconds), per object
whether it is tracked and the pose age, the region names and proximity gamma (null while not tracked),
the phase (null while not tracked) and, with ``--publish-eta``, the count of float32 eta values that
follow in the third part (little-endian, NaN while not tracked).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

INPUT_FORMAT = "pdx.stream.input/1"
FRAME_FORMAT = "pdx.stream.frame/1"
FRAME_TOPIC = b"pdx.frame"


@dataclass(frozen=True)
class JointState:
    """Joint values (radians or metres) by name at ``stamp`` (seconds, sender's clock)."""

    stamp: float
    names: tuple[str, ...]
    position: np.ndarray


@dataclass(frozen=True)
class ObjectPose:
    """A tracked object's pose: position (metres) and quaternion (x, y, z, w); ``tracked`` False when the
    tracker says it has lost the object."""

    stamp: float
    name: str
    position: np.ndarray
    quat_xyzw: np.ndarray
    tracked: bool = True


class Malformed(ValueError):
    """A message that cannot be used; the stream counts it and goes on."""


def _floats(obj: dict[str, Any], key: str, n: int | None = None) -> np.ndarray:
    value = obj.get(key)
    if not isinstance(value, list) or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        raise Malformed(f"'{key}' must be a list of numbers")
    if n is not None and len(value) != n:
        raise Malformed(f"'{key}' must have {n} numbers, has {len(value)}")
    out = np.asarray(value, dtype=np.float64)
    if not np.isfinite(out).all():
        raise Malformed(f"'{key}' holds a non-finite number")
    return out


def _stamp(obj: dict[str, Any]) -> float:
    stamp = obj.get("stamp")
    if not isinstance(stamp, int | float) or isinstance(stamp, bool) or not math.isfinite(stamp):
        raise Malformed("'stamp' must be a finite number of seconds")
    return float(stamp)


def decode_input(data: bytes) -> JointState | ObjectPose:
    """One ``pdx.stream.input/1`` message; :class:`Malformed` naming what is wrong."""
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise Malformed(f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise Malformed("not a JSON object")
    if obj.get("format") != INPUT_FORMAT:
        raise Malformed(f"format {obj.get('format')!r}, expected {INPUT_FORMAT!r}")
    kind = obj.get("type")
    if kind == "joint_state":
        names = obj.get("name")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise Malformed("'name' must be a list of joint names")
        position = _floats(obj, "position", len(names))
        return JointState(_stamp(obj), tuple(names), position)
    if kind == "object_pose":
        name = obj.get("object")
        if not isinstance(name, str) or not name:
            raise Malformed("'object' must name the tracked object")
        tracked = obj.get("tracked", True)
        if not isinstance(tracked, bool):
            raise Malformed("'tracked' must be true or false")
        return ObjectPose(_stamp(obj), name, _floats(obj, "position", 3), _floats(obj, "orientation", 4), tracked)
    raise Malformed(f"type {kind!r}, expected 'joint_state' or 'object_pose'")


def encode_joint_state(stamp: float, names: list[str], position: np.ndarray) -> bytes:
    """A ``joint_state`` input message (for bridges, the benchmark and tests)."""
    msg = {"format": INPUT_FORMAT, "type": "joint_state", "stamp": stamp, "name": list(names)}
    msg["position"] = [float(x) for x in position]
    return json.dumps(msg).encode()


def encode_pose(stamp: float, name: str, position: np.ndarray, quat_xyzw: np.ndarray, tracked: bool = True) -> bytes:
    """An ``object_pose`` input message."""
    msg = {"format": INPUT_FORMAT, "type": "object_pose", "stamp": stamp, "object": name, "tracked": tracked}
    msg |= {"position": [float(x) for x in position], "orientation": [float(x) for x in quat_xyzw]}
    return json.dumps(msg).encode()


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def encode_frame(header: dict[str, Any], eta: np.ndarray | None) -> list[bytes]:
    """The multipart message of one processed frame (``header`` as :class:`StreamFrame` makes it)."""
    parts = [FRAME_TOPIC, json.dumps({"format": FRAME_FORMAT, **header}, allow_nan=False).encode()]
    if eta is not None:
        parts.append(np.ascontiguousarray(eta, dtype="<f4").tobytes())
    return parts


@dataclass(frozen=True)
class ReceivedFrame:
    """A published frame as a subscriber reads it back."""

    header: dict[str, Any]
    eta: np.ndarray | None

    @property
    def prox(self) -> np.ndarray:
        """Region proximity (K,), NaN while not tracked."""
        values = self.header["prox"]
        return np.array(values if values is not None else [np.nan] * len(self.header["regions"]), np.float64)


def decode_frame(parts: list[bytes]) -> ReceivedFrame:
    """Read a ``pdx.stream.frame/1`` multipart message; ValueError on another format."""
    if len(parts) not in (2, 3) or parts[0] != FRAME_TOPIC:
        raise ValueError("not a pdx.frame message")
    header = json.loads(parts[1])
    if header.get("format") != FRAME_FORMAT:
        raise ValueError(f"format {header.get('format')!r}, expected {FRAME_FORMAT!r}")
    eta = np.frombuffer(parts[2], dtype="<f4") if len(parts) == 3 else None
    return ReceivedFrame(header, eta)


def frame_header(
    seq: int,
    stamp: float,
    received: float,
    published: float,
    objects: list[str],
    tracked: np.ndarray,
    pose_age: np.ndarray,
    regions: list[str],
    prox: np.ndarray | None,
    phase: int | None,
    eta_count: int | None,
) -> dict[str, Any]:
    """The header fields of a frame (seconds; UNIX time for ``received`` and ``published``)."""
    return {
        "seq": seq,
        "stamp": stamp,
        "received": received,
        "published": published,
        "objects": {
            n: {"tracked": bool(t), "pose_age_s": _finite_or_none(a)}
            for n, t, a in zip(objects, tracked, pose_age, strict=True)
        },
        "regions": regions,
        "prox": None if prox is None else [float(x) for x in prox],
        "phase": phase,
        "eta": None if eta_count is None else {"dtype": "float32", "count": eta_count},
    }
