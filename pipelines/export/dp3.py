"""``pdx export --format dp3``: a dataset artifact as the zarr that DP3's dataset classes load unchanged.

DP3 (3D Diffusion Policy) opens ``ReplayBuffer.copy_from_path(path, keys=['state', 'action',
'point_cloud', 'img'])`` (zarr 2: ``data/*`` per frame, ``meta/episode_ends``), samples windows with
its ``SequenceSampler`` and fits a min/max normaliser on ``action``, ``state`` and ``point_cloud``.
So the export holds, per frame (layout and choices: docs/export.md):

- ``point_cloud`` (T, M, 3) float32: M points (DP3's own configs use 512 or 1024) drawn from pdx's
  interaction cloud by farthest-point sampling (DP3 samples its clouds the same way), base frame, metres;
- object points of frames whose pose is invalid held at their last valid value in the episode
  (the first valid one before it), as ``pdx eval``'s ``freeze`` occlusion does; ``valid`` keeps
  which frames were measured;
- ``img`` (T, 1, 1, 3) uint8 zeros: the loaders list the key, DP3's point-cloud policies never read it;
- ``state``, ``action`` float32, and pdx's ``prox`` (held like the points) and ``traj``.

No value is NaN. Episodes are read one at a time, never the whole dataset.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.artifacts import (
    DATASET,
    DP3_EXPORT,
    Artifact,
    ArtifactWriter,
    EpisodesOutcome,
    artifact_input,
    open_artifact,
    plan_output,
)
from pipelines.errors import PdxError, input_error
from pipelines.export.fill import hold_last_valid
from pipelines.geometry.point_sampling import farthest_point_indices
from pipelines.step_params import param, recipe_params

Progress = Callable[[str], None]
SPLITS = ("all", "train", "val")
CHUNK_FRAMES = 256  # frames per chunk, as the dataset's
IMG_SHAPE = (1, 1, 3)


@dataclass(frozen=True)
class Dp3Options:
    """The options of ``--format dp3``, declared once (:mod:`pipelines.step_params`)."""

    points: int = param(512, help="dp3: points per cloud, by farthest-point sampling (DP3's configs: 512 or 1024).")
    split: str = param("all", help="dp3: episodes to export, all, train or val (DP3 draws its own validation split).")
    points_per_part: dict[str, int] = param(
        default_factory=dict,
        help="dp3: PART=COUNT, repeatable: COUNT points of each part (hand, or a tracked object's name) by "
        "farthest-point sampling within it, in the order given; parts not named are left out. Replaces --points.",
    )

    def check(self) -> None:
        if self.points < 1:
            raise PdxError(f"--points must be 1 or more, got {self.points}")
        if self.split not in SPLITS:
            raise PdxError(f"--split must be one of {', '.join(SPLITS)}, got '{self.split}'")
        bad = [f"{name}={n}" for name, n in self.points_per_part.items() if n < 1]
        if bad:
            raise PdxError(f"--points-per-part {bad[0]}: a part's points must be 1 or more")
        if self.points_per_part and self.points not in (512, self.total):
            raise PdxError(
                f"--points {self.points} and --points-per-part (together {self.total}) disagree: give one of them"
            )

    @property
    def total(self) -> int:
        """Points per exported cloud."""
        return sum(self.points_per_part.values()) if self.points_per_part else self.points

    def part_codes(self, art: Artifact) -> list[tuple[str, np.ndarray]]:
        """(part name, its point indices in the dataset's cloud) of each ``points_per_part`` entry; a PdxError
        naming the parts there are for a name the dataset lacks."""
        part = art.read("meta/point_part")
        names = list(art.root["meta"].attrs["object_names"])
        out = []
        for name in self.points_per_part:
            if name == "hand":
                out.append((name, np.flatnonzero(part >= 0)))
            elif name in names:
                out.append((name, np.flatnonzero(part == -1 - names.index(name))))
            else:
                raise input_error(art.path, f"--points-per-part {name}: no such part (parts: hand, {', '.join(names)})")
        return out

    def params(self) -> dict[str, Any]:
        return {**recipe_params(self), "sampling": "fps-from-first-hand-point", "fill": "hold-last-valid"}


def sample_cloud(cloud: np.ndarray, count: int) -> np.ndarray:
    """(L, N, 3) clouds (NaN-free except points never seen in the episode) -> (L, count, 3) float32 by
    farthest-point sampling; unseen points stand in as copies of point 0 (a hand point), which the
    sampling never takes again."""
    safe = np.where(np.isfinite(cloud).all(-1, keepdims=True), cloud, cloud[:, :1])
    idx = farthest_point_indices(safe, count)
    return np.take_along_axis(safe, idx[..., None], axis=1).astype(np.float32)


def sample_parts(cloud: np.ndarray, parts: list[tuple[np.ndarray, int]]) -> np.ndarray:
    """(L, N, 3) clouds -> (L, sum of counts, 3) float32: each part's points (indices, count) farthest-point
    sampled within the part, the parts one after another. A part never seen in an episode is copies of point 0
    (a hand point), as in :func:`sample_cloud`."""
    safe = np.where(np.isfinite(cloud).all(-1, keepdims=True), cloud, cloud[:, :1])
    return np.concatenate([sample_cloud(safe[:, idx], count) for idx, count in parts], axis=1)


def _episodes(art: Artifact, split: str) -> list[tuple[int, int, int]]:
    """(start, end, split flag) of the episodes to export, in the dataset's order."""
    ends = art.read("meta/episode_ends").astype(np.int64)
    flags = art.read("meta/split")
    starts = np.concatenate([[0], ends[:-1]])
    keep = {"all": np.ones(len(ends), bool), "train": flags == 0, "val": flags == 1}[split]
    return [(int(a), int(b), int(f)) for a, b, f, k in zip(starts, ends, flags, keep, strict=True) if k]


def run_export_dp3(
    dataset: Path, req: Dp3Options, out: Path, force: bool = False, progress: Progress | None = None
) -> EpisodesOutcome:
    """Write the DP3 export of ``dataset`` to ``out`` (zarr 2); nothing when it is up to date."""
    req.check()
    say = progress or (lambda _m: None)
    art = open_artifact(dataset, DATASET)
    ranges = _episodes(art, req.split)
    if not ranges:
        raise PdxError(f"{dataset}: no '{req.split}' episodes to export")
    plan = plan_output(out, DP3_EXPORT, req.params(), [artifact_input("dataset", art)], force)
    if plan.up_to_date:
        return EpisodesOutcome(out, True)
    total = sum(b - a for a, b, _ in ranges)
    M = req.total
    parts = [(idx, req.points_per_part[name]) for name, idx in req.part_codes(art)]
    S, A = art.array("data/state").shape[1], art.array("data/action").shape[1]
    K = art.array("data/prox").shape[1]
    with ArtifactWriter(plan, zarr_format=2) as w:
        c = CHUNK_FRAMES
        arrays = {
            "data/state": w.create("data/state", (total, S), np.float32, (c, S)),
            "data/action": w.create("data/action", (total, A), np.float32, (c, A)),
            "data/point_cloud": w.create(
                "data/point_cloud", (total, M, 3), np.float32, (c, M, 3), units="m", frame="base"
            ),
            "data/img": w.create("data/img", (total, *IMG_SHAPE), np.uint8, (c, *IMG_SHAPE)),
            "data/prox": w.create("data/prox", (total, K), np.float32, (c, K)),
            "data/traj": w.create("data/traj", (total,), np.uint8, (c,)),
            "data/valid": w.create("data/valid", (total,), bool, (c,)),
        }
        at, ends = 0, []
        for e, (a, b, _) in enumerate(ranges):
            held = hold_last_valid(art.read("data/point_cloud", slice(a, b)))
            block = {
                "data/state": art.read("data/state", slice(a, b)),
                "data/action": art.read("data/action", slice(a, b)),
                "data/point_cloud": sample_parts(held, parts) if parts else sample_cloud(held, M),
                "data/prox": np.nan_to_num(hold_last_valid(art.read("data/prox", slice(a, b)))),
                "data/traj": art.read("data/traj", slice(a, b)),
                "data/valid": art.read("data/valid", slice(a, b)),
            }
            for name, values in block.items():
                arrays[name][at : at + b - a] = values
            at += b - a
            ends.append(at)
            say(f"episode {e + 1}/{len(ranges)}: {b - a} frames")
        w.array("meta/episode_ends", np.array(ends, np.int64))
        w.array("meta/split", np.array([f for _, _, f in ranges], np.uint8))
        w.group_attrs("meta", **{k: art.root["meta"].attrs[k] for k in ("joint_names", "action_names", "region_names")})
        # the budget as [part, count] pairs in the clouds' order (a mapping's key order is not kept by zarr)
        budget = [[name, count] for name, count in req.points_per_part.items()]
        w.attrs(points=M, points_per_part=budget, frames=total, episodes=len(ranges))
    return EpisodesOutcome(out, False, len(ranges), total)
