"""sample_data/ is what its generator writes (values within tolerance); the README's main command runs."""

from __future__ import annotations

import copy
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from conftest import REPO, SAMPLE, ChainRun
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from pipelines.artifacts import file_digest, open_artifact

_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")
# Floating-point results differ in the last bits between CPUs (AVX-512 Intel vs AMD EPYC), so a
# regenerated file is compared by its decoded values, never by its bytes.
REL_TOL, ABS_TOL = 1e-9, 1e-12


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= ABS_TOL + REL_TOL * max(abs(a), abs(b))


def _same_text(a: str, b: str) -> str | None:
    """None when the texts agree but for numbers within tolerance, else where they first differ."""
    words_a, words_b = _NUMBER.split(a), _NUMBER.split(b)
    nums_a, nums_b = _NUMBER.findall(a), _NUMBER.findall(b)
    if words_a != words_b or len(nums_a) != len(nums_b):
        return "text differs"
    bad = [(x, y) for x, y in zip(nums_a, nums_b, strict=True) if not _close(float(x), float(y))]
    return f"numbers differ: {bad[:3]}" if bad else None


def _decoded(value: object) -> object:
    """A ROS 2 message as nested lists and dicts of plain values."""
    if isinstance(value, list | tuple):
        return [_decoded(v) for v in value]
    if hasattr(value, "__slots__") or hasattr(value, "__dict__"):
        names = getattr(value, "__slots__", None) or list(vars(value))
        return {n: _decoded(getattr(value, n)) for n in names}
    return value


def _same_values(a: object, b: object) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_values(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_values(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, int | float) and isinstance(b, int | float) and _close(float(a), float(b))
    return a == b


def _mcap_messages(path: Path) -> list[tuple]:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(ch.topic, sc.name, m.log_time, _decoded(msg)) for sc, ch, m, msg in reader.iter_decoded_messages()]


def _difference(ours: Path, theirs: Path) -> str | None:
    """None when two generated files hold the same content within tolerance, else what differs."""
    if file_digest(ours) == file_digest(theirs):
        return None
    if ours.suffix == ".png":
        # depth, mask, rgb: a ray on a shared triangle edge may hit either face, so allow a few pixels
        a, b = (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (ours, theirs))
        if a.shape != b.shape or a.dtype != b.dtype:
            return "image shape or type differs"
        diff = np.abs(a.astype(np.int64) - b.astype(np.int64)).reshape(a.shape[0], a.shape[1], -1).max(-1)
        return None if (diff > 0).sum() <= 10 else f"{int((diff > 0).sum())} pixels differ"
    if ours.suffix == ".mcap":
        ma, mb = _mcap_messages(ours), _mcap_messages(theirs)
        if len(ma) != len(mb):
            return f"{len(ma)} vs {len(mb)} messages"
        bad = [i for i, (x, y) in enumerate(zip(ma, mb, strict=True)) if x[:3] != y[:3] or not _same_values(x[3], y[3])]
        return f"messages {bad[:5]} differ" if bad else None
    return _same_text(ours.read_text(), theirs.read_text())


def test_generator_reproduces_the_committed_files(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, str(REPO / "scripts" / "make_sample_data.py"), "--out", str(tmp_path)],
        check=True,
        capture_output=True,
    )
    written = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    committed = sorted(p.relative_to(SAMPLE) for p in SAMPLE.rglob("*") if p.is_file())
    assert written == committed
    differences = {str(rel): d for rel in written if (d := _difference(tmp_path / rel, SAMPLE / rel))}
    assert not differences


def test_the_comparison_sees_a_changed_value(tmp_path: Path) -> None:
    assert _same_text("v 0.1000000000001 2", "v 0.1 2") is None
    assert _same_text("v 0.1001 2", "v 0.1 2") is not None
    assert _same_text("v 0.1 2", "f 0.1 2") is not None
    src = SAMPLE / "demos" / "demo0.mcap"
    assert _difference(src, src) is None
    messages = _mcap_messages(src)
    changed = copy.deepcopy(messages[5][3])
    assert not _same_values(messages[5][3], _nudge(changed))


def _nudge(value: object) -> object:
    """The first float in a decoded message moved by 1e-6."""
    stack = [value]
    while stack:
        v = stack.pop()
        items = v.items() if isinstance(v, dict) else enumerate(v) if isinstance(v, list) else ()
        for k, x in items:
            if isinstance(x, float):
                v[k] = x + 1e-6
                return value
            stack.append(x)
    raise AssertionError("no float in the message")


def test_readme_main_command_end_to_end(readme_chain: ChainRun) -> None:
    out, result = readme_chain.out, readme_chain.result
    assert result.returncode == 0, result.stderr
    assert "kind       calibrated-object" in result.stdout
    assert "kind       episodes" in result.stdout
    assert "kind       dataset" in result.stdout
    assert "kind       stage1-model" in result.stdout
    assert "kind       policy" in result.stdout and "kind       evaluation" in result.stdout
    assert result.stderr.strip().endswith("eval_report/report.md")
    assert (out / "eval_report" / "report.md").is_file()
    assert (out / "viz" / "episode1_proximity.png").is_file()
    art = open_artifact(out / "object.zarr")
    assert art.verify()
    # Paths in the lineage are as given (relative), never absolute machine paths.
    assert all(not Path(i.path).is_absolute() for i in art.meta.inputs)
