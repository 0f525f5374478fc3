"""The ``build-dataset`` step: episodes + calibrated objects + hand model -> a ``dataset`` artifact.

Per frame (seed Sec. 4.1, App. A.3): the interaction cloud o^p = P^o ∪ P^h (hand samples moved by
FK, object samples moved by their poses, base frame), per-hand-point proximity eta, region means
o^prox = [gamma^1 .. gamma^K], the phase label o^traj = 1[gamma_palm > tau], state and action.
Episodes are processed in chunks of frames and written slab by slab: memory does not grow with
the number of episodes.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.artifacts import (
    DATASET,
    EPISODES,
    Artifact,
    ArtifactWriter,
    artifact_input,
    file_input,
    open_artifact,
    plan_output,
)
from pipelines.calibration.step import load_calibrated_object
from pipelines.errors import PdxError, input_error
from pipelines.geometry.hand_model import Hand, LinkSamples, load_hand, sample_links
from pipelines.geometry.proximity import ObjectField, ProximityConfig, hand_distances, kernel, region_means
from pipelines.geometry.regions import Regions, derived_regions, regions_from_file

Progress = Callable[[str], None]
CHUNK_FRAMES = 256


@dataclass(frozen=True)
class BuildRequest:
    """What to build. ``objects`` pairs each tracked object name (None: by position) with its artifact."""

    episodes: Path
    objects: tuple[tuple[str | None, Path], ...]
    hand: Path
    regions: Path | None = None
    sigma_m: float = 0.01
    tau_palm: float = 0.1
    hand_points: int = 512
    object_points: int = 512
    geometry: str = "collision"
    package_dirs: dict[str, Path] = field(default_factory=dict)
    hand_root: str | None = None
    inside_test: bool = True
    seed: int = 0
    workers: int = 1
    zarr_format: int = 3
    goals: tuple[str, ...] = ()     # tracked objects that are goal markers: in the cloud, not in proximity

    def params(self) -> dict[str, Any]:
        return {
            "sigma_m": self.sigma_m, "tau_palm": self.tau_palm, "hand_points": self.hand_points,
            "object_points": self.object_points, "geometry": self.geometry, "hand_root": self.hand_root,
            "inside_test": self.inside_test, "seed": self.seed, "zarr_format": self.zarr_format,
            "cutoff_sigmas": ProximityConfig().cutoff_sigmas, "goals": list(self.goals),
        }

    def check(self) -> None:
        if not 0 < self.sigma_m <= 1.0:
            raise PdxError(f"--sigma must be in (0, 1] metres, got {self.sigma_m}")
        if not 0 < self.tau_palm < 1:
            raise PdxError(f"--tau must be in (0, 1), got {self.tau_palm}")
        if self.hand_points < 1 or self.object_points < 1:
            raise PdxError("--hand-points and --object-points must be positive")
        if self.workers < 1:
            raise PdxError(f"--workers must be 1 or more, got {self.workers}")
        if self.zarr_format not in (2, 3):
            raise PdxError(f"--zarr-format must be 2 or 3, got {self.zarr_format}")
        if not self.objects:
            raise PdxError("--object: at least one calibrated object is needed")


@dataclass
class Scene:
    """Everything per-frame work needs, built once (and rebuilt identically in worker processes)."""

    hand: Hand
    links: list[str]
    samples: LinkSamples
    regions: Regions
    fields: list[ObjectField]
    object_names: list[str]
    joint_names: list[str]
    prox: ProximityConfig
    contact_objects: np.ndarray     # indices of the tracked objects that proximity measures (not the goals)


def _match_objects(req: BuildRequest, tracked: list[str]) -> list[Path]:
    named = {n: p for n, p in req.objects if n is not None}
    positional = [p for n, p in req.objects if n is None]
    if named and positional:
        raise PdxError("--object: give all objects as NAME=PATH or all by position, not a mix")
    if named:
        unknown = sorted(set(named) - set(tracked))
        if unknown:
            raise PdxError(f"--object: {', '.join(unknown)} not tracked in {req.episodes} (tracked: "
                           f"{', '.join(tracked)})")
        lacking = [n for n in tracked if n not in named]
        if lacking:
            raise PdxError(f"--object: no calibrated object for tracked {', '.join(lacking)}")
        return [named[n] for n in tracked]
    if len(positional) != len(tracked):
        raise PdxError(f"--object: {len(positional)} given, but {req.episodes} tracks {len(tracked)} "
                       f"({', '.join(tracked)})")
    return positional


def build_scene(req: BuildRequest, joint_names: list[str], tracked: list[str], query_threads: int = -1) -> Scene:
    """Load the hand and the objects, draw the samples, assign regions (deterministic)."""
    hand = load_hand(req.hand, req.geometry, req.package_dirs)
    links = hand.subtree(req.hand_root) if req.hand_root else list(hand.link_names)
    sampled = {n: m for n, m in hand.meshes.items() if n in links}
    samples = sample_links(sampled, links, req.hand_points, req.seed)
    hand.check_joints(joint_names)  # fails early on a name mismatch
    if req.regions is not None:
        rest = hand.link_poses(joint_names, np.zeros((1, len(joint_names))), links)[0]
        R, t = rest[samples.link, :3, :3], rest[samples.link, :3, 3]
        rest_points = np.einsum("nij,nj->ni", R, samples.points) + t
        regions = regions_from_file(req.regions, samples.link, links, rest_points, req.seed)
    else:
        regions = derived_regions(samples.link, links, hand.parent)
    unknown = sorted(set(req.goals) - set(tracked))
    if unknown:
        raise PdxError(f"--goal: {', '.join(unknown)} not tracked in {req.episodes} (tracked: {', '.join(tracked)})")
    if set(req.goals) == set(tracked):
        raise PdxError("--goal: every tracked object is a goal; proximity needs at least one object")
    fields = []
    for o, (name, path) in enumerate(zip(tracked, _match_objects(req, tracked), strict=True)):
        obj = load_calibrated_object(path)
        fields.append(ObjectField(obj.mesh_m, req.object_points, req.seed + 1 + o, req.inside_test, name,
                                  query_threads))
    contact = np.array([o for o, n in enumerate(tracked) if n not in req.goals], dtype=np.int64)
    return Scene(hand, links, samples, regions, fields, tracked, joint_names,
                 ProximityConfig(sigma_m=req.sigma_m, inside_test=req.inside_test), contact)


@dataclass
class FrameBlock:
    """Per-frame outputs for a block of frames."""

    point_cloud: np.ndarray   # (F, N, 3) float32
    hand_eta: np.ndarray      # (F, N_h) float32
    prox: np.ndarray          # (F, K) float32
    valid: np.ndarray         # (F,) bool


def hand_points_base(scene: Scene, joint_pos: np.ndarray) -> np.ndarray:
    """Hand samples (F, N_h, 3) in the base frame, float64, for joint values (F, J)."""
    link_T = scene.hand.link_poses(scene.joint_names, joint_pos, scene.links)     # (F, L, 4, 4)
    out = np.empty((len(joint_pos), len(scene.samples.points), 3))
    for li in np.unique(scene.samples.link):
        sel = scene.samples.link == li
        T = link_T[:, li]
        out[:, sel] = np.matmul(scene.samples.points[sel], np.swapaxes(T[:, :3, :3], 1, 2)) + T[:, None, :3, 3]
    return out


def compute_frames(scene: Scene, joint_pos: np.ndarray, poses: np.ndarray, pose_valid: np.ndarray) -> FrameBlock:
    """Interaction cloud, eta and region proximity for frames (F) of joint values and object poses.

    Every tracked object's samples enter the cloud; proximity measures only the contact objects
    (a goal marker is seen, never touched)."""
    hand = hand_points_base(scene, joint_pos)
    valid = pose_valid.all(axis=1)
    c = scene.contact_objects
    d = hand_distances(hand, poses[:, c], pose_valid[:, c], [scene.fields[o] for o in c], scene.prox.bound_m)
    eta = kernel(d, scene.prox.sigma_m)
    gamma = region_means(eta, scene.regions.index, len(scene.regions.names))
    objects = []
    for o, f in enumerate(scene.fields):
        T = poses[:, o]
        objects.append(np.matmul(f.samples, np.swapaxes(T[:, :3, :3], 1, 2)) + T[:, None, :3, 3])
    cloud = np.concatenate([hand, *objects], axis=1)
    return FrameBlock(cloud.astype(np.float32), eta.astype(np.float32), gamma.astype(np.float32), valid)


def scene_of_dataset(dataset: Artifact) -> Scene:
    """The build-dataset scene of a ``dataset`` artifact (same hand model, objects, samples, regions), rebuilt
    from its lineage (through ``pdx label``'s relabelled copies) and checked against the stored hand samples;
    a PdxError naming a missing input."""
    roles = {i.role: Path(i.path) for i in dataset.meta.inputs}
    if "hand" not in roles and "dataset" in roles:       # a relabelled dataset: the scene of its source
        if not roles["dataset"].exists():
            raise input_error(roles["dataset"], f"the source dataset of {dataset.path} is missing")
        return scene_of_dataset(open_artifact(roles["dataset"], DATASET))
    if "hand" not in roles:
        raise input_error(dataset.path, "the dataset's lineage names no hand model")
    for role in ["hand"] + [r for r in roles if r.startswith("object[")]:
        if not roles[role].exists():
            raise input_error(roles[role], f"the dataset's {role} input is missing (run from the folder "
                                           "build-dataset ran in)")
    p = dataset.meta.params
    objects = tuple((r[len("object["):-1], path) for r, path in roles.items() if r.startswith("object["))
    req = BuildRequest(episodes=roles["episodes"], objects=objects, hand=roles["hand"], regions=roles.get("regions"),
                       sigma_m=p["sigma_m"], tau_palm=p["tau_palm"], hand_points=p["hand_points"],
                       object_points=p["object_points"], geometry=p["geometry"], hand_root=p["hand_root"],
                       inside_test=p["inside_test"], seed=p["seed"], goals=tuple(p.get("goals", ())))
    meta = dataset.root["meta"].attrs
    scene = build_scene(req, list(meta["joint_names"]), list(meta["object_names"]))
    stored = dataset.array("meta/hand_points_link")[...]
    if stored.shape != scene.samples.points.shape or not np.allclose(stored, scene.samples.points, atol=1e-6):
        raise input_error(roles["hand"], "hand samples differ from the ones the dataset was built with "
                                         "(the hand model changed since)")
    return scene


def end_effector_shift(scene: Scene, joint_pos: np.ndarray, shift_m: float, rng: np.random.Generator,
                       eps: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Joint values (F, J) that move the palm's centroid by ``shift_m`` metres in a random direction (the
    least-norm joint change through the kinematics' numerical Jacobian) and the moved hand samples
    (F, N_h, 3), base frame: an end-effector deviation as the cloud and the joint state would show it."""
    F, J = joint_pos.shape
    palm = np.isin(scene.regions.index, scene.regions.palm)
    nudged = joint_pos[:, None, :] + eps * np.eye(J)[None]
    both = hand_points_base(scene, np.concatenate([joint_pos, nudged.reshape(F * J, J)]))
    centre = both[:F, palm].mean(1)
    jac = (both[F:, palm].mean(1).reshape(F, J, 3) - centre[:, None]) / eps        # (F, J, 3)
    d = rng.normal(size=(F, 3))
    d *= shift_m / np.linalg.norm(d, axis=1, keepdims=True)
    dq = np.einsum("fji,fi->fj", np.linalg.pinv(np.swapaxes(jac, 1, 2)), d)
    moved = joint_pos + dq
    return moved, hand_points_base(scene, moved)


def phase_label(prox: np.ndarray, regions_palm: np.ndarray, sizes: np.ndarray, tau: float) -> np.ndarray:
    """o^traj = 1[gamma_palm > tau], gamma_palm the point-weighted mean over the palm region(s)."""
    w = sizes[regions_palm] / sizes[regions_palm].sum()
    palm = np.nan_to_num(prox[:, regions_palm].astype(np.float64), nan=0.0) @ w
    return (palm > tau).astype(np.uint8)


_WORKER: dict[str, Any] = {}


def _worker_init(req: BuildRequest, joint_names: list[str], tracked: list[str]) -> None:
    import torch

    torch.set_num_threads(1)  # one core per worker process
    _WORKER["scene"] = build_scene(req, joint_names, tracked, query_threads=1)


def _worker_episode(args: tuple[np.ndarray, np.ndarray, np.ndarray]) -> FrameBlock:
    return _episode_blocks(_WORKER["scene"], *args)


def _episode_blocks(scene: Scene, q: np.ndarray, poses: np.ndarray, valid: np.ndarray) -> FrameBlock:
    """One episode's outputs, computed chunk by chunk (in a worker process)."""
    blocks = [compute_frames(scene, q[s:s + CHUNK_FRAMES], poses[s:s + CHUNK_FRAMES], valid[s:s + CHUNK_FRAMES])
              for s in range(0, len(q), CHUNK_FRAMES)]
    return FrameBlock(*(np.concatenate([getattr(b, k) for b in blocks]) for k in
                        ("point_cloud", "hand_eta", "prox", "valid")))


@dataclass(frozen=True)
class BuildOutcome:
    path: Path
    up_to_date: bool
    frames: int = 0
    seconds: float = 0.0
    regions: list[str] = field(default_factory=list)
    derived_regions: bool = False


FramesProgress = Callable[[int, int, int, int, float], None]


def run_build_dataset(req: BuildRequest, out: Path, force: bool = False, progress: Progress | None = None,
                      frames_progress: FramesProgress | None = None) -> BuildOutcome:
    """Run the build-dataset step; does nothing when ``out`` is up to date (unless ``force``).

    ``frames_progress(episode, episodes, done, frames, frames_per_s)`` is called after every chunk
    (after every episode with ``workers > 1``); without it one line per episode goes to ``progress``.
    """
    req.check()
    say = progress or (lambda _m: None)
    episodes_art = open_artifact(req.episodes, EPISODES)
    meta = episodes_art.root["meta"].attrs.asdict()
    joint_names, tracked = list(meta["joint_names"]), list(meta["object_names"])
    object_paths = _match_objects(req, tracked)
    object_arts = [open_artifact(p, None) for p in object_paths]
    for p, a in zip(object_paths, object_arts, strict=True):
        if a.meta.kind != "calibrated-object":
            raise input_error(p, f"expected a 'calibrated-object' artifact, found '{a.meta.kind}'")
    scene = build_scene(req, joint_names, tracked)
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
        say("regions derived from the link tree: " + ", ".join(
            f"{n} ({c} pts)" for n, c in zip(scene.regions.names, scene.regions.sizes, strict=True)))

    ends = episodes_art.array("meta/episode_ends")[...]
    total = int(ends[-1]) if len(ends) else 0
    n_hand = len(scene.samples.points)
    n_points = n_hand + req.object_points * len(tracked)
    K = len(scene.regions.names)
    chunk = min(CHUNK_FRAMES, max(1, total))
    start_time = time.perf_counter()
    with ArtifactWriter(plan, zarr_format=req.zarr_format) as w:
        cloud = w.create("data/point_cloud", (total, n_points, 3), np.float32, (chunk, n_points, 3), units="m",
                         frame="base")
        eta_arr = w.create("data/hand_eta", (total, n_hand), np.float32, (chunk, n_hand))
        prox_arr = w.create("data/prox", (total, K), np.float32, (chunk, K))
        traj_arr = w.create("data/traj", (total,), np.uint8, (chunk,))
        valid_arr = w.create("data/valid", (total,), bool, (chunk,), fill_value=False)
        src = {k: episodes_art.array(f"data/{k}") for k in ("timestamp", "joint_pos", "action", "object_pose",
                                                              "pose_valid")}
        for name, key, units in (("data/timestamp", "timestamp", "s"), ("data/state", "joint_pos", None),
                                 ("data/action", "action", None), ("data/object_pose", "object_pose", "m")):
            a = src[key]
            dst = w.create(name, a.shape, a.dtype, (chunk, *a.shape[1:]), **({"units": units} if units else {}))
            for s in range(0, total, chunk):
                dst[s:s + chunk] = a[s:s + chunk]
        bounds = [(0 if e == 0 else int(ends[e - 1]), int(ends[e])) for e in range(len(ends))]

        def write_block(start: int, block: FrameBlock) -> None:
            stop = start + len(block.valid)
            cloud[start:stop] = block.point_cloud
            eta_arr[start:stop] = block.hand_eta
            prox_arr[start:stop] = block.prox
            valid_arr[start:stop] = block.valid
            traj_arr[start:stop] = phase_label(block.prox, scene.regions.palm, scene.regions.sizes, req.tau_palm)

        def episode_inputs(a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return src["joint_pos"][a:b], src["object_pose"][a:b], src["pose_valid"][a:b].astype(bool)

        def report(e: int, done: int, a: int, b: int) -> None:
            fps = (a + done) / max(1e-9, time.perf_counter() - start_time)
            if frames_progress is not None:
                frames_progress(e, len(bounds), done, b - a, fps)
            elif done == b - a:
                say(f"episode {e + 1}/{len(bounds)}: {b - a} frames ({fps:,.0f} frames/s so far)")

        if req.workers > 1:  # whole episodes per worker process; each holds one episode's outputs
            # spawn, not fork: torch and open3d hold thread pools that a forked child would inherit locked
            with ProcessPoolExecutor(req.workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_worker_init, initargs=(req, joint_names, tracked)) as pool:
                results = pool.map(_worker_episode, (episode_inputs(a, b) for a, b in bounds))
                for e, ((a, b), block) in enumerate(zip(bounds, results, strict=True)):
                    write_block(a, block)
                    report(e, b - a, a, b)
        else:  # chunk by chunk: memory does not grow with episode length or count
            for e, (a, b) in enumerate(bounds):
                q, poses, pose_valid = episode_inputs(a, b)
                for s in range(0, b - a, CHUNK_FRAMES):
                    sl = slice(s, s + CHUNK_FRAMES)
                    write_block(a + s, compute_frames(scene, q[sl], poses[sl], pose_valid[sl]))
                    report(e, min(s + CHUNK_FRAMES, b - a), a, b)
        w.array("meta/episode_ends", ends.astype(np.int64))
        w.array("meta/split", episodes_art.array("meta/split")[...], values=["train", "val"])
        part = np.concatenate([scene.samples.link] + [np.full(req.object_points, -1 - o) for o in range(len(tracked))])
        w.array("meta/point_part", part.astype(np.int32))
        w.array("meta/hand_region", scene.regions.index.astype(np.int32))
        w.array("meta/region_sizes", scene.regions.sizes.astype(np.int64))
        w.array("meta/hand_points_link", scene.samples.points.astype(np.float32), units="m", frame="link")
        w.group_attrs("meta", region_names=scene.regions.names, joint_names=joint_names,
                      action_names=list(meta["action_names"]), link_names=scene.links, object_names=tracked,
                      goal_names=list(req.goals),
                      episodes=[{"source": e.get("source"), "digest": e.get("digest")} for e in meta["episodes"]])
        valid_all = valid_arr[...]
        traj_all = traj_arr[...]
        w.attrs(sigma=req.sigma_m, tau_palm=req.tau_palm, frames=total, episodes=len(ends),
                invalid_frames=int(np.sum(~valid_all)),
                contact_fraction=float(traj_all[valid_all].mean()) if valid_all.any() else 0.0)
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
                block = arr[s:s + step]
                if name == "data/traj":
                    block = phase_label(art.array("data/prox")[s:s + step], palm, sizes, tau)
                dst[s:s + step] = block
        for gname in ("meta",):
            w.group_attrs(gname, **art.root[gname].attrs.asdict())
        valid = art.array("data/valid")[...]
        traj = phase_label(art.array("data/prox")[...], palm, sizes, tau)
        w.attrs(**{**art.attrs, "tau_palm": tau,
                   "contact_fraction": float(traj[valid].mean()) if valid.any() else 0.0})
    return BuildOutcome(out, False, int(art.array("data/traj").shape[0]), time.perf_counter() - start, names)
