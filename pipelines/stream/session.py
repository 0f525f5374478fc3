"""``pdx stream``: a source's messages through the live featuriser to the publisher and the viewer, until the
source ends or ``stop`` is set. Latency is measured from a joint state's arrival to its frame's publish."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.artifacts import DATASET, EPISODES, open_artifact
from pipelines.dataset.interaction import Scene, build_scene, one_blas_thread, scene_of_dataset
from pipelines.dataset.request import SceneOptions
from pipelines.errors import PdxError
from pipelines.ingest.extrinsics import load_extrinsics
from pipelines.ingest.step import DEFAULT_OBJECT_TOPICS, IngestRequest
from pipelines.stream.live import Counters, LiveFeaturiser
from pipelines.stream.messages import Malformed, ObjectPose
from pipelines.stream.publish import FramePublisher
from pipelines.stream.request import StreamRequest
from pipelines.stream.sources import McapSource, open_source
from pipelines.stream.viewer import NO_DATA_S, Viewer, check_port_free, counters_text

Progress = Callable[[str], None]
REPORT_EVERY_S = 5.0


@dataclass
class StreamScene:
    """What the featuriser and the viewer need: the scene (its object fields hold the meshes), tau, the
    joint-state topic and each object's pose topic (replays), the camera-to-base transform (or None)."""

    scene: Scene
    tau_palm: float
    state_topic: str
    object_topics: dict[str, str]
    T_base_cam: np.ndarray | None


def _ingest_defaults(roles: dict[str, Path]) -> tuple[str | None, dict[str, str], Path | None]:
    """The state topic, object topics and extrinsics of the ingest a dataset was built from (where its
    episodes artifact is still there)."""
    episodes = roles.get("episodes")
    if episodes is None or not episodes.exists():
        return None, {}, None
    art = open_artifact(episodes, EPISODES)
    params = art.meta.params
    topics = {n: t for n, t in params.get("objects", {}).items() if not str(t).startswith("folder:")}
    extrinsics = next((Path(i.path) for i in art.meta.inputs if i.role == "extrinsics"), None)
    return params.get("state_topic"), topics, extrinsics


def stream_scene(req: StreamRequest, options: SceneOptions | None) -> StreamScene:
    """The scene from ``req.dataset`` or from ``options`` (exactly one of them)."""
    state_topic, topics, extrinsics = None, dict(req.object_topics), req.extrinsics
    if req.dataset is not None:
        art = open_artifact(req.dataset, DATASET)
        scene = scene_of_dataset(art)
        roles = {i.role: Path(i.path) for i in art.meta.inputs}
        ds_state, ds_topics, ds_extrinsics = _ingest_defaults(roles)
        state_topic, topics = ds_state, topics or ds_topics
        extrinsics = extrinsics if extrinsics is not None else ds_extrinsics
        tau = float(art.attrs["tau_palm"])
    else:
        if options is None:
            raise PdxError("give the scene: --hand HAND and --object NAME=OBJECT.zarr, or --dataset DATASET.zarr")
        options.check_scene()
        named = [n for n, _ in options.objects if n is not None]
        tracked = list(topics) or named or list(DEFAULT_OBJECT_TOPICS)
        scene = build_scene(options, None, tracked, req.source)
        tau = options.tau_palm
    if not topics:
        if len(scene.object_names) > 1 and req.source.startswith("mcap:"):
            names = ", ".join(scene.object_names)
            raise PdxError(f"--object-topic NAME=/topic: give the pose topic of each of {names}")
        topics = {scene.object_names[0]: next(iter(DEFAULT_OBJECT_TOPICS.values()))}
    default_state = IngestRequest.__dataclass_fields__["state_topic"].default
    return StreamScene(
        scene,
        tau,
        req.state_topic or state_topic or default_state,
        {n: topics[n] for n in scene.object_names if n in topics},
        load_extrinsics(extrinsics) if extrinsics is not None else None,
    )


def _require_extra() -> None:
    try:
        import viser  # noqa: F401
        import zmq  # noqa: F401
    except ImportError:
        raise PdxError("pdx stream needs viser and pyzmq: pip install 'pdx[stream]'") from None


@dataclass
class StreamSummary:
    """What a stream did: frames, the sustained rate (frames over the arrival span), the arrival-to-publish
    latency (ms), the viewer's updates and rate, the counters."""

    frames: int
    frames_per_s: float
    latency_p50_ms: float
    latency_p99_ms: float
    viewer_updates: int
    viewer_per_s: float
    counters: Counters

    def line(self) -> str:
        lat = f"latency p50 {self.latency_p50_ms:.1f} ms, p99 {self.latency_p99_ms:.1f} ms" if self.frames else ""
        view = f", viewer {self.viewer_per_s:.1f} updates/s" if self.viewer_updates else ""
        return f"{self.frames} frames, {self.frames_per_s:.1f} frames/s, {lat}{view}; {counters_text(self.counters)}"


def _summary(
    counters: Counters, arrivals: list[float], latencies: list[float], viewer: Viewer | None, span: float
) -> StreamSummary:
    lat = np.array(latencies) * 1000.0 if latencies else np.zeros(1)
    spread = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else 0.0
    updates = viewer.updates if viewer is not None else 0
    return StreamSummary(
        frames=len(arrivals),
        frames_per_s=(len(arrivals) - 1) / spread if spread > 0 else 0.0,
        latency_p50_ms=float(np.percentile(lat, 50)),
        latency_p99_ms=float(np.percentile(lat, 99)),
        viewer_updates=updates,
        viewer_per_s=updates / span if span > 0 else 0.0,
        counters=counters,
    )


def run_stream(
    req: StreamRequest,
    options: SceneOptions | None,
    stop: threading.Event,
    progress: Progress | None = None,
    ready: Callable[[Viewer | None], None] | None = None,
) -> StreamSummary:
    """Stream until the source ends (a replay, unless it loops; then the viewer stays up until ``stop``
    unless ``req.exit_at_end``) or ``stop`` is set. ``ready`` is called once everything is listening."""
    req.check()
    _require_extra()
    if req.viewer:
        check_port_free(req.host, req.port)  # before the scene is built (seconds), and again when serving
    say = progress or (lambda _m: None)
    ss = stream_scene(req, options)
    scene = ss.scene
    source = open_source(req.source, ss.state_topic, ss.object_topics, req.speed, req.loop)
    feat = LiveFeaturiser(scene, ss.tau_palm, req.max_pose_age_s, req.gap_s, ss.T_base_cam, extrapolate=req.extrapolate)
    publisher = viewer = None
    try:
        if req.publish is not None:
            publisher = FramePublisher(req.publish, scene.object_names, list(scene.regions.names), req.publish_eta)
        if req.viewer:
            viewer = Viewer(
                req.host,
                req.port,
                scene.object_names,
                [f.mesh for f in scene.fields],
                list(scene.regions.names),
                source.describe,
                req.view_rate_hz,
            )
            say(f"viewer: {viewer.url} (open it in a browser; any number may watch)")
        if publisher is not None:
            say(f"publishing frames on {req.publish} ({'with' if req.publish_eta else 'without'} per-point eta)")
        if ready is not None:
            ready(viewer)
        with one_blas_thread(), _quick_thread_switches():
            return _loop(req, source, feat, publisher, viewer, stop, say)
    finally:
        if viewer is not None:
            viewer.close()
        if publisher is not None:
            publisher.close()


@contextlib.contextmanager
def _quick_thread_switches(interval_s: float = 0.0005) -> Iterator[None]:
    """Python hands the GIL over every 5 ms by default: a frame that arrives while the viewer's thread
    serialises a cloud would wait that long. A shorter interval keeps the stream's tail latency low."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def _loop(req, source, feat: LiveFeaturiser, publisher, viewer, stop, say: Progress) -> StreamSummary:
    arrivals: list[float] = []
    latencies: list[float] = []
    start = last_msg = time.perf_counter()
    last_report = last_status = start

    def status(now: float) -> str:
        silent = now - last_msg
        head = f"no data for {silent:.0f} s" if silent >= NO_DATA_S else "streaming"
        rate = ""
        if len(arrivals) > 1:
            recent = [a for a in arrivals[-60:] if now - a < 2.0]
            rate = f", {len(recent) / 2.0:.0f} frames/s" if recent else ""
        return f"{head}: {feat.counters.frames} frames{rate}; {counters_text(feat.counters)}"

    for item in source.events(stop):
        now = time.perf_counter()
        if item is not None:
            last_msg = now
            msg = item.message
            if isinstance(msg, Malformed):
                feat.malformed()
            elif isinstance(msg, ObjectPose):
                feat.pose(msg)
            else:
                frame = feat.joint_state(msg, item.arrival, item.received)
                if frame is not None:
                    if publisher is not None:
                        publisher.send(frame)
                    latencies.append(time.perf_counter() - item.arrival)
                    arrivals.append(item.arrival)
                    if viewer is not None:
                        viewer.show(frame)
        if viewer is not None and now - last_status > 0.25:
            viewer.status(status(now))
            last_status = now
        if now - last_report > REPORT_EVERY_S:
            say("stream: " + _summary(feat.counters, arrivals, latencies, viewer, now - start).line())
            last_report = now
    end = time.perf_counter()
    summary = _summary(feat.counters, arrivals, latencies, viewer, end - start)
    if isinstance(source, McapSource) and not stop.is_set() and viewer is not None and not req.exit_at_end:
        viewer.status(f"end of recording: {feat.counters.frames} frames; Ctrl-C to quit")
        say("end of recording; the viewer stays up (Ctrl-C to quit, --exit-at-end to stop here)")
        stop.wait()
    return summary
