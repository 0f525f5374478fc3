"""Where ``pdx stream`` gets its joint states and object poses: ``mcap:FILE.mcap`` replays a recording at its
recorded pace (log time, scaled by ``speed``) through ``pdx ingest``'s reader; ``zmq:ADDRESS`` subscribes to
live ``pdx.stream.input/1`` messages (:mod:`pipelines.stream.messages`).

A source yields :class:`Arrival` items as messages come, and None at least every ``TICK_S`` while none do,
so that the caller can show how long the source has been silent and can stop."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.errors import PdxError, input_error
from pipelines.ingest.mcap_io import JOINT_STATE, POSE_STAMPED, iter_samples
from pipelines.stream.messages import JointState, Malformed, ObjectPose, decode_input

TICK_S = 0.1


@dataclass(frozen=True)
class Arrival:
    """A message as it arrived: ``arrival`` in ``time.perf_counter()`` seconds, ``received`` in UNIX seconds."""

    message: JointState | ObjectPose | Malformed
    arrival: float
    received: float


def _arrived(message: JointState | ObjectPose | Malformed) -> Arrival:
    return Arrival(message, time.perf_counter(), time.time())


class McapSource:
    """A recording replayed at ``speed`` times its recorded pace (0: as fast as it can be read); ``loop``
    starts it again at the end, its stamps shifted on so that they keep increasing."""

    def __init__(
        self, path: Path, state_topic: str, object_topics: dict[str, str], speed: float = 1.0, loop: bool = False
    ) -> None:
        self.path, self.speed, self.loop = path, speed, loop
        self.roles = {"state": (state_topic, (JOINT_STATE,))}
        self.roles |= {f"object:{n}": (t, (POSE_STAMPED,)) for n, t in object_topics.items()}
        self.describe = f"mcap:{path}"
        next(iter_samples(path, self.roles), None)  # a missing file or topic fails here, before serving

    def events(self, stop: threading.Event) -> Iterator[Arrival | None]:
        shift, start, t0 = 0.0, None, None
        while True:
            first = last = None
            for s in iter_samples(self.path, self.roles):
                first = s.stamp if first is None else first
                last = s.stamp
                log = s.log_time + shift
                if start is None:
                    start, t0 = time.perf_counter(), log
                if self.speed > 0:
                    due = start + (log - t0) / self.speed
                    while (wait := due - time.perf_counter()) > 0:
                        if stop.is_set():
                            return
                        time.sleep(min(wait, TICK_S))
                        if wait > TICK_S:
                            yield None
                if stop.is_set():
                    return
                yield _arrived(self._message(s.role, s.stamp + shift, s.values, s.names))
            if not self.loop or first is None:
                return
            shift += last - first + 1e-3

    @staticmethod
    def _message(role: str, stamp: float, values: np.ndarray, names: list[str] | None):
        if not np.isfinite(values).all() or not np.isfinite(stamp):
            return Malformed("non-finite value")
        if role == "state":
            if names is None or len(names) != len(values):
                return Malformed("joint names and positions differ in length")
            return JointState(stamp, tuple(names), values)
        return ObjectPose(stamp, role.split(":", 1)[1], values[:3], values[3:])


class ZmqSource:
    """Live messages on a ZeroMQ SUB socket: connected to ``address`` (a publisher elsewhere binds it), or
    bound when the address's host is ``*`` (the senders connect)."""

    def __init__(self, address: str) -> None:
        import zmq

        self.describe = f"zmq:{address}"
        self._zmq = zmq
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.SUB)
        self._sock.setsockopt(zmq.SUBSCRIBE, b"")
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            if "://*" in address:
                self._sock.bind(address)
            else:
                self._sock.connect(address)
        except zmq.ZMQError as exc:
            self._sock.close()
            raise PdxError(f"--source zmq:{address}: {exc}") from None

    def events(self, stop: threading.Event) -> Iterator[Arrival | None]:
        poller = self._zmq.Poller()
        poller.register(self._sock, self._zmq.POLLIN)
        try:
            while not stop.is_set():
                if not poller.poll(int(TICK_S * 1000)):
                    yield None
                    continue
                data = self._sock.recv(copy=True)
                arrival, received = time.perf_counter(), time.time()
                try:
                    message = decode_input(data)
                except Malformed as exc:
                    message = exc
                yield Arrival(message, arrival, received)
        finally:
            self._sock.close()


def source_spec(spec: str) -> tuple[str, str]:
    """(kind, rest) of ``mcap:FILE.mcap`` or ``zmq:ADDRESS``; a PdxError for anything else or a missing file."""
    kind, sep, rest = spec.partition(":")
    if not sep or not rest or kind not in ("mcap", "zmq"):
        raise PdxError(
            f"--source '{spec}': expected mcap:FILE.mcap (a replay) or zmq:ADDRESS (e.g. zmq:tcp://host:5555)"
        )
    if kind == "mcap" and not Path(rest).is_file():
        raise input_error(Path(rest), "no such recording (--source mcap:FILE.mcap)")
    return kind, rest


def open_source(
    spec: str, state_topic: str, object_topics: dict[str, str], speed: float, loop: bool
) -> McapSource | ZmqSource:
    """The source of :func:`source_spec`."""
    kind, rest = source_spec(spec)
    if kind == "mcap":
        return McapSource(Path(rest), state_topic, object_topics, speed, loop)
    return ZmqSource(rest)
