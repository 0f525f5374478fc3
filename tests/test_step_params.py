"""Step parameters declared once (pipelines/step_params.py): the CLI options, the pipeline-file keys, the
config-file keys and the docs come from each data step's request dataclass."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLE
from test_cli_calibrate import _one_line_error

from pdx_cli.options import request_from_cli
from pipelines.calibration.step import CalibrateRequest
from pipelines.dataset.request import BuildRequest
from pipelines.errors import PdxError
from pipelines.ingest.step import IngestRequest, load_episodes
from pipelines.sim.record import RecordRequest
from pipelines.step_params import file_keys, request_from_table

ROOT = Path(__file__).resolve().parents[1]
STEPS = {
    "calibrate": CalibrateRequest,
    "ingest": IngestRequest,
    "sim-record": RecordRequest,
    "build-dataset": BuildRequest,
}


def _section(step: str) -> str:
    text = (ROOT / "docs" / "pipeline.md").read_text()
    start = text.index(f"## `[{step}]`")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


@pytest.mark.parametrize("step", sorted(STEPS))
def test_docs_name_every_pipeline_file_key(step: str) -> None:
    section = _section(step)
    named = set(re.findall(r"`\[?(?:[a-z-]+\.)?([a-z_]+)\]?`", section))
    missing = sorted(file_keys(STEPS[step]) - named)
    assert not missing, f"docs/pipeline.md [{step}] does not name {missing}"


def test_group_sub_table_and_flat_group(tmp_path: Path) -> None:
    file = tmp_path / "p.toml"
    calib = request_from_table(
        CalibrateRequest,
        {
            "mesh": "m.obj",
            "depth": "d.png",  # one path where a list may stand
            "mask": ["k.png"],
            "intrinsics": ["K.json"],
            "cleaning": {"median_tol_m": 0.02, "cluster": False},
            "fit": {"coarse_points": 100},
            "report": "rep",
        },
        tmp_path,
        tmp_path / "out",
        file,
        "calibrate",
    )
    assert calib.depth == (tmp_path / "d.png",)
    assert calib.cleaning.median_tol_m == 0.02 and calib.cleaning.cluster is False
    assert calib.cleaning.erode_px == 1  # the other settings keep their defaults
    assert calib.fit.coarse_points == 100 and calib.fit.seed == 0
    assert calib.report == tmp_path / "out" / "rep"  # a written path is relative to --out
    assert calib.params()["cleaning"]["median_tol_m"] == 0.02 and calib.params()["views"] == 1
    ingest = request_from_table(
        IngestRequest, {"recordings": ["a.mcap"], "max_speed": 3}, tmp_path, tmp_path, file, "x"
    )
    assert ingest.sync.max_speed_m_s == 3.0 and ingest.sync.min_frames == 10


def test_bad_values_name_the_file_step_and_key(tmp_path: Path) -> None:
    file = tmp_path / "p.toml"
    base = {"mesh": "m.obj", "depth": ["d.png"], "mask": ["k.png"], "intrinsics": ["K.json"]}
    cases = [
        ({**base, "cleaning": {"median_tol": 0.02}}, "[calibrate.cleaning] has unknown keys: median_tol"),
        ({**base, "cleaning": 3}, "[calibrate] cleaning must be a table"),
        ({**base, "cleaning": {"erode_px": 1.5}}, "[calibrate.cleaning] erode_px must be a whole number"),
        ({**base, "depth": [1]}, "[calibrate] depth must be a path"),
    ]
    for table, message in cases:
        with pytest.raises(PdxError) as err:
            request_from_table(CalibrateRequest, table, tmp_path, tmp_path, file, "calibrate")
        assert str(file) in str(err.value) and message in str(err.value), str(err.value)
    with pytest.raises(PdxError, match=r"\[ingest\] rate must be a number"):
        request_from_table(IngestRequest, {"recordings": ["a"], "rate": "fast"}, tmp_path, tmp_path, file, "ingest")
    with pytest.raises(PdxError, match=r"\[ingest\] lacks 'recordings'"):
        request_from_table(IngestRequest, {}, tmp_path, tmp_path, file, "ingest")


def test_cli_values_become_the_request() -> None:
    flat = {
        "mesh": Path("m.obj"),
        "depth": [Path("a.png"), Path("b.png")],
        "mask": [Path("a_m.png"), Path("b_m.png")],
        "intrinsics": [Path("K.json")],
        "cleaning__median_tol_m": 0.03,
        "fit__seed": 7,
    }
    req = request_from_cli(CalibrateRequest, flat)
    assert req.depth == (Path("a.png"), Path("b.png")) and req.cleaning.median_tol_m == 0.03
    assert req.fit.seed == 7 and req.fit.coarse_points == 500 and req.config.method == "fit"
    ingest = request_from_cli(IngestRequest, {"recordings": [Path("r.mcap")], "object_topics": ["can=/can_pose"]})
    assert ingest.topics == {"can": "/can_pose"} and ingest.object_names == ["can"]
    with pytest.raises(PdxError, match="--object-topic 'can': expected NAME=VALUE"):
        request_from_cli(IngestRequest, {"recordings": [Path("r.mcap")], "object_topics": ["can"]})
    folders = request_from_cli(IngestRequest, {"recordings": [Path("r.mcap")], "pose_folders": ["cup=poses"]})
    assert folders.object_names == ["cup"]  # pose folders alone name the objects


def test_help_lists_the_declared_options() -> None:
    from typer.testing import CliRunner

    from pdx_cli.main import app

    def help_of(*args: str) -> str:  # wide, so that rich does not shorten long option names
        return CliRunner().invoke(app, [*args, "--help"], env={"COLUMNS": "200"}).output

    calibrate = help_of("calibrate")
    for flag in ("--median-tol", "--sor-std", "--cluster-eps-factor", "--seed", "--export-mesh", "--report"):
        assert flag in calibrate
    assert "--coarse-points" not in calibrate  # a file-only fit setting
    assert "--split-seed" in help_of("sim", "record")  # was reachable from pipeline files only


def test_config_file_and_flags(cli, tmp_path: Path) -> None:
    """--config gives what the command line does not; a flag given overrides the file."""
    cfg = tmp_path / "ingest.toml"
    cfg.write_text('rate = 15\nval_fraction = 0.0\n[object_topic]\ncan = "/object_pose"\n')
    out = tmp_path / "e.zarr"
    r = cli("ingest", str(SAMPLE / "demos" / "demo0.mcap"), "--config", str(cfg), "--rate", "20", "-o", str(out))
    assert r.exit_code == 0, r.output
    data = load_episodes(out)
    assert data.object_names == ["can"]
    assert abs(np.median(np.diff(data.timestamp)) - 1 / 20) < 1e-6
    cfg.write_text("rate = 'fast'\n")
    _one_line_error(
        cli("ingest", str(SAMPLE / "demos" / "demo0.mcap"), "--config", str(cfg), "-o", str(out), "--force"),
        "ingest.toml",
        "rate must be a number",
    )
