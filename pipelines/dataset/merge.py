"""``pdx merge``: dataset artifacts joined into one, e.g. the shards of a build spread over machines.

Every input must have been built with the same parameters (``shard`` aside), the same hand (URDF and
meshes), regions and objects: the clouds of different builds do not mean the same thing otherwise.
Shards of one episodes artifact (``build-dataset --shard I/N``) are put back in the episodes' own
order, so that the merge of all N shards holds the arrays a single build writes; other datasets are
concatenated in the order given. ``episode_ends`` is rebased; the split, the episodes' sources and
the lineage (each input as ``part[i]``) are kept.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from pipelines.artifacts import (
    DATASET,
    Artifact,
    ArtifactWriter,
    EpisodesOutcome,
    artifact_input,
    open_artifact,
    plan_output,
)
from pipelines.dataset.build import CHUNK_FRAMES
from pipelines.errors import PdxError, input_error

Progress = Callable[[str], None]
SAME_INPUTS = ("hand", "hand-mesh", "regions", "object")  # input roles (before any "[i]") that must match
SAME_META = ("meta/point_part", "meta/hand_region", "meta/region_sizes", "meta/hand_points_link")
SAME_NAMES = ("region_names", "joint_names", "action_names", "link_names", "object_names", "goal_names")


def _role(role: str) -> str:
    return role.split("[", 1)[0]


def _check_compatible(ref: Artifact, other: Artifact) -> None:
    """One line naming ``other`` and what differs from ``ref``: parameters, hand, regions, objects, names."""
    a, b = dict(ref.meta.params), dict(other.meta.params)
    a.pop("shard", None), b.pop("shard", None)
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ:
        what = ", ".join(f"{k} ({a.get(k)!r} vs {b.get(k)!r})" for k in differ)
        raise input_error(other.path, f"built with other parameters than {ref.path}: {what}")
    mine = {(i.role, i.digest) for i in ref.meta.inputs if _role(i.role) in SAME_INPUTS}
    theirs = {(i.role, i.digest) for i in other.meta.inputs if _role(i.role) in SAME_INPUTS}
    if mine != theirs:
        roles = sorted({r for r, _ in mine ^ theirs})
        raise input_error(
            other.path, f"built with another hand, regions or objects than {ref.path}: {', '.join(roles)}"
        )
    for name in SAME_META:
        if not np.array_equal(ref.read(name), other.read(name)):
            raise input_error(other.path, f"'{name}' differs from {ref.path}'s")
    ma, mb = ref.root["meta"].attrs, other.root["meta"].attrs
    for name in SAME_NAMES:
        if list(ma.get(name, [])) != list(mb.get(name, [])):
            raise input_error(other.path, f"meta {name} differ from {ref.path}'s")


def _episodes_digest(art: Artifact) -> str | None:
    return next((i.digest for i in art.meta.inputs if i.role == "episodes"), None)


def _order(arts: list[Artifact]) -> list[tuple[int, int]]:
    """(input, episode in it) in the merged order: shards of one episodes artifact by their source
    episode (each once), other inputs one after the other."""
    order = [(k, e) for k, a in enumerate(arts) for e in range(len(a.read("meta/episode_ends")))]
    sources = {_episodes_digest(a) for a in arts}
    if len(sources) != 1 or not all("meta/source_episode" in a.root for a in arts):
        return order
    source = {(k, e): int(v) for k, a in enumerate(arts) for e, v in enumerate(a.read("meta/source_episode"))}
    seen: dict[int, int] = {}
    for (k, _), v in source.items():
        if v in seen:
            raise input_error(
                arts[k].path,
                f"holds episode {v} of the episodes artifact, as {arts[seen[v]].path} does (a shard twice?)",
            )
        seen[v] = k
    return sorted(order, key=lambda ke: source[ke])


def _per_episode(arts: list[Artifact], order: list[tuple[int, int]], name: str, dtype: type) -> np.ndarray:
    """A per-episode meta array of the merge, each input's array read once."""
    values = [a.read(name) for a in arts]
    return np.array([values[k][e] for k, e in order], dtype)


def run_merge(
    datasets: Sequence[Path], out: Path, force: bool = False, progress: Progress | None = None
) -> EpisodesOutcome:
    """Merge ``datasets`` into the dataset artifact ``out``; nothing when it is up to date."""
    if len(datasets) < 2:
        raise PdxError("pdx merge: give two or more dataset artifacts")
    say = progress or (lambda _m: None)
    arts = [open_artifact(p, DATASET) for p in datasets]
    for other in arts[1:]:
        _check_compatible(arts[0], other)
    params = {**arts[0].meta.params, "shard": None} if "shard" in arts[0].meta.params else dict(arts[0].meta.params)
    plan = plan_output(out, DATASET, params, [artifact_input(f"part[{k}]", a) for k, a in enumerate(arts)], force)
    if plan.up_to_date:
        return EpisodesOutcome(out, True)
    order = _order(arts)
    bounds = []
    for a in arts:
        ends = a.read("meta/episode_ends").astype(np.int64)
        bounds.append([(0 if e == 0 else int(ends[e - 1]), int(ends[e])) for e in range(len(ends))])
    lengths = [bounds[k][e][1] - bounds[k][e][0] for k, e in order]
    ends = np.cumsum(lengths).astype(np.int64)
    total = int(ends[-1])
    chunk = min(CHUNK_FRAMES, max(1, total))
    ref = arts[0]
    fmt = 2 if ref.root.metadata.zarr_format == 2 else 3
    with ArtifactWriter(plan, zarr_format=fmt) as w:
        for name, arr in ref.arrays():
            if not name.startswith("data/"):
                continue
            dst = w.create(name, (total, *arr.shape[1:]), arr.dtype, (chunk, *arr.shape[1:]), **arr.attrs.asdict())
            at = 0
            for k, e in order:
                a, b = bounds[k][e]
                for s in range(a, b, chunk):
                    n = min(chunk, b - s)
                    dst[at : at + n] = arts[k].read(name, slice(s, s + n))
                    at += n
            say(f"{name}: {total} frames")
        w.array("meta/episode_ends", ends)
        w.array("meta/split", _per_episode(arts, order, "meta/split", np.uint8), values=["train", "val"])
        if all("meta/source_episode" in a.root for a in arts):
            w.array("meta/source_episode", _per_episode(arts, order, "meta/source_episode", np.int64))
        for name in SAME_META:
            w.array(name, ref.read(name), **ref.array(name).attrs.asdict())
        meta = ref.root["meta"].attrs.asdict()
        episodes = [list(a.root["meta"].attrs.get("episodes", [])) for a in arts]
        meta["episodes"] = [episodes[k][e] for k, e in order] if all(episodes) else []
        w.group_attrs("meta", **meta)
        valid = w.root["data/valid"][...]
        traj = w.root["data/traj"][...]
        w.attrs(
            **{
                **ref.attrs,
                "frames": total,
                "episodes": len(order),
                "invalid_frames": int(np.sum(~valid)),
                "contact_fraction": float(traj[valid].mean()) if valid.any() else 0.0,
            }
        )
    return EpisodesOutcome(out, False, len(order), total)
