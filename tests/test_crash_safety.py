"""Real pdx processes killed with SIGKILL mid-write: the previous artifact is untouched, the next run
tidies the leftovers and says so, and a killed training resumes to the weights of an unbroken run."""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from pipelines.artifacts import CALIBRATED_OBJECT, file_digest, open_artifact, plan_output
from pipelines.learning.policy import load_policy

PDX = str(Path(sys.executable).with_name("pdx"))
SAMPLE_HAND = Path(__file__).resolve().parent.parent / "sample_data" / "hand" / "hand.urdf"


def _wait_for(condition, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    start = time.monotonic()
    while not condition():
        assert proc.poll() is None, f"pdx ended (status {proc.returncode}) before the point to kill it"
        assert time.monotonic() - start < timeout, "timed out waiting for the point to kill"
        time.sleep(0.005)


def _kill(proc: subprocess.Popen) -> None:
    assert proc.poll() is None, "pdx finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL


def _chunks(folder: Path) -> list[Path]:
    """Chunk files of a Zarr (format 3) folder: every file under a ``c/`` key folder."""
    return [p for p in folder.rglob("*") if p.is_file() and "c" in p.relative_to(folder).parts]


def test_a_killed_build_dataset_leaves_the_previous_artifact(chain_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "dataset.zarr"
    shutil.copytree(chain_data / "dataset.zarr", out)
    before = file_digest(out)
    args = [
        PDX,
        "build-dataset",
        str(chain_data / "episodes.zarr"),
        "--object",
        str(chain_data / "object.zarr"),
        "--hand",
        str(SAMPLE_HAND),
        "--tau",
        "0.2",
        "-o",
        str(out),
        "--force",
    ]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    temps = lambda: list(tmp_path.glob(".dataset.zarr.tmp-*"))  # noqa: E731
    _wait_for(lambda: any(_chunks(t) for t in temps()), proc)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 0.1))  # the build ends within a second of its first chunk
    _kill(proc)
    assert file_digest(out) == before and open_artifact(out).verify()
    left = temps()
    assert len(left) == 1, "the killed run leaves its temporary folder"
    rerun = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    assert f"removed {left[0].name}, the unfinished output of a run that was killed" in rerun.stderr
    assert not temps() and not list(tmp_path.glob(".dataset.zarr.old-*"))
    assert open_artifact(out).meta.params["tau_palm"] == 0.2 and open_artifact(out).verify()


def test_a_moved_aside_artifact_is_put_back(chain_data: Path, tmp_path: Path) -> None:
    """Killed between moving the old artifact aside and renaming the new one in (the --force window)."""
    out = tmp_path / "object.zarr"
    shutil.copytree(chain_data / "object.zarr", tmp_path / ".object.zarr.old-999999999-deadbeef")
    plan = plan_output(
        out,
        CALIBRATED_OBJECT,
        open_artifact(chain_data / "object.zarr").meta.params,
        open_artifact(chain_data / "object.zarr").meta.inputs,
    )
    assert file_digest(out) == file_digest(chain_data / "object.zarr") and plan.up_to_date
    assert not list(tmp_path.glob(".object.zarr.*"))


def test_a_killed_training_resumes_to_the_unbroken_weights(chain_stage1: Path, tmp_path: Path) -> None:
    common = [
        str(chain_stage1 / "dataset.zarr"),
        "--stage1",
        str(chain_stage1 / "stage1.zarr"),
        "--preset",
        "tiny",
        "--set",
        "optim.batch_size=16",
        "--epochs",
        "2",
        "--checkpoint-every",
        "1",
        "--device",
        "cpu",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    straight = subprocess.run(
        [PDX, "train", "stage2", *common, "-o", str(tmp_path / "a.zarr")],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert straight.returncode == 0, straight.stderr
    out = tmp_path / "b.zarr"
    ckpt = tmp_path / "b.zarr.ckpt"
    proc = subprocess.Popen(
        [PDX, "train", "stage2", *common, "-o", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env
    )
    _wait_for(ckpt.is_file, proc)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 0.3))
    _kill(proc)
    assert not out.exists()
    resumed = subprocess.run(
        [PDX, "train", "stage2", *common, "-o", str(out), "--resume"],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed from" in resumed.stderr
    a, b = load_policy(tmp_path / "a.zarr").state_dict(), load_policy(out).state_dict()
    for key, value in a.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            assert torch.allclose(value, b[key], rtol=1e-5, atol=1e-6), key
