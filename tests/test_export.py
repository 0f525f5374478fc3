"""``pdx export --format dp3``: the hold-last-valid fill, farthest-point sampling, and DP3's loading path
(ReplayBuffer keys, sequence sampler, normaliser fit) re-created on the export of the sample dataset."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from test_cli_calibrate import _one_line_error

from pipelines.export.fill import hold_last_valid
from pipelines.geometry.point_sampling import farthest_point_indices

DP3_KEYS = ("state", "action", "point_cloud", "img")  # AdroitDataset's ReplayBuffer keys


def test_hold_last_valid() -> None:
    x = np.arange(5 * 3 * 2, dtype=float).reshape(5, 3, 2)
    x[[0, 2], 0] = np.nan  # point 0 unseen in frames 0 and 2
    x[1:4, 1, 1] = np.nan  # one component is enough to make the point unseen
    x[:, 2] = np.nan  # point 2 never seen
    y = hold_last_valid(x)
    np.testing.assert_array_equal(y[[0, 1, 2, 3, 4], 0], x[[1, 1, 1, 3, 4], 0])  # before: the first seen
    np.testing.assert_array_equal(y[:, 1], x[[0, 0, 0, 0, 4], 1])
    assert np.isnan(y[:, 2]).all()


def _fps_reference(points: np.ndarray, count: int) -> list[int]:
    taken = [0]
    nearest = ((points - points[0]) ** 2).sum(-1)
    while len(taken) < count:
        taken.append(int(np.argmax(nearest)))
        nearest = np.minimum(nearest, ((points - points[taken[-1]]) ** 2).sum(-1))
    return taken


def test_farthest_point_sampling() -> None:
    line = np.zeros((1, 10, 3))
    line[0, :, 0] = np.arange(10)
    assert farthest_point_indices(line, 4)[0].tolist() == [0, 9, 4, 2]  # ties go to the first
    # continuous points: no near-ties (this seed's closest call is far above float32 rounding)
    cloud = np.random.default_rng(3).uniform(-0.3, 0.3, size=(6, 200, 3))
    got = farthest_point_indices(cloud, 30)
    for b in range(6):
        assert got[b].tolist() == _fps_reference(cloud[b], 30)
    assert farthest_point_indices(line, 12)[0].tolist() == [*range(10), 0, 1]  # more than there are: repeat


def _sequences(ends: np.ndarray, horizon: int, pad_before: int, pad_after: int) -> list[tuple[int, int, int, int]]:
    """DP3's SequenceSampler index: (buffer start, buffer end, sample start, sample end) per window."""
    out, start = [], 0
    for end in ends:
        length = end - start
        for i in range(-pad_before, length - horizon + pad_after + 1):
            a, b = max(i, 0) + start, min(i + horizon, length) + start
            out.append((a, b, a - (i + start), horizon - ((i + horizon + start) - b)))
        start = end
    return out


def test_dp3_export_loads_as_dp3_does(cli, chain_data: Path, tmp_path: Path) -> None:
    dataset, out = chain_data / "dataset.zarr", tmp_path / "dp3.zarr"
    r = cli("export", str(dataset), "--format", "dp3", "--points", "256", "-o", str(out))
    assert r.exit_code == 0, r.output
    root = zarr.open_group(str(out), mode="r")
    assert root.metadata.zarr_format == 2  # DP3 pins zarr 2
    ends = root["meta/episode_ends"][:]
    assert ends.dtype == np.int64
    data = {k: root["data"][k][:] for k in root["data"].array_keys()}
    assert set(DP3_KEYS) <= set(data)
    for key, values in data.items():  # ReplayBuffer's own check
        assert values.shape[0] == ends[-1], key
        if values.dtype.kind == "f":
            assert np.isfinite(values).all(), key
    assert data["point_cloud"].shape[1:] == (256, 3) and data["point_cloud"].dtype == np.float32
    windows = _sequences(ends, horizon=4, pad_before=1, pad_after=3)
    assert len(windows) == sum(L - 4 + 1 + 1 + 3 for L in np.diff(np.concatenate([[0], ends])))
    a, b, s, e = windows[0]
    sample = np.zeros((4, *data["point_cloud"].shape[1:]), np.float32)
    sample[s:e] = data["point_cloud"][a:b]
    sample[:s], sample[e:] = sample[s], sample[e - 1]  # the sampler's edge padding
    assert np.isfinite(sample).all()
    for key in ("action", "state", "point_cloud"):  # the 'limits' normaliser: min/max over the last axis
        flat = data[key].reshape(-1, data[key].shape[-1])
        lo, hi = flat.min(0), flat.max(0)
        assert np.isfinite(lo).all() and np.isfinite(hi).all()
    source = zarr.open_group(str(dataset), mode="r")
    cloud, valid = source["data/point_cloud"], source["data/valid"][:]
    np.testing.assert_array_equal(data["valid"], valid)  # the mask is kept
    part = source["meta/point_part"][:]
    for t in (int(np.flatnonzero(valid)[0]), int(np.flatnonzero(~valid)[0])):
        frame = cloud[t]
        exported = data["point_cloud"][t]
        if valid[t]:  # every exported point is a point of the frame's cloud
            d = np.linalg.norm(exported[:, None] - frame[None], axis=-1).min(1)
            assert d.max() < 1e-6
        else:  # an unseen frame's object points are those of the last frame seen before it (or the first after)
            assert np.isnan(frame[part < 0]).all()
            seen = np.flatnonzero(valid[:t])
            held = cloud[int(seen[-1])] if len(seen) else cloud[int(np.flatnonzero(valid)[0])]
            held = np.where(np.isnan(frame), held, frame)
            d = np.linalg.norm(exported[:, None] - held[None], axis=-1).min(1)
            assert d.max() < 1e-6
    again = cli("export", str(dataset), "--format", "dp3", "--points", "256", "-o", str(out))
    assert again.exit_code == 0 and "up to date" in again.stderr


def test_dp3_export_gives_each_part_its_point_budget(cli, chain_data: Path, tmp_path: Path) -> None:
    """--points-per-part: each part's budget exactly, in the order given, every point one of its part's (or
    its held copy); a part not named is left out; a name the dataset lacks, a zero budget: one line."""
    dataset, out = chain_data / "dataset.zarr", tmp_path / "parts.zarr"
    source = zarr.open_group(str(dataset), mode="r")
    names = list(source["meta"].attrs["object_names"])
    part = source["meta/point_part"][:]
    r = cli("export", str(dataset), "--format", "dp3", "--points-per-part", f"{names[0]}=40", "--points-per-part",
            "hand=100", "-o", str(out))  # fmt: skip
    assert r.exit_code == 0, r.output
    root = zarr.open_group(str(out), mode="r")
    exported = root["data/point_cloud"]
    assert exported.shape[1:] == (140, 3) and root.attrs["points_per_part"] == [[names[0], 40], ["hand", 100]]
    valid = source["data/valid"][:]
    t = int(np.flatnonzero(valid)[-1])
    frame, got = source["data/point_cloud"][t], exported[t]
    for sl, code in ((slice(0, 40), part == -1), (slice(40, 140), part >= 0)):
        d = np.linalg.norm(got[sl][:, None] - frame[code][None], axis=-1).min(1)
        assert d.max() < 1e-6  # the budget's points are that part's
    assert len(np.unique(got[40:], axis=0)) == 100  # 100 distinct hand points (fewer than the part has)
    bad = tmp_path / "bad.zarr"
    _one_line_error(
        cli("export", str(dataset), "--format", "dp3", "--points-per-part", "ball=10", "-o", str(bad)),
        "--points-per-part ball: no such part (parts: hand, " + ", ".join(names),
    )
    _one_line_error(
        cli("export", str(dataset), "--format", "dp3", "--points-per-part", "hand=0", "-o", str(bad)), "hand=0"
    )
    assert not bad.exists()


def test_dp3_itself_loads_the_export(cli, chain_data: Path, tmp_path: Path) -> None:
    """scripts/check_dp3_export.py with DP3's own AdroitDataset and normaliser (zarr 2.12), in an environment
    of its own: PDX_DP3_PYTHON names its python, PDX_DP3_PYTHONPATH what it needs on its path (README)."""
    import os
    import subprocess

    python = os.environ.get("PDX_DP3_PYTHON")
    if not python:
        pytest.skip("PDX_DP3_PYTHON is not set (an environment with DP3's diffusion_policy_3d and zarr 2.12)")
    out, dataset = tmp_path / "parts.zarr", chain_data / "dataset.zarr"
    first = zarr.open_group(str(dataset), mode="r")["meta"].attrs["object_names"][0]
    parts = ("--points-per-part", "hand=100", "--points-per-part", f"{first}=40")
    r = cli("export", str(dataset), "--format", "dp3", *parts, "-o", str(out))
    assert r.exit_code == 0, r.output
    env = {**os.environ, "PYTHONPATH": os.environ.get("PDX_DP3_PYTHONPATH", "")}
    script = Path(__file__).resolve().parent.parent / "scripts" / "check_dp3_export.py"
    done = subprocess.run([python, str(script), str(out)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "3. windows: (4, 140, 3)" in done.stdout and "hand 100" in done.stdout, done.stdout


def test_export_bad_input(cli, chain_data: Path, tmp_path: Path) -> None:
    dataset = chain_data / "dataset.zarr"
    out = tmp_path / "x.zarr"
    _one_line_error(
        cli("export", str(chain_data / "episodes.zarr"), "--format", "dp3", "-o", str(out)),
        "episodes.zarr",
        "expected a 'dataset' artifact",
    )
    _one_line_error(cli("export", str(dataset), "--format", "lerobott", "-o", str(out)), "--format", "lerobott")
    _one_line_error(cli("export", str(dataset), "--format", "dp3", "--points", "0", "-o", str(out)), "--points")
    assert not out.exists()
    damaged = tmp_path / "damaged.zarr"
    shutil.copytree(dataset, damaged)
    chunk = next(
        p for p in sorted((damaged / "data" / "point_cloud").rglob("*")) if p.is_file() and p.name != "zarr.json"
    )
    chunk.write_bytes(b"\x00garbage")
    _one_line_error(
        cli("export", str(damaged), "--format", "dp3", "-o", str(out)), "damaged.zarr", "data/point_cloud", "decode"
    )
    assert not out.exists()


@pytest.mark.parametrize("points", [1024])
def test_export_keeps_every_point_when_asked_for_all(cli, chain_data: Path, tmp_path: Path, points: int) -> None:
    """With as many points as the cloud has, the export is the cloud itself (hold-filled), in order."""
    out = tmp_path / "all.zarr"
    assert (
        cli(
            "export", str(chain_data / "dataset.zarr"), "--format", "dp3", "--points", str(points), "-o", str(out)
        ).exit_code
        == 0
    )
    source = zarr.open_group(str(chain_data / "dataset.zarr"), mode="r")
    valid = source["data/valid"][:]
    t = int(np.flatnonzero(valid)[-1])
    np.testing.assert_allclose(
        zarr.open_group(str(out), mode="r")["data/point_cloud"][t], source["data/point_cloud"][t]
    )
