"""The per-frame featuriser (seed Sec. 4.1, App. A.3), shared by ``pdx build-dataset`` and the closed loop:
the interaction cloud o^p = P^o ∪ P^h (hand samples moved by FK, object samples moved by their poses,
metres, robot base frame), per-hand-point proximity eta, region means o^prox = [gamma^1 .. gamma^K]
and the phase label o^traj = 1[gamma_palm > tau]."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
from threadpoolctl import threadpool_limits

from pipelines.artifacts import (
    DATASET,
    Artifact,
    open_artifact,
)
from pipelines.calibration.calibrated_object import load_calibrated_object
from pipelines.dataset.request import BuildRequest, SceneOptions
from pipelines.errors import PdxError, input_error
from pipelines.geometry.hand_model import Hand, LinkSamples, load_hand, sample_links
from pipelines.geometry.proximity import (
    ObjectField,
    ProximityConfig,
    hand_distances,
    kernel,
    moved_points,
    region_means,
)
from pipelines.geometry.regions import Regions, derived_regions, regions_from_file
from pipelines.geometry.transforms import moved_by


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
    contact_objects: np.ndarray  # indices of the tracked objects that proximity measures (not the goals)


def match_objects(req: SceneOptions, tracked: list[str], source: Path | str) -> list[Path]:
    """The calibrated-object artifact of each object ``source`` (episodes, a stream) tracks, in its order."""
    named = {n: p for n, p in req.objects if n is not None}
    positional = [p for n, p in req.objects if n is None]
    if named and positional:
        raise PdxError("--object: give all objects as NAME=PATH or all by position, not a mix")
    if named:
        unknown = sorted(set(named) - set(tracked))
        if unknown:
            raise PdxError(f"--object: {', '.join(unknown)} not tracked in {source} (tracked: {', '.join(tracked)})")
        lacking = [n for n in tracked if n not in named]
        if lacking:
            raise PdxError(f"--object: no calibrated object for tracked {', '.join(lacking)}")
        return [named[n] for n in tracked]
    if len(positional) != len(tracked):
        raise PdxError(f"--object: {len(positional)} given, but {source} tracks {len(tracked)} ({', '.join(tracked)})")
    return positional


def build_scene(
    req: SceneOptions, joint_names: list[str] | None, tracked: list[str], source: Path | str, query_threads: int = -1
) -> Scene:
    """Load the hand and the objects, draw the samples, assign regions (deterministic); ``source`` (the
    episodes, a stream) names where ``joint_names`` (None: the hand's actuated joints) and the ``tracked``
    objects come from."""
    hand = load_hand(req.hand, req.geometry, req.package_dirs)
    joint_names = list(hand.actuated) if joint_names is None else joint_names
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
        raise PdxError(f"--goal: {', '.join(unknown)} not tracked in {source} (tracked: {', '.join(tracked)})")
    if set(req.goals) == set(tracked):
        raise PdxError("--goal: every tracked object is a goal; proximity needs at least one object")
    fields = []
    for o, (name, path) in enumerate(zip(tracked, match_objects(req, tracked, source), strict=True)):
        obj = load_calibrated_object(path)
        fields.append(
            ObjectField(obj.mesh_m, req.object_points, req.seed + 1 + o, req.inside_test, name, query_threads)
        )
    contact = np.array([o for o, n in enumerate(tracked) if n not in req.goals], dtype=np.int64)
    return Scene(
        hand,
        links,
        samples,
        regions,
        fields,
        tracked,
        joint_names,
        ProximityConfig(sigma_m=req.sigma_m, inside_test=req.inside_test),
        contact,
    )


@dataclass
class FrameBlock:
    """Per-frame outputs for a block of frames."""

    FIELDS: ClassVar[tuple[str, ...]] = ("point_cloud", "hand_eta", "prox", "valid")

    point_cloud: np.ndarray  # (F, N, 3) float32
    hand_eta: np.ndarray  # (F, N_h) float32
    prox: np.ndarray  # (F, K) float32
    valid: np.ndarray  # (F,) bool


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """numpy's BLAS on one thread while frames are computed: the featuriser's products are of small
    matrices (a link's samples by a 3 x 3 rotation), which OpenBLAS splits over every core and then
    spins on them (4 s of CPU on the speed benchmark's 16,630 frames, a fifth of the build's wall time)."""
    with threadpool_limits(1, user_api="blas"):
        yield


def hand_points_base(scene: Scene, joint_pos: np.ndarray) -> np.ndarray:
    """Hand samples (F, N_h, 3) in the base frame, float64, for joint values (F, J)."""
    link_T = scene.hand.link_poses(scene.joint_names, joint_pos, scene.links)  # (F, L, 4, 4)
    return moved_points(link_T, scene.samples.link, scene.samples.points)


def compute_frames(scene: Scene, joint_pos: np.ndarray, poses: np.ndarray, pose_valid: np.ndarray) -> FrameBlock:
    """Interaction cloud, eta and region proximity for frames (F) of joint values and object poses.

    Every tracked object's samples enter the cloud; proximity measures only the contact objects
    (a goal marker is seen, never touched)."""
    link_T = scene.hand.link_poses(scene.joint_names, joint_pos, scene.links)  # (F, L, 4, 4), base frame
    link, points = scene.samples.link, scene.samples.points
    valid = pose_valid.all(axis=1)
    c = scene.contact_objects
    fields = [scene.fields[o] for o in c]
    d = hand_distances(link_T, link, points, poses[:, c], pose_valid[:, c], fields, scene.prox.bound_m)
    eta = kernel(d, scene.prox.sigma_m)
    gamma = region_means(eta, scene.regions.index, len(scene.regions.names))
    n_h = len(points)
    cloud = np.empty((len(link_T), n_h + sum(len(f.samples) for f in scene.fields), 3), np.float32)
    moved_points(link_T, link, points, out=cloud[:, :n_h])
    at = n_h
    for o, f in enumerate(scene.fields):
        cloud[:, at : at + len(f.samples)] = moved_by(f.samples, poses[:, o])
        at += len(f.samples)
    return FrameBlock(cloud, eta.astype(np.float32), gamma.astype(np.float32), valid)


def scene_of_dataset(dataset: Artifact) -> Scene:
    """The build-dataset scene of a ``dataset`` artifact (same hand model, objects, samples, regions), rebuilt
    from its lineage (through ``pdx label``'s relabelled copies) and checked against the stored hand samples;
    a PdxError naming a missing input."""
    roles = {i.role: Path(i.path) for i in dataset.meta.inputs}
    if "hand" not in roles and "dataset" in roles:  # a relabelled dataset: the scene of its source
        if not roles["dataset"].exists():
            raise input_error(roles["dataset"], f"the source dataset of {dataset.path} is missing")
        return scene_of_dataset(open_artifact(roles["dataset"], DATASET))
    if "hand" not in roles:
        raise input_error(dataset.path, "the dataset's lineage names no hand model")
    for role in ["hand"] + [r for r in roles if r.startswith("object[")]:
        if not roles[role].exists():
            raise input_error(
                roles[role], f"the dataset's {role} input is missing (run from the folder build-dataset ran in)"
            )
    p = dataset.meta.params
    objects = tuple((r[len("object[") : -1], path) for r, path in roles.items() if r.startswith("object["))
    req = BuildRequest(
        episodes=roles["episodes"],
        objects=objects,
        hand=roles["hand"],
        regions=roles.get("regions"),
        sigma_m=p["sigma_m"],
        tau_palm=p["tau_palm"],
        hand_points=p["hand_points"],
        object_points=p["object_points"],
        geometry=p["geometry"],
        hand_root=p["hand_root"],
        inside_test=p["inside_test"],
        seed=p["seed"],
        goals=tuple(p.get("goals", ())),
    )
    meta = dataset.root["meta"].attrs
    scene = build_scene(req, list(meta["joint_names"]), list(meta["object_names"]), req.episodes)
    stored = dataset.array("meta/hand_points_link")[...]
    if stored.shape != scene.samples.points.shape or not np.allclose(stored, scene.samples.points, atol=1e-6):
        raise input_error(
            roles["hand"], "hand samples differ from the ones the dataset was built with (the hand model changed since)"
        )
    return scene


def end_effector_shift(
    scene: Scene, joint_pos: np.ndarray, shift_m: float, rng: np.random.Generator, eps: float = 1e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Joint values (F, J) that move the palm's centroid by ``shift_m`` metres in a random direction (the
    least-norm joint change through the kinematics' numerical Jacobian) and the moved hand samples
    (F, N_h, 3), base frame: an end-effector deviation as the cloud and the joint state would show it."""
    F, J = joint_pos.shape
    palm = np.isin(scene.regions.index, scene.regions.palm)
    nudged = joint_pos[:, None, :] + eps * np.eye(J)[None]
    both = hand_points_base(scene, np.concatenate([joint_pos, nudged.reshape(F * J, J)]))
    centre = both[:F, palm].mean(1)
    jac = (both[F:, palm].mean(1).reshape(F, J, 3) - centre[:, None]) / eps  # (F, J, 3)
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
