"""Every processed frame on a ZeroMQ PUB socket, for a teleoperation app (format: :mod:`pipelines.stream.messages`)."""

from __future__ import annotations

import time

from pipelines.errors import PdxError
from pipelines.stream.live import LiveFrame
from pipelines.stream.messages import encode_frame, frame_header


class FramePublisher:
    """A PUB socket bound at ``address`` (e.g. ``tcp://*:5556``); ``with_eta`` adds per-point eta."""

    def __init__(self, address: str, objects: list[str], regions: list[str], with_eta: bool = False) -> None:
        import zmq

        self.objects, self.regions, self.with_eta = objects, regions, with_eta
        self._sock = zmq.Context.instance().socket(zmq.PUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.SNDHWM, 100)  # a slow subscriber loses old frames, never stalls the stream
        try:
            self._sock.bind(address)
        except zmq.ZMQError as exc:
            self._sock.close()
            raise PdxError(f"--publish {address}: {exc}") from None

    def send(self, frame: LiveFrame) -> float:
        """Publish ``frame``; the UNIX time it went out."""
        published = time.time()
        header = frame_header(
            frame.seq,
            frame.stamp,
            frame.received,
            published,
            self.objects,
            frame.tracked,
            frame.pose_age,
            self.regions,
            frame.prox,
            frame.phase,
            len(frame.eta) if self.with_eta else None,
        )
        self._sock.send_multipart(encode_frame(header, frame.eta if self.with_eta else None), copy=False)
        return published

    def close(self) -> None:
        self._sock.close()
