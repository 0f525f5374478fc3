"""The ``ingest`` step: recordings (+ pose folders, extrinsics) -> an ``episodes`` artifact."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.artifacts import (
    EPISODES,
    ArtifactWriter,
    InputRecord,
    artifact_input,
    file_input,
    open_artifact,
    plan_output,
)
from pipelines.errors import PdxError, input_error
from pipelines.geometry.transforms import quat_to_matrix
from pipelines.ingest.extrinsics import load_extrinsics
from pipelines.ingest.foundationpose import read_pose_folder
from pipelines.ingest.mcap_io import FLOAT64_ARRAY, JOINT_STATE, POSE_STAMPED, read_streams
from pipelines.ingest.sync import (
    SyncConfig,
    check_poses,
    clean_timestamps,
    control_clock,
    median_rate,
    resample_linear,
    resample_poses,
)
from pipelines.step_params import INPUT, param, recipe_params

Progress = Callable[[str], None]
SPLIT_NAMES = ("train", "val")


DEFAULT_OBJECT_TOPICS = {"object": "/object_pose"}


@dataclass(frozen=True)
class IngestRequest:
    """What to ingest, declared once (:mod:`pipelines.step_params`: the CLI options, the pipeline-file and
    config-file keys and the recipe come from here). ``object_topics`` and ``pose_folders`` map object
    names to their source; a pose folder replaces the topic of that object (one recording per call then)."""

    recordings: tuple[Path, ...] = param(
        help="ROS 2 MCAP recordings, one episode each.", flag="", key="recordings", relative_to=INPUT, recipe=False
    )
    state_topic: str = param("/joint_states", help="Robot state (sensor_msgs/msg/JointState).")
    action_topic: str = param("/joint_commands", help="Commanded actions (JointState or Float64MultiArray).")
    object_topics: dict[str, str] = param(
        default_factory=dict,
        help="NAME=/topic of a tracked object's PoseStamped; repeat for several objects (files: a table). "
        "[default: object=/object_pose; none when --poses is given]",
        flag="--object-topic",
        recipe=False,
    )
    pose_folders: dict[str, Path] = param(
        default_factory=dict,
        help="NAME=DIR: a FoundationPose-style folder (ob_in_cam/*.txt + timestamps) for that object, "
        "instead of a topic (files: a table).",
        flag="--poses",
        relative_to=INPUT,
        recipe=False,
    )
    extrinsics: Path | None = param(
        None,
        help="Camera-to-base 4x4 (JSON or text); without it poses are taken as already in the robot base frame.",
        relative_to=INPUT,
        recipe=False,
    )
    sync: SyncConfig = param(default_factory=SyncConfig, help="Synchronisation.", key="")
    val_fraction: float = param(0.2, help="Fraction of episodes for validation.")
    split_seed: int = param(0, help="Seed of the train/validation split.")
    append: Path | None = param(
        None,
        help="Existing episodes artifact: write a new artifact with its episodes plus these "
        "(the old one is not changed).",
        recipe=False,
        in_file=False,
    )
    config_file: Path | None = None  # the --config file the options came from (recorded as an input)

    @property
    def topics(self) -> dict[str, str]:
        """Object name -> pose topic: the given ones, else the default unless pose folders name the objects."""
        return self.object_topics or ({} if self.pose_folders else dict(DEFAULT_OBJECT_TOPICS))

    @property
    def object_names(self) -> list[str]:
        names = list(self.topics)
        return names + [n for n in self.pose_folders if n not in names]

    def params(self) -> dict[str, Any]:
        return {
            **recipe_params(self),
            "objects": {
                n: (f"folder:{self.pose_folders[n]}" if n in self.pose_folders else self.topics[n])
                for n in self.object_names
            },
            "extrinsics": self.extrinsics is not None,
            "append": self.append is not None,
        }

    def check(self) -> None:
        if not self.recordings:
            raise PdxError("ingest: give at least one recording")
        if self.pose_folders and len(self.recordings) != 1:
            raise PdxError(
                "--poses: a pose folder belongs to one recording; ingest one recording per call "
                "(add more with --append)"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise PdxError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        if self.sync.rate_hz is not None and not self.sync.rate_hz > 0:
            raise PdxError(f"--rate must be positive, got {self.sync.rate_hz}")
        if not self.object_names:
            raise PdxError("ingest: at least one tracked object is needed (--object-topic or --poses)")


@dataclass
class Episode:
    """One synchronised demonstration on the control clock."""

    source: str
    digest: str
    timestamp: np.ndarray  # (T,) s
    joint_pos: np.ndarray  # (T, J)
    action: np.ndarray  # (T, A)
    object_pose: np.ndarray  # (T, O, 4, 4) base frame, NaN where invalid
    pose_valid: np.ndarray  # (T, O) bool
    joint_names: list[str]
    action_names: list[str]
    summary: dict[str, Any]


def poses_from_values(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PoseStamped values (N, 7: xyz, quaternion xyzw) -> 4x4 matrices and quaternion norms."""
    T = np.zeros((len(values), 4, 4))
    norms = np.linalg.norm(values[:, 3:], axis=1)
    safe = np.where(norms[:, None] > 0, values[:, 3:], [0.0, 0.0, 0.0, 1.0])
    T[:, :3, :3] = quat_to_matrix(safe)
    T[:, :3, 3] = values[:, :3]
    T[:, 3, 3] = 1.0
    return T, norms


def ingest_recording(path: Path, req: IngestRequest, T_base_cam: np.ndarray | None) -> Episode:
    """Read one recording and bring its streams onto the control clock."""
    roles: dict[str, tuple[str, tuple[str, ...]]] = {
        "state": (req.state_topic, (JOINT_STATE,)),
        "action": (req.action_topic, (JOINT_STATE, FLOAT64_ARRAY)),
    }
    for name, topic in req.topics.items():
        if name not in req.pose_folders:
            roles[f"object:{name}"] = (topic, (POSE_STAMPED,))
    streams = read_streams(path, roles)
    summary: dict[str, Any] = {"duplicates": {}, "non_monotonic": {}}

    def cleaned(role: str, t: np.ndarray, values: np.ndarray):
        c = clean_timestamps(t, values)
        summary["duplicates"][role] = c.duplicates
        summary["non_monotonic"][role] = c.non_monotonic
        return c

    state = cleaned("state", *streams["state"].arrays())
    action = cleaned("action", *streams["action"].arrays())
    for role, c in (("state", state), ("action", action)):
        if len(c.t) < 2:
            raise input_error(path, f"topic {streams[role].topic} has {len(c.t)} distinct timestamps; need 2 or more")
    rate = req.sync.rate_hz or median_rate(state.t)
    grid = control_clock(state.t, action.t, rate)
    if len(grid) < req.sync.min_frames:
        raise input_error(
            path,
            f"episode has {len(grid)} control frames at {rate:.1f} Hz, fewer than the minimum "
            f"{req.sync.min_frames} (--min-frames)",
        )
    joint_names = streams["state"].names or []
    action_stream = streams["action"]
    n_action = action.values.shape[1]
    if action_stream.names is not None:
        action_names = action_stream.names
    elif n_action == len(joint_names):
        action_names = list(joint_names)
    else:
        action_names = [f"action_{i}" for i in range(n_action)]

    poses, valid = [], []
    pose_summary: dict[str, dict[str, int]] = {}
    for name in req.object_names:
        if name in req.pose_folders:
            t_raw, T_raw = read_pose_folder(req.pose_folders[name])
            norms = np.ones(len(t_raw))
        else:
            t_raw, vals = streams[f"object:{name}"].arrays()
            T_raw, norms = poses_from_values(vals)
        c = cleaned(f"object:{name}", t_raw, np.concatenate([T_raw.reshape(-1, 16), norms[:, None]], axis=1))
        T = c.values[:, :16].reshape(-1, 4, 4)
        bad_quat = np.abs(c.values[:, 16] - 1.0) > req.sync.rigid_tol
        if T_base_cam is not None:
            T = T_base_cam @ T
        check = check_poses(c.t, T, req.sync)
        accepted = check.accepted & ~bad_quat
        pose_T, pose_ok = resample_poses(c.t, check.poses, accepted, grid, req.sync.max_pose_gap_s)
        if not pose_ok.any():
            raise input_error(
                path,
                f"object '{name}' has no valid pose frame (all {len(grid)} frames lack an "
                f"accepted pose within {req.sync.max_pose_gap_s} s)",
            )
        pose_summary[name] = {
            "samples": int(len(c.t)),
            "outliers": check.outliers,
            "non_rigid": check.non_rigid + int(np.sum(bad_quat & check.accepted)),
            "repaired": check.repaired,
            "invalid_frames": int(np.sum(~pose_ok)),
        }
        poses.append(pose_T)
        valid.append(pose_ok)
    summary.update(frames=len(grid), rate_hz=rate, duration_s=float(grid[-1] - grid[0]), objects=pose_summary)
    return Episode(
        source=str(path),
        digest=file_input("recording", path).digest,
        timestamp=grid,
        joint_pos=resample_linear(state.t, state.values, grid),
        action=resample_linear(action.t, action.values, grid),
        object_pose=np.stack(poses, axis=1),
        pose_valid=np.stack(valid, axis=1),
        joint_names=joint_names,
        action_names=action_names,
        summary=summary,
    )


def generated_episode(
    source: str,
    dt: float,
    joint_pos: np.ndarray,
    action: np.ndarray,
    object_pose: np.ndarray,
    pose_valid: np.ndarray,
    joint_names: list[str],
    object_names: list[str],
    **extra: Any,
) -> Episode:
    """An episode made by a program (a simulator, a generator) rather than recorded: a clean clock of
    step ``dt`` seconds, no duplicate or out-of-order stamps, the digest of its arrays; ``extra`` joins
    the summary."""
    T = len(joint_pos)
    h = hashlib.sha256()
    for arr in (joint_pos, action, object_pose):
        h.update(np.ascontiguousarray(arr).tobytes())
    objects = {
        n: {
            "samples": T,
            "outliers": 0,
            "non_rigid": 0,
            "repaired": 0,
            "invalid_frames": int(np.sum(~pose_valid[:, o])),
        }
        for o, n in enumerate(object_names)
    }
    summary = {
        "frames": T,
        "rate_hz": 1.0 / dt,
        "duration_s": (T - 1) * dt,
        "duplicates": {},
        "non_monotonic": {},
        **extra,
        "objects": objects,
    }
    return Episode(
        source=source,
        digest="sha256:" + h.hexdigest(),
        timestamp=np.arange(T) * dt,
        joint_pos=joint_pos,
        action=action,
        object_pose=object_pose,
        pose_valid=pose_valid,
        joint_names=list(joint_names),
        action_names=list(joint_names),
        summary=summary,
    )


def split_flags(n_old: list[int], n_new: int, fraction: float, seed: int) -> list[int]:
    """Validation flags: old episodes keep theirs; new ones are drawn (seeded) towards ``fraction``,
    keeping at least one episode on each side when there are two or more episodes."""
    flags = list(n_old)
    total = len(flags) + n_new
    target = min(total - 1, max(1, round(fraction * total))) if (total >= 2 and fraction > 0) else 0
    rng = np.random.default_rng(seed + len(flags))
    new = [0] * n_new
    want = max(0, target - sum(flags))
    for i in rng.permutation(n_new)[:want]:
        new[int(i)] = 1
    flags += new
    if total >= 2 and fraction > 0 and all(flags):
        flags[-1] = 0
    return flags


@dataclass
class EpisodesData:
    """All episodes of an ``episodes`` artifact, read into memory (bounded by the output size)."""

    timestamp: np.ndarray
    joint_pos: np.ndarray
    action: np.ndarray
    object_pose: np.ndarray
    pose_valid: np.ndarray
    episode_ends: np.ndarray
    split: np.ndarray
    joint_names: list[str]
    action_names: list[str]
    object_names: list[str]
    episodes: list[dict[str, Any]]
    poses_frame: str


def load_episodes(path: Path | str) -> EpisodesData:
    """Open an ``episodes`` artifact (kind and version checked) and read it."""
    art = open_artifact(path, EPISODES)
    meta = art.root["meta"].attrs.asdict()
    return EpisodesData(
        timestamp=art.array("data/timestamp")[...],
        joint_pos=art.array("data/joint_pos")[...],
        action=art.array("data/action")[...],
        object_pose=art.array("data/object_pose")[...],
        pose_valid=art.array("data/pose_valid")[...].astype(bool),
        episode_ends=art.array("meta/episode_ends")[...],
        split=art.array("meta/split")[...],
        joint_names=list(meta["joint_names"]),
        action_names=list(meta["action_names"]),
        object_names=list(meta["object_names"]),
        episodes=list(meta["episodes"]),
        poses_frame=str(art.attrs["poses_frame"]),
    )


@dataclass(frozen=True)
class IngestOutcome:
    path: Path
    up_to_date: bool
    episodes: list[Episode]
    total_episodes: int = 0


def run_ingest(req: IngestRequest, out: Path, force: bool = False, progress: Progress | None = None) -> IngestOutcome:
    """Run the ingest step; does nothing when ``out`` is up to date (unless ``force``)."""
    req.check()
    say = progress or (lambda _m: None)
    inputs: list[InputRecord] = [file_input(f"recording[{i}]", p) for i, p in enumerate(req.recordings)]
    inputs += [file_input(f"poses[{n}]", p) for n, p in req.pose_folders.items()]
    if req.extrinsics is not None:
        inputs.append(file_input("extrinsics", req.extrinsics))
    if req.config_file is not None:
        inputs.append(file_input("config", req.config_file))
    previous = None
    if req.append is not None:
        prev_art = open_artifact(req.append, EPISODES)
        inputs.insert(0, artifact_input("append", prev_art))
        previous = load_episodes(req.append)
    plan = plan_output(out, EPISODES, req.params(), inputs, force)
    if plan.up_to_date:
        return IngestOutcome(out, True, [])
    T_base_cam = load_extrinsics(req.extrinsics) if req.extrinsics is not None else None
    episodes = []
    for path in req.recordings:
        ep = ingest_recording(path, req, T_base_cam)
        _report(ep, say)
        episodes.append(ep)
    _check_names(episodes, previous, req)
    flags = split_flags(
        [int(x) for x in previous.split] if previous else [], len(episodes), req.val_fraction, req.split_seed
    )
    frame = "base (camera poses mapped by extrinsics)" if T_base_cam is not None else "base (as recorded)"
    with ArtifactWriter(plan) as w:
        write_episodes(w, episodes, flags, req.object_names, frame, previous)
    return IngestOutcome(out, False, episodes, len(flags))


def _check_names(episodes: list[Episode], previous: EpisodesData | None, req: IngestRequest) -> None:
    ref_joints = previous.joint_names if previous else episodes[0].joint_names
    ref_actions = previous.action_names if previous else episodes[0].action_names
    for ep in episodes:
        if ep.joint_names != ref_joints:
            raise input_error(ep.source, f"joint names {ep.joint_names} differ from the other episodes' {ref_joints}")
        if ep.action_names != ref_actions:
            raise input_error(
                ep.source,
                f"action names differ from the other episodes' ({len(ep.action_names)} vs {len(ref_actions)})",
            )
    if previous and previous.object_names != req.object_names:
        raise input_error(req.append, f"objects {previous.object_names} differ from this call's {req.object_names}")


def _report(ep: Episode, say: Progress) -> None:
    s = ep.summary
    dup = sum(s["duplicates"].values())
    nonmono = sum(s["non_monotonic"].values())
    objs = "; ".join(
        f"{n}: {o['invalid_frames']} invalid frames, {o['outliers']} outliers, "
        f"{o['non_rigid']} non-rigid, {o['repaired']} repaired"
        for n, o in s["objects"].items()
    )
    say(
        f"{ep.source}: {s['frames']} frames at {s['rate_hz']:.2f} Hz ({s['duration_s']:.1f} s); "
        f"{dup} duplicate and {nonmono} out-of-order timestamps; {objs}"
    )


def write_episodes(
    w: ArtifactWriter,
    episodes: list[Episode],
    flags: list[int],
    object_names: list[str],
    poses_frame: str,
    previous: EpisodesData | None = None,
) -> None:
    """Fill an ``episodes`` artifact (layout: docs/artifacts.md): ``previous`` episodes first (--append), then
    ``episodes``; ``flags`` the split of all of them; ``poses_frame`` says how poses reached the base frame."""

    def cat(attr: str) -> np.ndarray:
        parts = [getattr(previous, attr)] if previous else []
        return np.concatenate(parts + [getattr(e, attr) for e in episodes])

    lengths = [len(e.timestamp) for e in episodes]
    ends = np.cumsum(lengths) + (int(previous.episode_ends[-1]) if previous else 0)
    episode_ends = np.concatenate([previous.episode_ends, ends]) if previous else ends
    total = int(episode_ends[-1])
    chunk = min(total, 4096)
    w.array("data/timestamp", cat("timestamp"), chunks=(chunk,), units="s")
    joint_pos = cat("joint_pos")
    w.array("data/joint_pos", joint_pos, chunks=(chunk, joint_pos.shape[1]), units="rad or m (per joint)")
    action = cat("action")
    w.array("data/action", action, chunks=(chunk, action.shape[1]))
    pose = cat("object_pose")
    w.array("data/object_pose", pose, chunks=(chunk, *pose.shape[1:]), units="m", frame="base")
    valid = cat("pose_valid")
    w.array("data/pose_valid", valid, chunks=(chunk, valid.shape[1]))
    w.array("meta/episode_ends", episode_ends.astype(np.int64))
    w.array("meta/split", np.asarray(flags, np.uint8), values=list(SPLIT_NAMES))
    ref = previous if previous else episodes[0]
    records = (previous.episodes if previous else []) + [
        {"source": e.source, "digest": e.digest, **e.summary} for e in episodes
    ]
    w.group_attrs(
        "meta",
        joint_names=ref.joint_names,
        action_names=ref.action_names,
        object_names=object_names if not previous else previous.object_names,
        episodes=records,
    )
    frame = poses_frame
    if previous and previous.poses_frame != frame:
        frame = f"mixed: earlier episodes {previous.poses_frame}, appended {frame}"
    all_objects = [o for r in records for o in r["objects"].values()]
    w.attrs(
        poses_frame=frame,
        episodes=len(episode_ends),
        frames=total,
        duplicates=sum(sum(r["duplicates"].values()) for r in records),
        non_monotonic=sum(sum(r["non_monotonic"].values()) for r in records),
        pose_outliers=sum(o["outliers"] for o in all_objects),
        pose_non_rigid=sum(o["non_rigid"] for o in all_objects),
        pose_repaired=sum(o["repaired"] for o in all_objects),
        pose_invalid_frames=int(np.sum(~valid)),
        val_episodes=int(sum(flags)),
    )
