"""``pdx viz --rerun``: the sample episode and the sample evaluation as rerun recordings, read back
(entity paths, frame counts, points per frame) with rerun's own reader."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from test_cli_calibrate import _one_line_error

rerun_chunk = pytest.importorskip("rerun.chunk")


def _entities(path: Path) -> dict[str, list]:
    """{entity path: its chunks} of a recording file."""
    out: dict[str, list] = {}
    for chunk in rerun_chunk.RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def _rows(chunks: list) -> int:
    return sum(c.num_rows for c in chunks if not c.is_static)


def test_dataset_episode_recording(cli, chain_data: Path, tmp_path: Path) -> None:
    dataset, out = chain_data / "dataset.zarr", tmp_path / "episode.rrd"
    r = cli("viz", str(dataset), "--episode", "1", "--rerun", str(out))
    assert r.exit_code == 0, r.output
    src = zarr.open_group(str(dataset), mode="r")
    ends = src["meta/episode_ends"][:]
    a, b = int(ends[0]), int(ends[1])
    valid = src["data/valid"][a:b]
    part = src["meta/point_part"][:]
    got = _entities(out)
    assert not any(p.startswith("/episode_0") for p in got)  # only the episode asked for
    hand = got["/episode_1/world/cloud/hand"]
    assert _rows(hand) == b - a and all(c.timeline_names == ["frame"] for c in hand)
    batch = hand[0].to_record_batch()
    assert len(batch.column("Points3D:positions")[0]) == int((part >= 0).sum())
    assert batch.column("frame").to_pylist()[:3] == [0, 1, 2]
    # the object: points and a posed mesh only where it was tracked; the mesh itself once (static)
    assert _rows(got["/episode_1/world/cloud/object"]) == int(valid.sum())
    mesh = got["/episode_1/world/object"]
    assert sum(c.is_static for c in mesh) == 1 and _rows(mesh) == int(valid.sum())
    # scalar series: one per region, joint and action, the phase and the mask
    for name in src["meta"].attrs["region_names"]:
        assert _rows(got[f"/episode_1/proximity/{name}"]) == int(np.isfinite(src["data/prox"][a:b, 0]).sum())
    for name in src["meta"].attrs["joint_names"]:
        assert _rows(got[f"/episode_1/state/{name}"]) == b - a
    assert _rows(got["/episode_1/phase"]) == _rows(got["/episode_1/valid"]) == b - a


def test_evaluation_recording_adds_the_controller_series(cli, chain_outputs: Path, tmp_path: Path) -> None:
    ev, out = chain_outputs / "eval.zarr", tmp_path / "eval.rrd"
    r = cli("viz", str(ev), "--rerun", str(out))
    assert r.exit_code == 0, r.output
    frames = zarr.open_group(str(ev), mode="r")["frames"]
    episode = int(frames["episode"][0])
    got = _entities(out)
    n = frames["mode"].shape[0]
    for key in ("dream", "p_int", "gate", "tau_dyn"):
        assert _rows(got[f"/episode_{episode}/eval/{key}"]) == n, key
    assert _rows(got[f"/episode_{episode}/eval/e_dyn"]) == int(np.isfinite(frames["e_dyn"][:]).sum())
    assert f"/episode_{episode}/world/cloud/hand" in got  # the evaluated episode's own data beside it


def test_rerun_bad_inputs(cli, chain_data: Path, tmp_path: Path, monkeypatch) -> None:
    dataset, out = chain_data / "dataset.zarr", tmp_path / "x.rrd"
    _one_line_error(cli("viz", str(dataset), "--episode", "99", "--rerun", str(out)), "--episode 99")
    _one_line_error(
        cli("viz", str(chain_data / "episodes.zarr"), "--rerun", str(out)),
        "episodes.zarr",
        "expected a 'dataset', an 'evaluation' or a 'sim-evaluation' artifact",
    )
    _one_line_error(cli("viz", str(dataset), "--rerun", str(out), "--spawn"), "--spawn and --rerun")
    monkeypatch.setitem(sys.modules, "rerun", None)
    _one_line_error(cli("viz", str(dataset), "--rerun", str(out)), "pip install 'pdx[viz]'")
    assert not out.exists()
