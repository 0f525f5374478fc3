"""``pdx export --format lerobot``: the LeRobotDataset v3.0 layout of the sample dataset, read back with
pyarrow and checked field by field against LeRobot's v3.0 layout and against the dataset itself."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from test_cli_calibrate import _one_line_error

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

INFO_KEYS = {
    "codebase_version",
    "robot_type",
    "total_episodes",
    "total_frames",
    "total_tasks",
    "chunks_size",
    "data_files_size_in_mb",
    "video_files_size_in_mb",
    "fps",
    "splits",
    "data_path",
    "video_path",
    "features",
}
INDEX_COLUMNS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
EPISODE_COLUMNS = {
    "episode_index",
    "tasks",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
}


@pytest.fixture(scope="module")
def exported(chain_data: Path, tmp_path_factory) -> tuple[Path, Path]:
    from typer.testing import CliRunner

    from pdx_cli.main import app

    dataset, out = chain_data / "dataset.zarr", tmp_path_factory.mktemp("lerobot") / "sample_lerobot"
    r = CliRunner().invoke(app, ["export", str(dataset), "--format", "lerobot", "--task", "grasp", "-o", str(out)])
    assert r.exit_code == 0, r.output
    return dataset, out


def test_lerobot_export_has_the_v3_layout(exported: tuple[Path, Path]) -> None:
    dataset, out = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    assert set(info) >= INFO_KEYS and info["codebase_version"] == "v3.0" and isinstance(info["fps"], int)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    features = info["features"]
    assert set(features) >= INDEX_COLUMNS
    for name, ft in features.items():
        assert {"dtype", "shape", "names"} <= set(ft), name
    source = zarr.open_group(str(dataset), mode="r")
    N = source["data/point_cloud"].shape[1]
    assert features["observation.point_cloud"] == {"dtype": "float32", "shape": [N, 3], "names": ["points", "xyz"]}
    assert features["observation.state"]["names"] == list(source["meta"].attrs["joint_names"])
    # the frames: every feature a column of its declared type, the bookkeeping columns consistent
    files = sorted((out / "data").glob("chunk-*/file-*.parquet"))
    table = pa.concat_tables([pq.read_table(f) for f in files])
    assert set(table.column_names) == set(features) and table.num_rows == info["total_frames"]
    state = table.schema.field("observation.state").type
    assert pa.types.is_fixed_size_list(state) and state.list_size == len(features["observation.state"]["names"])
    assert state.value_type == pa.float32()
    cloud_type = table.schema.field("observation.point_cloud").type
    assert cloud_type.list_size == N and cloud_type.value_type.list_size == 3
    # every observation feature is float32, so LeRobot's normaliser can take any of them
    for name in ("observation.phase", "observation.valid"):
        assert features[name]["dtype"] == "float32" and table.schema.field(name).type == pa.float32()
    first = source["meta"].attrs["object_names"][0]
    assert features["observation.environment_state"]["names"][:3] == [f"{first}.{c}" for c in "xyz"]
    np.testing.assert_array_equal(table["index"].to_numpy(), np.arange(table.num_rows))
    # the episodes table: LeRobot's columns, ranges that tile the frames, statistics per episode
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert set(episodes) >= EPISODE_COLUMNS
    assert any(k.startswith("stats/observation.state/") for k in episodes)
    ends = np.asarray(episodes["dataset_to_index"])
    np.testing.assert_array_equal(np.asarray(episodes["dataset_from_index"])[1:], ends[:-1])
    assert ends[-1] == info["total_frames"] and episodes["tasks"][0] == ["grasp"]
    frame_index, episode_index = table["frame_index"].to_numpy(), table["episode_index"].to_numpy()
    ts = table["timestamp"].to_numpy()
    for e, (a, b) in enumerate(zip(episodes["dataset_from_index"], ends, strict=True)):
        assert (episode_index[a:b] == e).all()
        np.testing.assert_array_equal(frame_index[a:b], np.arange(b - a))
    np.testing.assert_allclose(ts, frame_index / info["fps"], atol=1e-5)
    # the splits are ranges, the training episodes first
    split = source["meta/split"][:]
    train = int((split == 0).sum())
    assert info["splits"]["train"] == f"0:{train}" and info["splits"]["val"] == f"{train}:{len(split)}"
    # tasks.parquet: the task strings are the (pandas) index, task_index the column
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert tasks.to_pydict() == {"task": ["grasp"], "task_index": [0]}


def test_lerobot_export_holds_the_dataset_values(exported: tuple[Path, Path]) -> None:
    """Each exported episode equals its source episode where the dataset is finite; where an object was not
    tracked its points hold their last seen value (the mask is ``observation.valid``); no exported value is
    NaN; stats.json are LeRobot's statistics (count (1,), quantiles) of the exported values."""
    dataset, out = exported
    source = zarr.open_group(str(dataset), mode="r")
    table = pa.concat_tables([pq.read_table(f) for f in sorted((out / "data").glob("chunk-*/file-*.parquet"))])
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    ends = source["meta/episode_ends"][:]
    starts = np.concatenate([[0], ends[:-1]])
    N = source["data/point_cloud"].shape[1]
    for e, src in enumerate(episodes["pdx/source_episode"]):
        a, b = episodes["dataset_from_index"][e], episodes["dataset_to_index"][e]
        s, t = int(starts[src]), int(ends[src])
        assert b - a == t - s
        rows = table.slice(a, b - a)
        state = np.stack(rows["observation.state"].to_numpy(zero_copy_only=False))
        np.testing.assert_allclose(state, source["data/state"][s:t], rtol=1e-6, atol=1e-6)
        flat = rows["observation.point_cloud"].combine_chunks().flatten().flatten().to_numpy(zero_copy_only=False)
        cloud = flat.reshape(b - a, N, 3)
        expected = source["data/point_cloud"][s:t]
        assert np.isfinite(cloud).all()
        seen = np.isfinite(expected)
        np.testing.assert_allclose(cloud[seen], expected[seen], atol=1e-7)
        for f, p in zip(*np.nonzero(~seen.all(-1)), strict=True):  # a lost point: its last seen value
            before = np.flatnonzero(seen[: f + 1, p].all(-1))
            if len(before):
                np.testing.assert_allclose(cloud[f, p], expected[before[-1], p], atol=1e-7)
        valid = rows["observation.valid"].to_numpy(zero_copy_only=False)
        np.testing.assert_array_equal(valid, source["data/valid"][s:t].astype(np.float32))
        np.testing.assert_array_equal(rows["observation.phase"].to_numpy(), source["data/traj"][s:t])
        env = np.stack(rows["observation.environment_state"].to_numpy(zero_copy_only=False))
        pose = source["data/object_pose"][s:t]
        ok = np.isfinite(pose).all((-1, -2))
        np.testing.assert_allclose(env.reshape(b - a, -1, 9)[..., :3][ok], pose[..., :3, 3][ok], atol=1e-6)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    exported = flat_cloud(table).reshape(-1, 3).astype(np.float64)
    st = stats["observation.point_cloud"]
    assert np.asarray(st["mean"]).shape == (1, 3) and st["count"] == [table.num_rows]  # LeRobot's: (1,), frames
    np.testing.assert_allclose(np.asarray(st["mean"])[0], exported.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(st["max"])[0], exported.max(axis=0), rtol=1e-6)
    state = np.stack(table["observation.state"].to_numpy(zero_copy_only=False)).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(axis=0), rtol=1e-4, atol=1e-7)
    # quantiles: each episode's exact ones; the dataset's their frame-weighted mean (LeRobot's aggregate_stats)
    lengths = np.asarray(episodes["length"], float)
    q50 = np.stack(
        [
            np.quantile(state[a:b], 0.5, axis=0)
            for a, b in zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True)
        ]
    )
    np.testing.assert_allclose(np.asarray(episodes["stats/observation.state/q50"]), q50, atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["q50"], lengths @ q50 / lengths.sum(), atol=1e-6)
    for feature in stats.values():
        assert {"q01", "q10", "q50", "q90", "q99"} <= set(feature) and len(feature["count"]) == 1
        for values in feature.values():
            assert np.isfinite(np.asarray(values, float)).all()


def flat_cloud(table) -> np.ndarray:
    """The exported clouds of a table, flat (frames · points · 3)."""
    return table["observation.point_cloud"].combine_chunks().flatten().flatten().to_numpy(zero_copy_only=False)


def test_lerobot_export_reruns_and_bad_inputs(cli, exported: tuple[Path, Path], tmp_path: Path, monkeypatch) -> None:
    dataset, out = exported
    again = cli("export", str(dataset), "--format", "lerobot", "--task", "grasp", "-o", str(out))
    assert again.exit_code == 0 and "up to date" in again.stderr
    other = cli("export", str(dataset), "--format", "lerobot", "-o", str(out))
    _one_line_error(other, str(out), "other inputs or options", "--force")
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "keep.txt").write_text("x")
    _one_line_error(
        cli("export", str(dataset), "--format", "lerobot", "--force", "-o", str(folder)), "not a pdx LeRobot export"
    )
    assert (folder / "keep.txt").read_text() == "x"  # never deleted
    new = tmp_path / "new"
    _one_line_error(
        cli("export", str(dataset.parent / "episodes.zarr"), "--format", "lerobot", "-o", str(new)),
        "episodes.zarr",
        "expected a 'dataset' artifact",
    )
    _one_line_error(cli("export", str(dataset), "--format", "lerobot", "--points", "64", "-o", str(new)), "--points")
    _one_line_error(cli("export", str(dataset), "--format", "dp3", "--task", "x", "-o", str(new)), "--task")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    _one_line_error(cli("export", str(dataset), "--format", "lerobot", "-o", str(new)), "pip install 'pdx[lerobot]'")
    assert not new.exists()


def test_lerobot_itself_loads_merges_normalises_and_trains_on_the_export(exported: tuple[Path, Path], tmp_path) -> None:
    """scripts/check_lerobot_export.py with the real LeRobot, in its own environment (LeRobot 0.4 pins torch
    < 2.11): set PDX_LEROBOT_PYTHON to that environment's python (README, "Checking the exports")."""
    import os
    import subprocess

    python = os.environ.get("PDX_LEROBOT_PYTHON")
    if not python:
        pytest.skip("PDX_LEROBOT_PYTHON is not set (an environment with lerobot installed)")
    script = Path(__file__).resolve().parent.parent / "scripts" / "check_lerobot_export.py"
    r = subprocess.run([python, str(script), str(exported[1]), str(tmp_path / "work")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    for step in ("1. LeRobotDataset", "2. MultiLeRobotDataset", "3. aggregate_datasets", "QUANTILES", "5. ACT"):
        assert step in r.stdout, r.stdout
