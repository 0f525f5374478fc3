"""``pdx export --format lerobot``: a dataset artifact as a LeRobotDataset v3.0 folder, written with pyarrow.

The layout (docs/export.md) is LeRobot's v3.0 one:

- ``data/chunk-CCC/file-FFF.parquet``: one row per frame, many episodes per file (a file is closed
  once it passes ``info.json``'s ``data_files_size_in_mb``; 1000 files per chunk folder);
- ``meta/info.json``: codebase version, fps, totals, splits, path templates and the feature schema;
- ``meta/stats.json``: per feature min, max, mean, std, count over every frame (NaN ignored, pdx's
  streaming statistics);
- ``meta/tasks.parquet``: the task strings (the pandas index ``task``) and their ``task_index``;
- ``meta/episodes/chunk-000/file-000.parquet``: per episode its length, tasks, frame range, data file
  and statistics (``stats/FEATURE/STAT``).

Beside LeRobot's standard ``observation.state`` and ``action``, the rows carry pdx's own features:
``observation.point_cloud`` (N, 3) float32 metres in the robot base frame (NaN where an object was
not tracked: no fill, the mask is ``observation.valid``), ``observation.proximity`` (R,) region
proximity, ``observation.phase`` (the o^traj label, 0/1) and ``observation.valid``. Training episodes
come first, so the splits are index ranges as LeRobot's are. ``meta/pdx.json`` keeps what LeRobot has
no field for (the point layout, the source dataset and its digest, the measured frame rate).
Episodes are read one at a time, never the whole dataset.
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
STAT_NAMES = ("min", "max", "mean", "std", "count")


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
    """One per-frame column: the dataset array it comes from, its LeRobot dtype, shape and names."""

    key: str
    source: str
    dtype: str
    shape: tuple[int, ...]
    names: Any


def _features(art: Artifact) -> list[_Feature]:
    meta = art.root["meta"].attrs
    S, A = art.array("data/state").shape[1], art.array("data/action").shape[1]
    N, R = art.array("data/point_cloud").shape[1], art.array("data/prox").shape[1]
    return [
        _Feature("observation.state", "data/state", "float32", (S,), list(meta["joint_names"])),
        _Feature("action", "data/action", "float32", (A,), list(meta["action_names"])),
        _Feature("observation.point_cloud", "data/point_cloud", "float32", (N, 3), ["points", "xyz"]),
        _Feature("observation.proximity", "data/prox", "float32", (R,), list(meta["region_names"])),
        _Feature("observation.phase", "data/traj", "int64", (1,), None),
        _Feature("observation.valid", "data/valid", "bool", (1,), None),
    ]


def _arrow_type(pa, f: _Feature):
    scalar = {"float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_()}[f.dtype]
    if f.shape == (1,):
        return scalar  # LeRobot keeps (1,) features as plain columns
    t = scalar
    for n in reversed(f.shape):
        t = pa.list_(t, n)
    return t


def _column(pa, f: _Feature, values: np.ndarray):
    """A column of ``values`` (L, *shape) as a (nested) fixed-size list array, without Python lists."""
    flat = np.ascontiguousarray(values, dtype={"float32": np.float32, "int64": np.int64, "bool": np.bool_}[f.dtype])
    arr = pa.array(flat.reshape(-1))
    if f.shape == (1,):
        return arr
    for n in reversed(f.shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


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


def _stats(stats: StreamingStats, shape: tuple[int, ...]) -> dict[str, list]:
    """LeRobot's per-feature statistics, each shaped like the feature (a point cloud's per axis: (1, 3))."""
    out_shape = (1, 3) if len(shape) == 2 else shape
    values = {"min": stats.lo, "max": stats.hi, "mean": stats.mean, "std": stats.std, "count": stats.count}
    return {k: np.asarray(v, int if k == "count" else float).reshape(out_shape).tolist() for k, v in values.items()}


def _feature_rows(f: _Feature, values: np.ndarray) -> np.ndarray:
    """``values`` as rows of statistics features: a point cloud per axis, a scalar as one feature."""
    if len(f.shape) == 2:
        return values.reshape(-1, 3)
    return values.reshape(len(values), -1).astype(np.float64)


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
            for f in features:
                values = art.read(f.source, slice(a, b))
                columns[f.key] = _column(pa, f, values)
                one = StreamingStats(totals[f.key].count.shape[0])
                rows = _feature_rows(f, values)
                one.update(rows)
                totals[f.key].update(rows)
                ep_stats[f.key] = _stats(one, f.shape)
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
        stats = {f.key: _stats(totals[f.key], f.shape) for f in features}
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
