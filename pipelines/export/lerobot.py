"""``pdx export --format lerobot``: a dataset artifact as a LeRobotDataset v3.0 folder, written with pyarrow.

The layout (docs/export.md) is LeRobot's v3.0 one:

- ``data/chunk-CCC/file-FFF.parquet``: one row per frame, many episodes per file (a file is closed
  once it passes ``info.json``'s ``data_files_size_in_mb``; 1000 files per chunk folder);
- ``meta/info.json``: codebase version, fps, totals, splits, path templates and the feature schema;
- ``meta/stats.json``: per feature min, max, mean, std, count (frames, shape (1,)) and the quantiles
  q01, q10, q50, q90, q99 (each episode's own, aggregated as LeRobot's ``aggregate_stats`` does);
- ``meta/tasks.parquet``: the task strings (the pandas index ``task``) and their ``task_index``;
- ``meta/episodes/chunk-000/file-000.parquet``: per episode its length, tasks, frame range, data file
  and statistics (``stats/FEATURE/STAT``).

Beside LeRobot's standard ``observation.state`` and ``action``, the rows carry
``observation.environment_state`` (each tracked object's pose in the robot base frame: position and the
first two rotation columns, what stock ACT and Diffusion policies take as the environment) and pdx's
own features: ``observation.point_cloud`` (N, 3) float32 metres in the robot base frame (nested fixed-size
lists, which LeRobot casts to its Array2D: docs/export.md), ``observation.proximity`` (R,)
region proximity, ``observation.phase`` (the o^traj label) and ``observation.valid`` (1 where the frame's
object poses were measured), all float32. No value is NaN: where an object was not tracked its points,
proximity and pose hold their last seen value (``export.fill``), and ``observation.valid`` says so.
Training episodes come first, so the splits are index ranges as LeRobot's are. ``meta/pdx.json`` keeps
what LeRobot has no field for (the point layout, the source dataset and its digest, the measured frame
rate). Episodes are read one at a time, never the whole dataset.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines import __version__
from pipelines.artifacts import DATASET, Artifact, EpisodesOutcome, code_digest, open_artifact, replace_atomic
from pipelines.errors import PdxError, input_error
from pipelines.export.fill import hold_last_valid
from pipelines.learning.normalizer import StreamingStats
from pipelines.step_params import param, recipe_params

Progress = Callable[[str], None]
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_FILE_MB = 100  # a data file is closed past this size (LeRobot's default)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
PDX_META = "meta/pdx.json"  # what marks a folder as a pdx export (and holds its recipe)
# LeRobot's bookkeeping columns, present in every v3.0 dataset
INDEX_FEATURES = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's default quantiles
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise PdxError("pdx export --format lerobot needs pyarrow: pip install 'pdx[lerobot]'") from exc
    return pa, pq


@dataclass(frozen=True)
class LeRobotOptions:
    """The options of ``--format lerobot``, declared once (:mod:`pipelines.step_params`)."""

    task: str = param("", help="lerobot: the task string of every episode (default: 'manipulate the OBJECT NAMES').")
    robot_type: str = param("", help="lerobot: info.json's robot_type (default: null).")

    def params(self) -> dict[str, Any]:
        return {**recipe_params(self), "format": "lerobot", "codebase_version": CODEBASE_VERSION}


@dataclass(frozen=True)
class _Feature:
    """One per-frame column: its LeRobot dtype, shape and names (all float32)."""

    key: str
    shape: tuple[int, ...]
    names: Any
    dtype: str = "float32"


def _features(art: Artifact) -> list[_Feature]:
    meta = art.root["meta"].attrs
    S, A = art.array("data/state").shape[1], art.array("data/action").shape[1]
    N, R = art.array("data/point_cloud").shape[1], art.array("data/prox").shape[1]
    pose_names = [f"{o}.{c}" for o in meta["object_names"] for c in POSE_COMPONENTS]  # goal markers included
    return [
        _Feature("observation.state", (S,), list(meta["joint_names"])),
        _Feature("action", (A,), list(meta["action_names"])),
        _Feature("observation.environment_state", (len(pose_names),), pose_names),
        _Feature("observation.point_cloud", (N, 3), ["points", "xyz"]),
        _Feature("observation.proximity", (R,), list(meta["region_names"])),
        _Feature("observation.phase", (1,), None),
        _Feature("observation.valid", (1,), None),
    ]


# an object's pose as environment state: position (m), then the first two columns of its rotation
# (a continuous representation, unlike a quaternion's sign flip or Euler angles' wrap)
POSE_COMPONENTS = ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21")


def _episode_values(art: Artifact, a: int, b: int) -> dict[str, np.ndarray]:
    """Every feature's values (L, *shape) float32 of frames a..b, finite (``export.fill``): NaN points,
    proximity and poses hold their last seen value; a point never seen in the episode stands in as point 0
    (a hand point), a pose never seen as the identity at the origin, a proximity as 0."""
    cloud = hold_last_valid(art.read("data/point_cloud", slice(a, b)))
    cloud = np.where(np.isfinite(cloud).all(-1, keepdims=True), cloud, cloud[:, :1])
    pose = hold_last_valid(art.read("data/object_pose", slice(a, b)).astype(np.float64))
    pose = np.where(np.isfinite(pose), pose, np.eye(4))
    env = np.concatenate([pose[..., :3, 3], pose[..., :3, 0], pose[..., :3, 1]], axis=-1)  # (L, O, 9)
    values = {
        "observation.state": art.read("data/state", slice(a, b)),
        "action": art.read("data/action", slice(a, b)),
        "observation.environment_state": env.reshape(len(env), -1),
        "observation.point_cloud": cloud,
        "observation.proximity": np.nan_to_num(hold_last_valid(art.read("data/prox", slice(a, b)))),
        "observation.phase": art.read("data/traj", slice(a, b)).reshape(-1, 1),
        "observation.valid": art.read("data/valid", slice(a, b)).reshape(-1, 1),
    }
    return {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in values.items()}


def _arrow_type(pa, f: _Feature):
    if f.shape == (1,):
        return pa.float32()  # LeRobot keeps (1,) features as plain columns
    if len(f.shape) == 1:
        return pa.list_(pa.float32(), f.shape[0])
    return pa.list_(pa.list_(pa.float32(), f.shape[1]), f.shape[0])


def _column(pa, f: _Feature, values: np.ndarray):
    """A column of ``values`` (L, *shape) float32, without Python lists."""
    flat = pa.array(values.reshape(-1))
    if f.shape == (1,):
        return flat
    if len(f.shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, f.shape[0])
    N, C = f.shape
    return pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(flat, C), N)


def _episode_ranges(art: Artifact) -> tuple[list[tuple[int, int, int]], int]:
    """(start, end, source episode) in export order (training episodes first) and the training count."""
    ends = art.read("meta/episode_ends").astype(np.int64)
    split = art.read("meta/split")
    starts = np.concatenate([[0], ends[:-1]])
    order = [*np.flatnonzero(split == 0), *np.flatnonzero(split != 0)]
    return [(int(starts[i]), int(ends[i]), int(i)) for i in order], int((split == 0).sum())


def _frame_rate(art: Artifact) -> float:
    """Frames per second from the first episode's timestamps (median step)."""
    end = int(art.read("meta/episode_ends")[0])
    t = art.read("data/timestamp", slice(0, end))
    if len(t) < 2:
        raise input_error(art.path, "data/timestamp: the first episode has fewer than 2 frames (no frame rate)")
    return float(1.0 / np.median(np.diff(t)))


def _stat_rows(f: _Feature, values: np.ndarray) -> np.ndarray:
    """``values`` as rows of statistics: a point cloud's per axis (its points are not a fixed layout)."""
    return values.reshape(-1, 3) if len(f.shape) == 2 else values.reshape(len(values), -1)


def _shaped(f: _Feature, v: np.ndarray) -> list:
    """A statistic shaped as LeRobot reads it: like the feature; a point cloud's per axis, (1, 3)."""
    return np.asarray(v, float).reshape((1, 3) if len(f.shape) == 2 else f.shape).tolist()


def _episode_stats(f: _Feature, rows: np.ndarray, frames: int) -> dict[str, list]:
    """One episode's statistics of a feature from its ``_stat_rows`` (of ``frames`` frames), quantiles exact."""
    rows = rows.astype(np.float64)
    one = StreamingStats(rows.shape[1])
    one.update(rows)
    q = np.quantile(rows, list(QUANTILES.values()), axis=0)
    stats = {"min": one.lo, "max": one.hi, "mean": one.mean, "std": one.std}
    out = {k: _shaped(f, v) for k, v in stats.items()} | {k: _shaped(f, q[i]) for i, k in enumerate(QUANTILES)}
    return out | {"count": [frames]}


def _dataset_stats(f: _Feature, total: StreamingStats, episodes: list[dict[str, list]]) -> dict[str, list]:
    """The dataset's statistics of a feature: min, max, mean and std over every frame (``total``), count the
    frames; each quantile the frame-weighted mean of the episodes' (``aggregate_stats`` of LeRobot, so that a
    LeRobot aggregation of pdx exports gives what one export of all their episodes does)."""
    counts = np.array([e["count"][0] for e in episodes], float)
    moments = {"min": total.lo, "max": total.hi, "mean": total.mean, "std": total.std}
    out = {k: _shaped(f, v) for k, v in moments.items()}
    for k in QUANTILES:
        q = np.stack([np.asarray(e[k], float) for e in episodes])
        out[k] = (np.tensordot(counts, q, axes=1) / counts.sum()).tolist()
    return out | {"count": [int(counts.sum())]}


def _info(features: list[_Feature], fps: int, episodes: int, frames: int, train: int, robot: str) -> dict:
    feats: dict[str, Any] = {f.key: {"dtype": f.dtype, "shape": list(f.shape), "names": f.names} for f in features}
    feats |= {k: {"dtype": d, "shape": [1], "names": None} for k, d in INDEX_FEATURES.items()}
    splits = {"train": f"0:{train}"}
    if episodes > train:
        splits["val"] = f"{train}:{episodes}"
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot or None,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": None,
        "features": feats,
    }


def _write_tasks(pa, pq, path: Path, task: str) -> None:
    """meta/tasks.parquet as pandas writes it: the task strings are the index (``task``), one column
    ``task_index``; the pandas metadata tells pandas (LeRobot reads it with ``pd.read_parquet``) so."""
    table = pa.table({"task": pa.array([task]), "task_index": pa.array([0], pa.int64())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64"},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object"},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def _check_output(out: Path, recipe: dict, force: bool) -> bool:
    """True when ``out`` already holds this export; an error for anything there but a pdx export."""
    if not (out.exists() or out.is_symlink()):
        return False
    marker = out / PDX_META
    if not marker.is_file():
        raise input_error(out, "output path exists and is not a pdx LeRobot export; choose another path")
    if force:
        return False
    try:
        same = json.loads(marker.read_text()).get("recipe") == recipe
    except (OSError, ValueError):
        same = False
    if same:
        return True
    raise input_error(out, "holds a LeRobot export of other inputs or options; use --force to replace it")


def run_export_lerobot(
    dataset: Path, req: LeRobotOptions, out: Path, force: bool = False, progress: Progress | None = None
) -> EpisodesOutcome:
    """Write the LeRobot v3.0 export of ``dataset`` to the folder ``out``; nothing when it is up to date."""
    pa, pq = _pa()
    say = progress or (lambda _m: None)
    art = open_artifact(dataset, DATASET)
    recipe = {"params": req.params(), "dataset": art.meta.digest, "pdx": __version__, "code": code_digest()}
    out = Path(out)
    if _check_output(out, recipe, force):
        return EpisodesOutcome(out, True)
    features = _features(art)
    ranges, train = _episode_ranges(art)
    if not ranges:
        raise input_error(dataset, "the dataset holds no episode")
    rate = _frame_rate(art)
    fps = max(1, round(rate))
    task = req.task or f"manipulate the {', '.join(art.root['meta'].attrs['object_names'])}"
    schema = pa.schema(
        [(f.key, _arrow_type(pa, f)) for f in features]
        + [(k, {"float32": pa.float32(), "int64": pa.int64()}[d]) for k, d in INDEX_FEATURES.items()]
    )
    row_bytes = sum(4 * int(np.prod(f.shape)) for f in features) + 36

    def write(tmp: Path) -> None:
        (tmp / "meta").mkdir(parents=True)
        totals = {f.key: StreamingStats(3 if len(f.shape) == 2 else int(np.prod(f.shape))) for f in features}
        per_episode: dict[str, list[dict[str, list]]] = {f.key: [] for f in features}
        episode_rows: dict[str, list] = {}
        chunk = file = 0
        writer, file_bytes, at = None, 0, 0
        for e, (a, b, source) in enumerate(ranges):
            L = b - a
            if writer is not None and file_bytes + L * row_bytes > DATA_FILE_MB * 2**20:
                writer.close()
                writer, file_bytes = None, 0
                file += 1
                chunk, file = (chunk + 1, 0) if file >= CHUNKS_SIZE else (chunk, file)
            if writer is None:
                path = tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, schema, compression="snappy")
            columns, ep_stats = {}, {}
            block = _episode_values(art, a, b)
            for f in features:
                columns[f.key] = _column(pa, f, block[f.key])
                rows = _stat_rows(f, block[f.key])
                ep_stats[f.key] = _episode_stats(f, rows, L)
                totals[f.key].update(rows)
                per_episode[f.key].append(ep_stats[f.key])
            frame = np.arange(L)
            columns |= {
                "timestamp": pa.array((frame / fps).astype(np.float32)),
                "frame_index": pa.array(frame.astype(np.int64)),
                "episode_index": pa.array(np.full(L, e, np.int64)),
                "index": pa.array(np.arange(at, at + L, dtype=np.int64)),
                "task_index": pa.array(np.zeros(L, np.int64)),
            }
            writer.write_table(pa.table(columns, schema=schema))
            file_bytes += L * row_bytes
            row = {
                "episode_index": e,
                "tasks": [task],
                "length": L,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": at,
                "dataset_to_index": at + L,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
                "pdx/source_episode": source,
            }
            for key, st in ep_stats.items():
                for name in STAT_NAMES:
                    row[f"stats/{key}/{name}"] = st[name]
            for k, v in row.items():
                episode_rows.setdefault(k, []).append(v)
            at += L
            say(f"episode {e + 1}/{len(ranges)}: {L} frames")
        writer.close()
        episodes_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True)
        pq.write_table(pa.table(episode_rows), episodes_path)
        _write_tasks(pa, pq, tmp / TASKS_PATH, task)
        stats = {f.key: _dataset_stats(f, totals[f.key], per_episode[f.key]) for f in features}
        info = _info(features, fps, len(ranges), at, train, req.robot_type)
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        pdx = {
            "recipe": recipe,
            "source": str(dataset),
            "frame_rate_hz": rate,
            "point_part": art.read("meta/point_part").astype(int).tolist(),
            "object_names": list(art.root["meta"].attrs["object_names"]),
            "goal_names": list(art.root["meta"].attrs.get("goal_names", [])),
        }
        (tmp / PDX_META).write_text(json.dumps(pdx, indent=2))

    out.parent.mkdir(parents=True, exist_ok=True)
    replace_atomic(out, write)  # a previous pdx export is replaced only once the new one is complete
    return EpisodesOutcome(out, False, len(ranges), sum(b - a for a, b, _ in ranges))
