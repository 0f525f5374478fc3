"""pdx stream: sustained frames/s, arrival-to-publish latency and the viewer's update rate.

    python benchmarks/stream_latency.py [--seconds 40] [--speed 2] [--points 1024] [--no-browser]

Builds the sample chain's data with 1024 hand and 1024 object points (calibrate, ingest, build-dataset on
sample_data/, through ``pdx run``), writes a long synthetic teleoperation recording (joint states at 30 Hz,
camera-frame object poses at 10 Hz, timestamp jitter; the sample hand and can), and streams it three ways,
each in this process with a ZeroMQ subscriber counting the published frames:

1. as fast as it goes (``--speed 0``), no viewer: the featuriser's ceiling;
2. at ``--speed`` times real time (2: joint states at 60 Hz), the viewer up, no browser;
3. at real time (30 Hz) with a real headless Chromium watching the viewer on this machine (software WebGL);
4. at ``--speed`` times real time with that browser.

For each: frames/s sustained, latency from a joint state's arrival to its frame's publish (p50, p99), the
frames the viewer pushed per second and, with the browser, the frames the page painted per second. The
goal is >= 30 Hz sustained with p99 <= 15 ms with the viewer connected; the seed streams at about 23 Hz.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from machine import cpu_model

from pipelines.ingest.extrinsics import load_extrinsics
from pipelines.stream.headless import HeadlessBrowser, find_chromium
from pipelines.stream.messages import decode_frame
from pipelines.stream.request import StreamRequest
from pipelines.stream.session import StreamSummary, run_stream
from pipelines.synthetic.demos import PHASE_TIMES_S, Demonstration
from pipelines.synthetic.recordings import write_demo_recording

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"
PIPELINE = """
[calibrate]
output = "object.zarr"
mesh = "{s}/object/mesh.obj"
depth = ["{s}/object/view0/depth.png"]
mask = ["{s}/object/view0/mask.png"]
rgb = ["{s}/object/view0/rgb.png"]
intrinsics = ["{s}/object/intrinsics.json"]
depth_scale = 0.001
depth_quantisation = "nearest"
method = "fit"

[ingest]
output = "episodes.zarr"
recordings = ["{s}/demos/demo0.mcap"]
extrinsics = "{s}/camera/extrinsics.json"
val_fraction = 0.0

[build-dataset]
output = "dataset.zarr"
episodes = "episodes.zarr"
objects = ["object.zarr"]
hand = "{s}/hand/hand.urdf"
hand_points = {n}
object_points = {n}
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prepare(folder: Path, points: int, seconds: float, speed: float) -> tuple[Path, Path]:
    (folder / "pipeline.toml").write_text(PIPELINE.format(s=SAMPLE, n=points))
    pdx = Path(sys.executable).with_name("pdx")
    subprocess.run([str(pdx), "run", str(folder / "pipeline.toml"), "--out", str(folder)], check=True,
                   capture_output=True)  # fmt: skip
    cycles = int(np.ceil(seconds * max(speed, 1.0) / PHASE_TIMES_S[-1]))
    rec = folder / "long.mcap"
    T_base_cam = load_extrinsics(SAMPLE / "camera" / "extrinsics.json")
    write_demo_recording(rec, Demonstration(0, 1765500000.0, cycles=cycles), T_base_cam, np.random.default_rng(0))
    return folder / "dataset.zarr", rec


def one_run(req: StreamRequest, seconds: float, browser: bool) -> tuple[StreamSummary, int, float | None]:
    """Stream ``req`` for ``seconds`` (or to the recording's end); the summary, the frames the subscriber got
    and the page's paint rate (frames/s, with ``browser``)."""
    import zmq

    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, 500)
    sub.connect(req.publish)
    stop, out, pages = threading.Event(), {}, []

    def ready(viewer) -> None:
        if browser and viewer is not None:
            pages.append(HeadlessBrowser(viewer.url))
            while viewer.clients() == 0:
                time.sleep(0.2)
        time.sleep(0.5)  # the subscriber joins

    thread = threading.Thread(target=lambda: out.update(s=run_stream(req, None, stop, ready=ready)), daemon=True)
    thread.start()
    received, start, paint = 0, None, None
    while thread.is_alive():
        try:
            parts = sub.recv_multipart()
        except zmq.Again:
            continue
        if not received:
            decode_frame(parts)  # the format, checked once: decoding every frame here would load the stream's cores
        received += 1
        start = start or time.monotonic()
        if pages and paint is None and time.monotonic() - start > seconds / 2:
            paint = pages[0].paint_rate(3.0)
        if time.monotonic() - start > seconds:
            stop.set()
    thread.join()
    sub.close()
    for p in pages:
        p.close()
    return out["s"], received, paint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=40.0, help="length of each streamed run (wall clock)")
    parser.add_argument("--speed", type=float, default=2.0, help="replay speed of runs 2 and 3")
    parser.add_argument("--points", type=int, default=1024, help="hand and object points")
    parser.add_argument("--no-browser", action="store_true", help="leave out runs 3 and 4")
    args = parser.parse_args()
    print(f"machine: {cpu_model()}")
    with tempfile.TemporaryDirectory() as tmp:
        dataset, rec = prepare(Path(tmp), args.points, args.seconds, args.speed)
        runs = [("as fast as it goes, no viewer", 0.0, False, False)]
        runs.append((f"{args.speed:g}x real time, viewer, no browser", args.speed, True, False))
        if not args.no_browser and find_chromium() is not None:
            runs.append(("real time (30 Hz), viewer + headless Chromium", 1.0, True, True))
            runs.append((f"{args.speed:g}x real time, viewer + headless Chromium", args.speed, True, True))
        for name, speed, viewer, browser in runs:
            req = StreamRequest(
                source=f"mcap:{rec}", dataset=dataset, speed=speed, exit_at_end=True, viewer=viewer,
                port=_free_port(), host="127.0.0.1", publish=f"tcp://127.0.0.1:{_free_port()}",
            )  # fmt: skip
            s, received, paint = one_run(req, args.seconds, browser)
            painted = f", page painted {paint:.1f} frames/s" if paint is not None else ""
            print(
                f"{name}: {s.frames_per_s:.1f} frames/s sustained ({received} of {s.frames} frames received), "
                f"latency p50 {s.latency_p50_ms:.2f} ms, p99 {s.latency_p99_ms:.2f} ms, "
                f"viewer pushed {s.viewer_per_s:.1f} frames/s{painted}"
            )
            print(
                f"  ratios: {s.frames_per_s / 30:.2f}x the 30 Hz goal, {s.frames_per_s / 23:.2f}x the seed's 23 Hz, "
                f"p99 {s.latency_p99_ms / 15:.2f}x the 15 ms bound"
            )


if __name__ == "__main__":
    main()
