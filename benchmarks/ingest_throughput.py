"""Ingest throughput: messages per second on a long recording at the real rates.

Writes a synthetic teleoperation recording (default 10 minutes: joint states and commands at
30 Hz, object poses at 10 Hz, with timestamp jitter) into a temporary folder, then times
``pdx ingest``'s library path on it (MCAP decoding, synchronisation, artifact writing).

    python benchmarks/ingest_throughput.py [--minutes 10]

Prints the message count, the seconds taken, messages/s, and the ratio of recorded time to
ingest time (how many times faster than real time).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from pipelines.ingest.mcap_io import list_topics
from pipelines.ingest.step import IngestRequest, run_ingest
from pipelines.synthetic.demos import PHASE_TIMES_S, Demonstration
from pipelines.synthetic.recordings import write_demo_recording
from pipelines.synthetic.views import look_at


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    args = parser.parse_args()
    cycles = max(1, int(np.ceil(args.minutes * 60 / PHASE_TIMES_S[-1])))
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "long.mcap"
        demo = Demonstration(0, 1765500000.0, cycles=cycles)
        t0 = time.perf_counter()
        write_demo_recording(
            rec, demo, look_at(np.array([0.5, -0.6, 0.55]), np.array([0.5, 0.0, 0.05])), np.random.default_rng(0)
        )
        write_s = time.perf_counter() - t0
        messages = sum(t.count for t in list_topics(rec))
        print(
            f"recording: {demo.duration_s / 60:.1f} min, {messages} messages, "
            f"{rec.stat().st_size / 2**20:.1f} MiB (written in {write_s:.1f} s)"
        )
        rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        outcome = run_ingest(IngestRequest(recordings=(rec,)), Path(tmp) / "episodes.zarr")
        seconds = time.perf_counter() - t0
        rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        frames = len(outcome.episodes[0].timestamp)
        print(
            f"ingest: {seconds:.2f} s, {messages / seconds:,.0f} messages/s, {frames} frames, "
            f"{demo.duration_s / seconds:.0f}x real time, peak RSS {rss_after / 1024:.0f} MiB "
            f"(+{max(0, rss_after - rss_before) / 1024:.0f} MiB during ingest)"
        )


if __name__ == "__main__":
    main()
