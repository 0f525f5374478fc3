"""sample_data/ is exactly what its generator writes, and the README's main command runs on it."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from conftest import REPO, SAMPLE

from pipelines.artifacts import file_digest, open_artifact


def test_generator_reproduces_the_committed_files(tmp_path: Path) -> None:
    subprocess.run([sys.executable, str(REPO / "scripts" / "make_sample_data.py"), "--out", str(tmp_path)],
                   check=True, capture_output=True)
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    committed = sorted(p.relative_to(SAMPLE) for p in SAMPLE.rglob("*") if p.is_file())
    assert written == committed
    for rel in written:
        if rel.name == "rgb.png":   # display only: a pixel on a shared triangle edge may shade from either face
            ours, theirs = (cv2.imread(str(root / rel)).astype(int) for root in (tmp_path, SAMPLE))
            assert ours.shape == theirs.shape and (np.abs(ours - theirs).max(-1) > 0).sum() <= 10, rel
            continue
        assert file_digest(tmp_path / rel) == file_digest(SAMPLE / rel), rel


def _readme_main_command() -> str:
    """The README's first code block: set-up && the pdx command that runs the chain."""
    block = re.search(r"```\n(.*?)\n```", (REPO / "README.md").read_text(), re.S)
    assert block is not None
    command = block.group(1).strip()
    assert command.startswith("bash scripts/setup.sh && ")
    return command.split("&& ", 1)[1]


def test_readme_main_command_end_to_end(tmp_path: Path) -> None:
    args = shlex.split(_readme_main_command())
    assert args[0] == ".venv/bin/pdx"
    out_at = args.index("--out") + 1
    args[out_at] = str(tmp_path / "runs")
    pdx = Path(sys.executable).with_name("pdx")
    # the timeout guards against a hang; it is not a speed target (about 5 min here, benchmarks/ time the steps)
    result = subprocess.run([str(pdx), *args[1:]], cwd=REPO, capture_output=True, text=True, timeout=1200)
    assert result.returncode == 0, result.stderr
    assert "kind       calibrated-object" in result.stdout
    assert "kind       episodes" in result.stdout
    assert "kind       dataset" in result.stdout
    assert "kind       stage1-model" in result.stdout
    assert "kind       policy" in result.stdout and "kind       evaluation" in result.stdout
    assert result.stderr.strip().endswith("eval_report/report.md")
    assert (tmp_path / "runs" / "eval_report" / "report.md").is_file()
    assert (tmp_path / "runs" / "viz" / "episode1_proximity.png").is_file()
    art = open_artifact(tmp_path / "runs" / "object.zarr")
    assert art.verify()
    # Paths in the lineage are as given (relative), never absolute machine paths.
    assert all(not Path(i.path).is_absolute() for i in art.meta.inputs)
