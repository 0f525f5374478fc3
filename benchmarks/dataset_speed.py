"""build-dataset speed and memory: the command end to end, the fast path, the floor and a reference.

    python benchmarks/dataset_speed.py [--episodes 30] [--baseline DIR] [--frames 3000] [--memory]

First, on a generated 16-joint hand that is not the sample's (pipelines/synthetic/dexterous.py: 30
top-down grasps of a sphere, about 16,600 frames at 30 Hz, 1024 hand and 1024 object points), three
figures from the same run and their ratios: ``pdx build-dataset`` end to end (the command in a child
process, start-up and writing included), the in-memory fast path (``compute_frames`` over all frames),
and the floor (one bounded KD query of all hand points per frame, nothing else). With ``--baseline
DIR`` (a checkout of older code, e.g. ``git worktree add /tmp/base COMMIT``) the same command also runs
from that tree, on the same data, and the script prints the speed-up and whether the arrays agree.

Then the sample demonstration (hand approaching, grasping and carrying the can) at 30 Hz, with 1024
hand points against 1024 object points: the fast path (numpy FK for all frames at once, links culled,
the nearest sample carried from frame to frame and checked against its Voronoi cell, the KD-tree for
the points that leave it, open3d occupancy) and the reference
(yourdfpy FK link by link, an unbounded cKDTree, trimesh's signed distance, one frame at a time)
run on the same frames; the script prints frames/s of each, the speed-up, and the largest
differences (hand points; distances within the kernel's bound). With --memory it also builds
datasets of 1x and 10x the sample's episodes in child processes and prints their peak RSS, and
times the whole build-dataset step on the 10x data with --workers 1 and 2.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import cpu_model

from pipelines.dataset.interaction import Scene, build_scene, compute_frames, hand_points_base, one_blas_thread
from pipelines.geometry.hand_model import UrdfHand, sample_links
from pipelines.geometry.proximity import ObjectField, ProximityConfig, hand_distances
from pipelines.geometry.proximity_reference import reference_distances, reference_hand_points
from pipelines.geometry.regions import derived_regions
from pipelines.synthetic.demos import SAMPLE_JOINT_NAMES, Demonstration, can_mesh
from pipelines.synthetic.hands import palm_mesh_obj, sample_hand_urdf

_CHILD = """
import resource, sys, time
from pathlib import Path
from pipelines.dataset.build import run_build_dataset
from pipelines.dataset.request import BuildRequest
d, points, workers = Path(sys.argv[1]), int(sys.argv[3]), int(sys.argv[4])
t0 = time.perf_counter()
out = run_build_dataset(BuildRequest(episodes=d / "episodes.zarr", objects=((None, d / "object.zarr"),),
                                     hand=Path(sys.argv[2]), hand_points=points, object_points=points,
                                     workers=workers), d / f"dataset_{points}_{workers}.zarr")
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, out.frames / (time.perf_counter() - t0))
"""


def write_hand(folder: Path) -> Path:
    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    (folder / "meshes" / "palm.obj").write_text(palm_mesh_obj())
    (folder / "hand.urdf").write_text(sample_hand_urdf("meshes/palm.obj"))
    return folder / "hand.urdf"


def _command(folder: Path, out: str, tree: Path | None) -> float:
    """Wall seconds of ``pdx build-dataset`` on the generated data, run from ``tree`` (default: this one)."""
    env = {**os.environ, "PYTHONPATH": str(tree or Path(__file__).resolve().parents[1])}
    cmd = [sys.executable, "-m", "pdx_cli", "build-dataset", "episodes.zarr", "--object", "sphere.zarr"]
    cmd += ["--hand", "hand.urdf", "--hand-points", "1024", "--object-points", "1024", "-o", out, "--force"]
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=folder, env=env, check=True, capture_output=True)
    return time.perf_counter() - t0


def end_to_end(args: argparse.Namespace, folder: Path) -> None:
    from pipelines.dataset.request import BuildRequest
    from pipelines.ingest.step import load_episodes
    from pipelines.synthetic.dexterous import write_dexterous_data

    paths = write_dexterous_data(folder, args.episodes)
    eps = load_episodes(paths["episodes"])
    frames = len(eps.timestamp)
    req = BuildRequest(
        episodes=paths["episodes"],
        objects=((None, paths["object"]),),
        hand=paths["hand"],
        hand_points=1024,
        object_points=1024,
    )
    scene = build_scene(req, eps.joint_names, eps.object_names, req.episodes, query_threads=1)
    q, poses, valid = eps.joint_pos, eps.object_pose, eps.pose_valid
    print(
        f"generated hand: {len(scene.hand.meshes)} links with geometry, {len(eps.joint_names)} joints in the episodes; "
        f"{args.episodes} episodes, {frames} frames, 1024 hand + 1024 object points"
    )
    t0 = time.perf_counter()
    hand = []
    with one_blas_thread():
        for s in range(0, frames, 256):
            block = compute_frames(scene, q[s : s + 256], poses[s : s + 256], valid[s : s + 256])
            hand.append(block.point_cloud[:, :1024].astype(np.float64))
    fast = frames / (time.perf_counter() - t0)
    ok = valid[:, 0]
    field, bound = scene.fields[0], scene.prox.bound_m
    t0 = time.perf_counter()
    for s in range(0, frames, 256):
        h = hand[s // 256]
        T = poses[s : s + 256][ok[s : s + 256], 0]  # base -> object frame: (p - t) R
        local = np.matmul(h[ok[s : s + 256]] - T[:, None, :3, 3], T[:, :3, :3])
        field.tree.query(local.reshape(-1, 3), k=1, distance_upper_bound=bound, workers=1)
    floor = frames / (time.perf_counter() - t0)
    trees = {"dataset.zarr": None} | ({"baseline.zarr": args.baseline} if args.baseline is not None else {})
    walls: dict[str, list[float]] = {name: [] for name in trees}
    for _ in range(args.repeat):  # alternately, so that both see the same machine
        for name, tree in trees.items():
            walls[name].append(_command(folder, name, tree))
    command = frames / statistics.median(walls["dataset.zarr"])
    runs = lambda name: ", ".join(f"{w:.2f}" for w in walls[name])  # noqa: E731
    print(f"floor (one bounded KD query of all hand points per frame, 1 thread): {floor:,.0f} frames/s")
    print(f"fast path (compute_frames in memory, 1 thread): {fast:,.0f} frames/s = {fast / floor:.2f}x the floor")
    print(
        f"pdx build-dataset end to end (median of {args.repeat} runs: {runs('dataset.zarr')} s): "
        f"{command:,.0f} frames/s = {command / floor:.2f}x the floor"
    )
    if args.baseline is not None:
        base = frames / statistics.median(walls["baseline.zarr"])
        import zarr

        a, b = (zarr.open_group(str(folder / n), mode="r") for n in ("dataset.zarr", "baseline.zarr"))
        worst = max(
            float(np.nanmax(np.abs(a[f"data/{k}"][...] - b[f"data/{k}"][...]), initial=0.0))
            for k in ("point_cloud", "hand_eta", "prox")
        )
        print(
            f"baseline {args.baseline} (runs {runs('baseline.zarr')} s): {base:,.0f} frames/s; "
            f"speed-up {command / base:.2f}x; largest difference in point_cloud, hand_eta, prox: {worst:.1e}"
        )


def speed(args: argparse.Namespace, urdf: Path) -> None:
    hand = UrdfHand(urdf)
    samples = sample_links(hand.meshes, hand.link_names, args.hand_points, 0)
    scene = Scene(
        hand,
        hand.link_names,
        samples,
        derived_regions(samples.link, hand.link_names, hand.parent),
        [ObjectField(can_mesh(), args.object_points, 1, True)],
        ["can"],
        SAMPLE_JOINT_NAMES,
        ProximityConfig(),
        np.array([0]),
    )
    cycles = int(np.ceil(args.frames / 30 / 7.5))
    demo = Demonstration(0, 0.0, cycles=cycles)
    t = np.arange(args.frames) / 30.0
    q, poses = demo.joint_pos(t), demo.object_pose_base(t)[:, None]
    valid = np.ones((len(t), 1), bool)
    compute_frames(scene, q[:64], poses[:64], valid[:64])  # warm-up
    t0 = time.perf_counter()
    with one_blas_thread():
        for s in range(0, len(t), 256):
            compute_frames(scene, q[s : s + 256], poses[s : s + 256], valid[s : s + 256])
    fast_s = time.perf_counter() - t0
    fast_fps = len(t) / fast_s
    print(
        f"fast path: {len(t)} frames, {args.hand_points} hand + {args.object_points} object points: "
        f"{fast_s:.2f} s, {fast_fps:,.0f} frames/s"
    )

    pick = np.linspace(0, len(t) - 1, args.reference_frames).astype(int)
    t0 = time.perf_counter()
    ref_hand = reference_hand_points(urdf, SAMPLE_JOINT_NAMES, q[pick], hand.link_names, samples.link, samples.points)
    d_ref = reference_distances(ref_hand, poses[pick], [can_mesh()], [scene.fields[0].samples])
    ref_s = time.perf_counter() - t0
    ref_fps = len(pick) / ref_s
    print(f"reference: {len(pick)} frames: {ref_s:.2f} s, {ref_fps:,.1f} frames/s")
    print(f"speed-up: {fast_fps / ref_fps:,.0f}x")

    hand_fast = hand_points_base(scene, q[pick])
    link_T = scene.hand.link_poses(scene.joint_names, q[pick], scene.links)
    link, points, bound = scene.samples.link, scene.samples.points, scene.prox.bound_m
    d_fast = hand_distances(link_T, link, points, poses[pick], valid[pick], scene.fields, bound)
    near = d_ref < scene.prox.bound_m
    print(
        f"largest differences: hand points {np.abs(hand_fast - ref_hand).max():.2e} m, distances within the "
        f"bound {np.abs(d_fast[near] - d_ref[near]).max():.2e} m over {near.sum()} points, "
        f"beyond it {np.isinf(d_fast[~near]).mean():.3f} of {np.sum(~near)} points get eta = 0"
    )


def memory(urdf: Path) -> None:
    from pipelines.artifacts import CALIBRATED_OBJECT, ArtifactWriter, plan_output
    from pipelines.ingest.step import IngestRequest, run_ingest
    from pipelines.synthetic.recordings import write_demo_recording
    from pipelines.synthetic.views import look_at

    T_base_cam = look_at(np.array([0.5, -0.6, 0.55]), np.array([0.5, 0.0, 0.05]))
    for factor in (1, 10):
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            recs = []
            for k in range(4 * factor):
                rec = d / f"demo{k}.mcap"
                write_demo_recording(
                    rec, Demonstration(k % 4, 1765500000.0 + 100 * k), T_base_cam, np.random.default_rng(k)
                )
                recs.append(rec)
            run_ingest(IngestRequest(recordings=tuple(recs)), d / "episodes.zarr")
            can = can_mesh()
            with ArtifactWriter(plan_output(d / "object.zarr", CALIBRATED_OBJECT, {}, [])) as w:
                w.array("vertices", can.vertices)
                w.array("faces", can.faces.astype(np.int32))
                for name in ("ratios", "extents_rgbd", "extents_mesh", "views/points_kept", "views/points_removed"):
                    w.array(name, np.ones(3))
                w.attrs(kappa=1.0)
            out = subprocess.run(
                [sys.executable, "-c", _CHILD, str(d), str(urdf), "512", "1"],
                capture_output=True,
                text=True,
                check=True,
            )
            rss, _ = map(float, out.stdout.split())
            print(f"memory: {4 * factor} episodes ({factor}x the sample): peak RSS {rss:.0f} MiB")
            if factor == 10:
                for workers in (1, 2):
                    out = subprocess.run(
                        [sys.executable, "-c", _CHILD, str(d), str(urdf), "1024", str(workers)],
                        capture_output=True,
                        text=True,
                        check=True,
                    )
                    _, fps = map(float, out.stdout.split())
                    print(
                        f"end to end: pdx build-dataset, {4 * factor} episodes, 1024 + 1024 points, "
                        f"--workers {workers}: {fps:,.0f} frames/s (worker start-up and writing included)"
                    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=30, help="generated grasps for the end-to-end figures")
    parser.add_argument("--baseline", type=Path, default=None, help="a checkout of older code to compare with")
    parser.add_argument("--repeat", type=int, default=3, help="end-to-end runs of each command (median)")
    parser.add_argument("--frames", type=int, default=3000)
    parser.add_argument("--reference-frames", type=int, default=60)
    parser.add_argument("--hand-points", type=int, default=1024)
    parser.add_argument("--object-points", type=int, default=1024)
    parser.add_argument("--memory", action="store_true")
    args = parser.parse_args()
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores; python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as tmp:
        end_to_end(args, Path(tmp) / "dexterous")
        urdf = write_hand(Path(tmp))
        speed(args, urdf)
        if args.memory:
            memory(urdf)


if __name__ == "__main__":
    main()
