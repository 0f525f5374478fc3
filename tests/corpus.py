"""A generated corpus of degenerate but valid datasets, cut from the sample chain's episodes.

Each variant is an ``episodes`` artifact written by ingest's own writer, so every consumer downstream
(build-dataset, label, viz, the trainings, eval, ``pdx run``) reads it as it reads recorded data:

- ``mixed`` (two tracked objects; the second, ``spare``, is the same object 0.4 m to the side):
  validation: an episode with no contact onset (the object 1 m away) and one with contact from the
  first frame (cut at contact); training: an episode shorter than the policy horizon T (10 frames),
  one shorter than T_o (3 frames), one with every pose invalid, and two ordinary episodes, in one of
  which ``spare`` is never tracked; the last finger joint is constant in every episode (beside the
  sample's own constant wrist joints);
- ``one-val-frame``: the validation split is a single frame;
- the hand with one region is a build-dataset option on ``mixed`` (a regions file, :func:`one_region_file`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from pipelines.artifacts import EPISODES, ArtifactWriter, plan_output
from pipelines.ingest.step import Episode, EpisodesData, load_episodes, write_episodes

SHORTER_THAN_T, SHORTER_THAN_TO = 10, 3
CONTACT_S = 3.5  # the sample's contact starts at about 2.7 s
SPARE_OFFSET_M = 0.4


def _episode(data: EpisodesData, k: int) -> Episode:
    ends = np.concatenate([[0], data.episode_ends])
    a, b = int(ends[k]), int(ends[k + 1])
    return Episode(
        source=f"corpus/{k}",
        digest=data.episodes[k]["digest"],
        timestamp=data.timestamp[a:b],
        joint_pos=data.joint_pos[a:b],
        action=data.action[a:b],
        object_pose=data.object_pose[a:b],
        pose_valid=data.pose_valid[a:b],
        joint_names=data.joint_names,
        action_names=data.action_names,
        summary={k2: v for k2, v in data.episodes[k].items() if k2 not in ("source", "digest")},
    )


def _cut(e: Episode, start: int, stop: int) -> Episode:
    return replace(
        e,
        timestamp=e.timestamp[start:stop] - e.timestamp[start],
        joint_pos=e.joint_pos[start:stop],
        action=e.action[start:stop],
        object_pose=e.object_pose[start:stop],
        pose_valid=e.pose_valid[start:stop],
    )


def _with_spare(e: Episode, tracked: bool = True) -> Episode:
    spare = e.object_pose[:, :1].copy()
    spare[:, 0, 1, 3] += SPARE_OFFSET_M
    valid = e.pose_valid[:, :1].copy() & tracked
    spare[~valid] = np.nan
    summary = {**e.summary, "objects": {**e.summary["objects"], "spare": next(iter(e.summary["objects"].values()))}}
    return replace(
        e,
        object_pose=np.concatenate([e.object_pose, spare], axis=1),
        pose_valid=np.concatenate([e.pose_valid, valid], axis=1),
        summary=summary,
    )


def _moved(e: Episode, metres: float) -> Episode:
    pose = e.object_pose.copy()
    pose[..., 0, 3] += metres
    return replace(e, object_pose=pose)


def _blind(e: Episode) -> Episode:
    return replace(e, object_pose=np.full_like(e.object_pose, np.nan), pose_valid=np.zeros_like(e.pose_valid))


def _constant_joint(e: Episode, j: int, value: float) -> Episode:
    q, a = e.joint_pos.copy(), e.action.copy()
    q[:, j] = value
    a[:, j] = value
    return replace(e, joint_pos=q, action=a)


def _write(out: Path, episodes: list[Episode], val: list[bool], object_names: list[str], label: str) -> Path:
    plan = plan_output(out, EPISODES, {"corpus": label}, [])
    with ArtifactWriter(plan) as w:
        write_episodes(w, episodes, [int(v) for v in val], object_names, "corpus (cut from the sample chain)")
    return out


def make_corpus(chain: Path, folder: Path) -> dict[str, Path]:
    """The corpus's ``episodes`` artifacts in ``folder``, from the sample chain's ``episodes.zarr``."""
    data = load_episodes(chain / "episodes.zarr")
    base = [_episode(data, k) for k in range(len(data.episode_ends))]
    names = [*data.object_names, "spare"]
    rate = 1.0 / float(np.median(np.diff(base[0].timestamp)))
    j = len(data.joint_names) - 1  # the last finger joint never moves (the sample's wrist joints do not either)
    still = float(base[0].joint_pos[0, j])
    onset = int(CONTACT_S * rate)
    mixed = [
        _with_spare(_moved(base[0], 1.0)),  # val: no contact onset
        _with_spare(_cut(base[1], onset, len(base[1].timestamp))),  # val: contact from the first frame
        _with_spare(_cut(base[2], 0, SHORTER_THAN_T)),
        _with_spare(_cut(base[2], 0, SHORTER_THAN_TO)),
        _blind(_with_spare(base[3])),  # every pose invalid
        _with_spare(base[2], tracked=False),  # spare never tracked
        _with_spare(base[3]),
    ]
    mixed = [_constant_joint(e, j, still) for e in mixed]
    one_frame = [_with_spare(base[1]), _with_spare(base[2]), _with_spare(base[3]), _with_spare(_cut(base[0], 0, 1))]
    return {
        "mixed": _write(folder / "mixed.zarr", mixed, [True, True, False, False, False, False, False], names, "mixed"),
        "one-val-frame": _write(
            folder / "one_val_frame.zarr", one_frame, [False, False, False, True], names, "one-val-frame"
        ),
    }


def one_region_file(hand_links: list[str], folder: Path) -> Path:
    """A regions file that puts every sampled link of the hand into the palm: a hand with one region."""
    path = folder / "one_region.yaml"
    path.write_text("palm: [" + ", ".join(hand_links) + "]\n")
    return path
