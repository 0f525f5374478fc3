"""The ``build-dataset`` step: episodes + calibrated objects + hand model -> a ``dataset`` artifact.

Per frame (seed Sec. 4.1, App. A.3): the interaction cloud o^p = P^o ∪ P^h (hand samples moved by
FK, object samples moved by their poses, base frame), per-hand-point proximity eta, region means
o^prox = [gamma^1 .. gamma^K], the phase label o^traj = 1[gamma_palm > tau], state and action.
Episodes are processed in chunks of frames and written slab by slab: memory does not grow with
the number of episodes.
"""

from __future__ import annotations

import collections
import multiprocessing
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from pipelines.artifacts import (
    DATASET,
    EPISODES,
    SCENE_CLOUD,
    Artifact,
    ArtifactWriter,
    SlabArray,
    artifact_input,
    file_input,
    open_artifact,
    plan_output,
)
from pipelines.dataset.interaction import (
    FrameBlock,
    Scene,
    build_scene,
    compute_frames,
    match_objects,
    one_blas_thread,
    phase_label,
)
from pipelines.dataset.request import BuildRequest
from pipelines.errors import PdxError, input_error
from pipelines.workers import end_with_parent

Progress = Callable[[str], None]
CHUNK_FRAMES = 256
# blocks computed at once on threads (numpy and the KD-tree release the GIL for most of a block's
# work): two on two cores, beside the writer thread (docs/dataset.md)
COMPUTE_THREADS = 2
# blocks computed ahead of the writer, and blocks queued for it (each ~7 MB at 2,048 points): a deep pipe
# keeps both cores busy while the writer or a compute thread waits (8 instead of 2: 7.0 -> 6.3 s, benchmark)
BLOCKS_AHEAD = 8


_WORKER: dict[str, Any] = {}


def _worker_init(req: BuildRequest, joint_names: list[str], tracked: list[str]) -> None:
    end_with_parent()
    threadpool_limits(1, user_api="blas")  # one core per worker process (one_blas_thread)
    _WORKER["scene"] = build_scene(req, joint_names, tracked, req.episodes, query_threads=1)


def _worker_episode(args: tuple[np.ndarray, np.ndarray, np.ndarray]) -> FrameBlock:
    return _episode_blocks(_WORKER["scene"], *args)


def _episode_blocks(scene: Scene, q: np.ndarray, poses: np.ndarray, valid: np.ndarray) -> FrameBlock:
    """One episode's outputs, computed chunk by chunk (in a worker process)."""
    blocks = [
        compute_frames(scene, q[s : s + CHUNK_FRAMES], poses[s : s + CHUNK_FRAMES], valid[s : s + CHUNK_FRAMES])
        for s in range(0, len(q), CHUNK_FRAMES)
    ]
    return FrameBlock(*(np.concatenate([getattr(b, k) for b in blocks]) for k in FrameBlock.FIELDS))


def shard_episodes(count: int, spec: tuple[int, int] | None, episodes: Path) -> list[int]:
    """Indices of the episodes a build covers: all of them, or those of shard ``spec`` = (I, N)."""
    if spec is None:
        return list(range(count))
    index, n = spec
    chosen = list(range(index, count, n))
    if not chosen:
        raise input_error(episodes, f"--shard {index}/{n}: has no episodes (the artifact holds {count})")
    return chosen


class BlockWriter:
    """Writes computed blocks, which arrive in frame order, as whole chunks of the output arrays (a block
    that ends inside a chunk waits for the next, so no chunk is decompressed and written twice), on a
    thread of its own at most ``depth`` chunks behind the caller: zarr's compression and file writes
    release the GIL, so on two cores they overlap the next block's geometry. An error in a write is
    raised in the caller, at its next ``put`` or at the end of the ``with``."""

    def __init__(self, write: Callable[[int, FrameBlock], None], chunk: int, depth: int = 2) -> None:
        self._write, self._chunk = write, chunk
        self._pending: list[FrameBlock] = []
        self._start = self._end = 0
        self._queue: queue.Queue[tuple[int, FrameBlock] | None] = queue.Queue(depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="pdx-block-writer", daemon=True)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._write(*item)
                except BaseException as exc:  # re-raised in the caller
                    self._error = exc

    def _check(self) -> None:
        if self._error is not None:
            raise self._error

    def _send(self, upto: int) -> None:
        """Queue frames [start, upto) of the pending blocks; keep the rest pending."""
        if upto <= self._start:
            return
        if len(self._pending) == 1 and len(self._pending[0].valid) == upto - self._start:  # a whole chunk: as is
            self._queue.put((self._start, self._pending[0]))
            self._pending, self._start = [], upto
            return
        whole = FrameBlock(*(np.concatenate([getattr(b, k) for b in self._pending]) for k in FrameBlock.FIELDS))
        n = upto - self._start
        self._queue.put((self._start, FrameBlock(*(getattr(whole, k)[:n] for k in FrameBlock.FIELDS))))
        rest = FrameBlock(*(getattr(whole, k)[n:] for k in FrameBlock.FIELDS))
        self._pending, self._start = ([rest] if len(rest.valid) else []), upto

    def put(self, start: int, block: FrameBlock) -> None:
        """Take the block of frames [start, start + len(block)); ``start`` continues the previous block."""
        self._check()
        if start != self._end:
            raise ValueError(f"blocks must arrive in frame order: expected frame {self._end}, got {start}")
        self._pending.append(block)
        self._end += len(block.valid)
        self._send(self._end // self._chunk * self._chunk)

    def __enter__(self) -> BlockWriter:
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self._send(self._end)
        finally:
            self._queue.put(None)
            self._thread.join()
        if exc_type is None:
            self._check()


def copy_rows(art: Artifact, name: str, ranges: list[tuple[int, int]], dst: SlabArray, chunk: int) -> None:
    """Write the rows ``ranges`` ([a, b) in order) of ``art``'s array ``name`` to ``dst`` from row 0, in
    whole chunks of ``chunk`` rows and slabs of at most about 32 MB (few, large reads and writes)."""
    arr = art.array(name)
    row_bytes = arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
    slab = chunk * max(1, (32 * 2**20) // max(1, chunk * row_bytes))
    pending: list[np.ndarray] = []
    held = at = 0
    merged: list[tuple[int, int]] = []  # adjacent ranges as one (all episodes, unsharded: one range)
    for a, b in ranges:
        if merged and merged[-1][1] == a:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    for a, b in merged:
        for s in range(a, b, slab):
            pending.append(art.read(name, slice(s, min(s + slab, b))))
            held += len(pending[-1])
            if held >= slab:
                rows = np.concatenate(pending)
                n = held // chunk * chunk
                dst[at : at + n] = rows[:n]
                at, pending, held = at + n, [rows[n:]], held - n
    if held:
        dst[at : at + held] = np.concatenate(pending)


@dataclass(frozen=True)
class BuildOutcome:
    path: Path
    up_to_date: bool
    frames: int = 0
    seconds: float = 0.0
    regions: list[str] = field(default_factory=list)
    derived_regions: bool = False


FramesProgress = Callable[[int, int, int, int, float], None]


def run_build_dataset(
    req: BuildRequest,
    out: Path,
    force: bool = False,
    progress: Progress | None = None,
    frames_progress: FramesProgress | None = None,
) -> BuildOutcome:
    """Run the build-dataset step; does nothing when ``out`` is up to date (unless ``force``).

    ``frames_progress(episode, episodes, done, frames, frames_per_s)`` is called after every chunk
    (after every episode with ``workers > 1``); without it one line per episode goes to ``progress``.
    """
    req.check()
    say = progress or (lambda _m: None)
    episodes_art = open_artifact(req.episodes, EPISODES)
    all_ends = episodes_art.read("meta/episode_ends")
    chosen = shard_episodes(len(all_ends), req.shard_spec(), req.episodes)
    meta = episodes_art.root["meta"].attrs.asdict()
    joint_names, tracked = list(meta["joint_names"]), list(meta["object_names"])
    object_paths = match_objects(req, tracked, req.episodes)
    object_arts = [open_artifact(p, None) for p in object_paths]
    for p, a in zip(object_paths, object_arts, strict=True):
        if a.meta.kind != "calibrated-object":
            raise input_error(p, f"expected a 'calibrated-object' artifact, found '{a.meta.kind}'")
    scene = build_scene(req, joint_names, tracked, req.episodes)
    inputs = [artifact_input("episodes", episodes_art)]
    inputs += [artifact_input(f"object[{n}]", a) for n, a in zip(tracked, object_arts, strict=True)]
    inputs.append(file_input("hand", req.hand))
    inputs += [file_input(f"hand-mesh[{i}]", p) for i, p in enumerate(scene.hand.mesh_files)]
    if req.regions is not None:
        inputs.append(file_input("regions", req.regions))
    plan = plan_output(out, DATASET, req.params(), inputs, force)
    if plan.up_to_date:
        return BuildOutcome(out, True)
    if req.regions is None:
        say(
            "regions derived from the link tree: "
            + ", ".join(f"{n} ({c} pts)" for n, c in zip(scene.regions.names, scene.regions.sizes, strict=True))
        )

    source = [(0 if e == 0 else int(all_ends[e - 1]), int(all_ends[e])) for e in chosen]  # frames in the episodes
    ends = np.cumsum([b - a for a, b in source]).astype(np.int64)
    total = int(ends[-1]) if len(ends) else 0
    n_hand = len(scene.samples.points)
    n_points = n_hand + req.object_points * len(tracked)
    K = len(scene.regions.names)
    chunk = min(CHUNK_FRAMES, max(1, total))
    start_time = time.perf_counter()
    with ArtifactWriter(plan, zarr_format=req.zarr_format) as w:
        cloud = w.create(
            "data/point_cloud", (total, n_points, 3), np.float32, (chunk, n_points, 3), units="m", frame="base"
        )
        eta_arr = w.create("data/hand_eta", (total, n_hand), np.float32, (chunk, n_hand))
        prox_arr = w.create("data/prox", (total, K), np.float32, (chunk, K))
        traj_arr = w.create("data/traj", (total,), np.uint8, (chunk,))
        valid_arr = w.create("data/valid", (total,), bool, (chunk,), fill_value=False)
        for name, key, units in (
            ("data/timestamp", "timestamp", "s"),
            ("data/state", "joint_pos", None),
            ("data/action", "action", None),
            ("data/object_pose", "object_pose", "m"),
        ):
            a = episodes_art.array(f"data/{key}")
            shape = (total, *a.shape[1:])
            dst = w.create(name, shape, a.dtype, (chunk, *a.shape[1:]), **({"units": units} if units else {}))
            copy_rows(episodes_art, f"data/{key}", source, dst, chunk)
        if SCENE_CLOUD in episodes_art.root:  # a depth camera's cloud, passed through (the dp3 variant reads it)
            a = episodes_art.array(SCENE_CLOUD)
            dst = w.create(SCENE_CLOUD, (total, *a.shape[1:]), a.dtype, (chunk, *a.shape[1:]), **a.attrs.asdict())
            copy_rows(episodes_art, SCENE_CLOUD, source, dst, chunk)
        bounds = [(int(end) - (b0 - a0), int(end)) for (a0, b0), end in zip(source, ends, strict=True)]

        def write_block(start: int, block: FrameBlock) -> None:
            stop = start + len(block.valid)
            cloud[start:stop] = block.point_cloud
            eta_arr[start:stop] = block.hand_eta
            prox_arr[start:stop] = block.prox
            valid_arr[start:stop] = block.valid
            traj_arr[start:stop] = phase_label(block.prox, scene.regions.palm, scene.regions.sizes, req.tau_palm)

        inputs = ("joint_pos", "object_pose", "pose_valid")
        arrays = [episodes_art.array(f"data/{n}") for n in inputs]
        row_bytes = sum(a.dtype.itemsize * int(np.prod(a.shape[1:])) for a in arrays)
        span_rows = max(1, (32 * 2**20) // row_bytes)
        span: dict[str, Any] = {"at": 0, "stop": 0, "values": ()}  # source rows read at once, ~32 MB at most

        def episode_inputs(e: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            a, b = source[e]  # frames in the episodes artifact
            if not span["at"] <= a < b <= span["stop"]:  # read this episode and the adjacent ones that fit
                stop, k = b, e
                while k + 1 < len(source) and source[k + 1][0] == stop and source[k + 1][1] - a <= span_rows:
                    k, stop = k + 1, source[k + 1][1]
                span.update(at=a, stop=stop, values=[episodes_art.read(f"data/{n}", slice(a, stop)) for n in inputs])
            q, poses, ok = (v[a - span["at"] : b - span["at"]] for v in span["values"])
            return q, poses, ok.astype(bool)

        def report(e: int, done: int, a: int, b: int) -> None:
            fps = (a + done) / max(1e-9, time.perf_counter() - start_time)
            if frames_progress is not None:
                frames_progress(e, len(bounds), done, b - a, fps)
            elif done == b - a:
                say(f"episode {e + 1}/{len(bounds)}: {b - a} frames ({fps:,.0f} frames/s so far)")

        if req.workers > 1:  # whole episodes per worker process; each holds one episode's outputs
            # spawn, not fork: open3d (and torch, where loaded) hold thread pools a forked child would inherit locked
            with ProcessPoolExecutor(
                req.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
                initargs=(req, joint_names, tracked),
            ) as pool:
                results = pool.map(_worker_episode, (episode_inputs(e) for e in range(len(bounds))))
                with BlockWriter(write_block, chunk) as writer:
                    for e, ((a, b), block) in enumerate(zip(bounds, results, strict=True)):
                        writer.put(a, block)
                        report(e, b - a, a, b)
        else:  # chunk by chunk: memory does not grow with episode length or count
            writer = BlockWriter(write_block, chunk, depth=BLOCKS_AHEAD)
            with writer, ThreadPoolExecutor(COMPUTE_THREADS) as pool, one_blas_thread():
                running: collections.deque[tuple[int, int, int, Future[FrameBlock]]] = collections.deque()

                def take() -> None:  # the oldest block, in frame order, to the writer
                    e, s, t, job = running.popleft()
                    writer.put(s, job.result())
                    report(e, t - bounds[e][0], *bounds[e])

                for e, (a, b) in enumerate(bounds):
                    q, poses, pose_valid = episode_inputs(e)
                    # blocks end on the output's chunk boundaries, so that most are written as they are
                    cuts = [a, *range((a // chunk + 1) * chunk, b, chunk), b]
                    for s, t in zip(cuts[:-1], cuts[1:], strict=True):
                        sl = slice(s - a, t - a)
                        running.append((e, s, t, pool.submit(compute_frames, scene, q[sl], poses[sl], pose_valid[sl])))
                        if len(running) > BLOCKS_AHEAD:
                            take()
                while running:
                    take()
        w.array("meta/episode_ends", ends.astype(np.int64))
        w.array("meta/split", episodes_art.array("meta/split")[...][chosen], values=["train", "val"])
        w.array("meta/source_episode", np.asarray(chosen, np.int64))
        part = np.concatenate([scene.samples.link] + [np.full(req.object_points, -1 - o) for o in range(len(tracked))])
        w.array("meta/point_part", part.astype(np.int32))
        w.array("meta/hand_region", scene.regions.index.astype(np.int32))
        w.array("meta/region_sizes", scene.regions.sizes.astype(np.int64))
        w.array("meta/hand_points_link", scene.samples.points.astype(np.float32), units="m", frame="link")
        w.group_attrs(
            "meta",
            region_names=scene.regions.names,
            joint_names=joint_names,
            action_names=list(meta["action_names"]),
            link_names=scene.links,
            object_names=tracked,
            goal_names=list(req.goals),
            episodes=[
                {"source": e.get("source"), "digest": e.get("digest")} for e in (meta["episodes"][i] for i in chosen)
            ],
        )
        valid_all = valid_arr[...]
        traj_all = traj_arr[...]
        w.attrs(
            sigma=req.sigma_m,
            tau_palm=req.tau_palm,
            frames=total,
            episodes=len(ends),
            invalid_frames=int(np.sum(~valid_all)),
            contact_fraction=float(traj_all[valid_all].mean()) if valid_all.any() else 0.0,
        )
    seconds = time.perf_counter() - start_time
    return BuildOutcome(out, False, total, seconds, scene.regions.names, req.regions is None)


def relabel(dataset: Path, tau: float, out: Path, force: bool = False) -> BuildOutcome:
    """``pdx label``: a new dataset artifact with o^traj recomputed for ``tau``; clouds are copied, not rebuilt."""
    if not 0 < tau < 1:
        raise PdxError(f"--tau must be in (0, 1), got {tau}")
    art = open_artifact(dataset, DATASET)
    names = list(art.root["meta"].attrs["region_names"])
    palm = np.array([k for k, n in enumerate(names) if n == "palm" or n.startswith("palm.")])
    sizes = art.array("meta/region_sizes")[...]
    params = {**art.meta.params, "tau_palm": tau, "relabelled_from": art.meta.digest}
    plan = plan_output(out, DATASET, params, [artifact_input("dataset", art)], force)
    if plan.up_to_date:
        return BuildOutcome(out, True)
    start = time.perf_counter()
    fmt = 2 if art.root.metadata.zarr_format == 2 else 3
    with ArtifactWriter(plan, zarr_format=fmt) as w:
        for name, arr in art.arrays():
            dst = w.create(name, arr.shape, arr.dtype, tuple(arr.chunks), **arr.attrs.asdict())
            step = arr.chunks[0] if arr.ndim else 1
            for s in range(0, arr.shape[0] if arr.ndim else 1, step):
                block = arr[s : s + step]
                if name == "data/traj":
                    block = phase_label(art.array("data/prox")[s : s + step], palm, sizes, tau)
                dst[s : s + step] = block
        for gname in ("meta",):
            w.group_attrs(gname, **art.root[gname].attrs.asdict())
        valid = art.array("data/valid")[...]
        traj = phase_label(art.array("data/prox")[...], palm, sizes, tau)
        w.attrs(**{**art.attrs, "tau_palm": tau, "contact_fraction": float(traj[valid].mean()) if valid.any() else 0.0})
    return BuildOutcome(out, False, int(art.array("data/traj").shape[0]), time.perf_counter() - start, names)
