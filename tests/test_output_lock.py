"""Two writers on one output: while a pdx command writes an output, a second one aimed at the same path refuses
at once with one line naming the first; a lock left by a dead process is taken over and said so."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.artifacts import open_artifact
from pipelines.output_lock import claim_output, lock_path, release_output, writing

PDX = str(Path(sys.executable).with_name("pdx"))
HAND = Path(__file__).resolve().parent.parent / "sample_data" / "hand" / "hand.urdf"


def _build(chain: Path, out: Path, sigma: float, hand_points: int = 512) -> list[str]:
    """A build of the chain's episodes; many hand points make it last (8192: about 5 s after start-up on
    2 cores), so that a second command started with it meets it writing."""
    episodes, obj = str(chain / "episodes.zarr"), str(chain / "object.zarr")
    args = [PDX, "build-dataset", episodes, "--object", obj, "--hand", str(HAND), "--sigma", str(sigma)]
    return [*args, "--hand-points", str(hand_points), "-o", str(out)]


def _refusal(stderr: str, holder_pid: int, out: Path, holder: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pdx: error: "), stderr
    assert str(out) in lines[0] and "another pdx command is writing this output" in lines[0], lines[0]
    assert f"pid {holder_pid} on host " in lines[0] and f"pdx {holder} " in lines[0], lines[0]


def test_two_builds_started_at_once_one_writes_the_other_refuses(chain_data: Path, tmp_path: Path) -> None:
    """What a Slurm array with a wrong index does: both start together; exactly one writes, the other
    names it and leaves the output alone."""
    out = tmp_path / "dataset.zarr"
    procs = {
        sigma: subprocess.Popen(
            _build(chain_data, out, sigma, 8192), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        for sigma in (0.01, 0.02)
    }
    errs = {sigma: p.communicate(timeout=600)[1] for sigma, p in procs.items()}
    codes = {sigma: p.returncode for sigma, p in procs.items()}
    assert sorted(codes.values()) == [0, 2], errs
    won = next(s for s, c in codes.items() if c == 0)
    lost = next(s for s in codes if s != won)
    _refusal(errs[lost], procs[won].pid, out, "build-dataset")
    assert open_artifact(out).meta.params["sigma_m"] == won and open_artifact(out).verify()
    assert not lock_path(out).exists()


def test_a_build_aimed_at_a_training_in_progress_refuses_at_once(chain_data: Path, tmp_path: Path) -> None:
    """A training holds its output from before its first step until its artifact is written: a build aimed at
    the same path while it trains refuses within its start-up, and the training ends with its artifact whole."""
    out = tmp_path / "model.zarr"
    # 20 epochs (about 10 s after the lock is taken): several times a build's start-up, so the build meets the
    # training still running however fast the training starts (4 epochs stopped sufficing once start-up sped up)
    train = [PDX, "train", "stage1", str(chain_data / "dataset.zarr"), "--preset", "tiny", "--epochs", "20"]
    first = subprocess.Popen([*train, "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    start = time.monotonic()
    while not lock_path(out).exists():
        assert first.poll() is None, "the training ended before its lock was seen"
        assert time.monotonic() - start < 300
        time.sleep(0.005)
    second = subprocess.run(_build(chain_data, out, 0.01), capture_output=True, text=True, timeout=600)
    assert first.poll() is None, "the training ended before the build was refused: the test proves nothing"
    assert second.returncode == 2
    _refusal(second.stderr, first.pid, out, "train")
    assert first.wait(timeout=600) == 0
    assert open_artifact(out).meta.kind == "stage1-model" and open_artifact(out).verify()
    assert not lock_path(out).exists()


def test_a_dead_writers_lock_is_taken_over_and_said(chain_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "dataset.zarr"
    lock_path(out).write_text("pid 999999 on host elsewhere, since 2026-12-19T00:00:00+00:00: pdx build-dataset\n")
    done = subprocess.run(_build(chain_data, out, 0.01), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "took over the lock of a pdx command that no longer runs (pid 999999 on host elsewhere" in done.stderr
    assert not lock_path(out).exists() and open_artifact(out).verify()


def test_claims_in_one_process_nest_and_other_processes_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "out.zarr"
    assert claim_output(out) and not claim_output(out)  # the second claim of the same process is no new lock
    with writing(out):  # replace_atomic inside a claimed output keeps the claim
        pass
    assert lock_path(out).exists()
    probe = "from pipelines.output_lock import claim_output; import sys; claim_output(sys.argv[1])"
    other = subprocess.run([sys.executable, "-c", probe, str(out)], capture_output=True, text=True, timeout=60)
    assert other.returncode != 0 and "another pdx command is writing this output" in other.stderr
    release_output(out)
    assert not lock_path(out).exists()
    other = subprocess.run([sys.executable, "-c", probe, str(out)], capture_output=True, text=True, timeout=60)
    assert other.returncode == 0, other.stderr


def test_torchrun_ranks_other_than_zero_do_not_claim(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Only rank 0 writes, so only rank 0 claims: the other ranks of one training are no second writer."""
    monkeypatch.setenv("RANK", "1")
    assert not claim_output(tmp_path / "out.zarr") and not lock_path(tmp_path / "out.zarr").exists()
