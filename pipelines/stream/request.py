"""What ``pdx stream`` runs: the source, where the scene comes from, the viewer and the publisher, declared
once (:mod:`pipelines.step_params`; the scene's own options are :class:`pipelines.dataset.request.SceneOptions`)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipelines.errors import PdxError
from pipelines.step_params import param
from pipelines.stream.sources import source_spec


@dataclass(frozen=True, kw_only=True)
class StreamRequest:
    source: str = param(
        help="mcap:FILE.mcap replays a recording at its recorded pace; zmq:ADDRESS subscribes to live "
        "pdx.stream.input/1 messages (docs/stream.md), e.g. zmq:tcp://localhost:5555 (zmq:tcp://*:5555 binds)."
    )
    dataset: Path | None = param(
        None,
        help="A dataset artifact whose hand, objects, samples, regions, sigma and tau the stream uses "
        "(instead of --hand/--object and the sampling options); its ingest's topics and extrinsics too.",
    )
    state_topic: str | None = param(
        None, help="mcap: the joint-state topic (default: the dataset's ingest's, else /joint_states)."
    )
    object_topics: dict[str, str] = param(
        default_factory=dict,
        help="mcap: NAME=/topic of a tracked object's PoseStamped, repeatable. "
        "(default: the dataset's ingest's, else object=/object_pose)",
        flag="--object-topic",
    )
    extrinsics: Path | None = param(
        None,
        help="Camera-to-base 4x4 (JSON or text) for poses given in the camera frame (default: the dataset's ingest's).",
    )
    speed: float = param(1.0, help="mcap: replay speed (2 = twice as fast; 0 = as fast as it goes).")
    loop: bool = param(False, help="mcap: replay again and again.")
    exit_at_end: bool = param(False, help="mcap: stop at the end of the recording (default: keep serving the viewer).")
    max_pose_age_s: float = param(
        0.35,
        help="A pose older than this (s, stream time) is stale: the object shows as not tracked.",
        flag="--max-pose-age",
    )
    extrapolate: bool = param(
        True,
        help="Give each frame the object's pose at the frame's stamp, extrapolated from its two latest poses at "
        "constant velocity (--no-extrapolate: the latest pose, held; docs/stream.md).",
    )
    gap_s: float = param(0.1, help="A joint-state interval longer than this (s) is counted as a gap.", flag="--gap")
    port: int = param(8080, help="The viewer's HTTP port.")
    host: str = param("0.0.0.0", help="The viewer's address to listen on (127.0.0.1: this machine only).")
    viewer: bool = param(True, help="Serve the browser viewer (--no-viewer: publish only).")
    view_rate_hz: float = param(30.0, help="Viewer updates per second at most.", flag="--view-rate")
    publish: str | None = param(None, help="ZeroMQ PUB address for every processed frame, e.g. tcp://*:5556.")
    publish_eta: bool = param(False, help="Publish per-point eta with each frame.")

    def check(self) -> None:
        source_spec(self.source)
        if self.speed < 0:
            raise PdxError(f"--speed must be 0 (as fast as possible) or positive, got {self.speed}")
        if not self.max_pose_age_s > 0:
            raise PdxError(f"--max-pose-age must be positive, got {self.max_pose_age_s}")
        if not self.gap_s > 0:
            raise PdxError(f"--gap must be positive, got {self.gap_s}")
        if not 0 < self.view_rate_hz <= 240:
            raise PdxError(f"--view-rate must be in (0, 240] Hz, got {self.view_rate_hz}")
        if not 0 < self.port < 65536:
            raise PdxError(f"--port must be in 1..65535, got {self.port}")
        if not self.viewer and self.publish is None:
            raise PdxError("--no-viewer and no --publish: the stream would go nowhere")
