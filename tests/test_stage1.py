"""Stage-1 training on the sample dataset: losses fall, save/load and resume are exact, bad inputs."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_cli_calibrate import _one_line_error

from pipelines.artifacts import open_artifact
from pipelines.learning.config import flatten
from pipelines.learning.data import WindowDataset
from pipelines.learning.model_io import load_stage1
from pipelines.learning.shared_pretraining import SharedVaePhase, vae_phase_key
from pipelines.learning.stage1 import Stage1Config, negative_margin, stage1_preset
from pipelines.learning.tracking import Tracking
from pipelines.learning.train_stage1 import train_stage1


def _tiny(epochs: int = 8, vae_epochs: int = 3, max_steps: int = 0) -> object:
    cfg = stage1_preset("tiny")
    return dataclasses.replace(
        cfg,
        vae=dataclasses.replace(cfg.vae, epochs=vae_epochs),
        optim=dataclasses.replace(cfg.optim, epochs=epochs, max_steps=max_steps),
    )


@pytest.fixture(scope="module")
def trained(chain_data: Path, tmp_path_factory) -> tuple[Path, list[dict[str, float]]]:
    out = tmp_path_factory.mktemp("s1") / "stage1.zarr"
    outcome = train_stage1(chain_data / "dataset.zarr", out, _tiny(epochs=20, vae_epochs=14), "cpu", checkpoint_every=1)
    return out, outcome.metrics


def test_losses_fall_and_latent_does_not_collapse(trained) -> None:
    _, metrics = trained
    vae = [m for m in metrics if m["phase"] == 0]
    joint = [m for m in metrics if m["phase"] == 1]
    assert vae[-1]["val_vae"] < 0.8 * vae[0]["val_vae"]
    for key in ("val_inverse", "val_traj"):
        assert joint[-1][key] < joint[0][key], key
    # the FDM starts as "no change" (residual output at zero), so its loss does not fall from a high
    # start; its inference path is checked against the spread of the latents instead (below)
    assert joint[-1]["val_phase_acc"] > 0.9
    assert min(m["val_z_std"] for m in joint) > 0.05


def test_fdm_beats_nothing_changes_on_the_inference_path(trained, chain_data: Path) -> None:
    """``predict`` (Algorithm 1's path) against "z_{t+1} = z_t", both scored against the online encoder's
    next latent; and its fixed noise draws are no special input (a loss term that used them once taught
    the FDM to recognise them and answer far from the truth)."""
    path, _ = trained
    model = load_stage1(path)
    data = WindowDataset(chain_data / "dataset.zarr", "val", 3, 2)
    batch = torch.utils.data.default_collate([data[i] for i in range(0, len(data), 4)])
    ok = batch["valid"][:, 0] & batch["valid"][:, 1]
    with torch.no_grad():
        z0 = model.encode(batch["point_cloud"][ok, 0], batch["state"][ok, 0])
        z1 = model.encode(batch["point_cloud"][ok, 1], batch["state"][ok, 1])
        actions = model.normalizer.normalize("action", batch["action"][ok, :2])
        one = torch.ones(len(z0), dtype=torch.long)
        pred = model.fdm.predict(z0, actions, one)
        last = torch.full_like(one, model.fdm.steps - 1)
        fresh = model.fdm(torch.randn(z0.shape, generator=torch.Generator().manual_seed(7)), last, z0, actions, one)
    fdm, copy = ((pred - z1) ** 2).sum(-1).mean(), ((z0 - z1) ** 2).sum(-1).mean()
    assert fdm < copy
    assert fdm < 2 * ((fresh - z1) ** 2).sum(-1).mean()
    again = model.fdm.predict(z0[:3], actions[:3], one[:3])
    assert torch.allclose(again, pred[:3], atol=1e-5)  # deterministic, batch-independent


def test_vae_reconstructs_far_below_the_data_variance(trained, chain_data: Path) -> None:
    path, _ = trained
    model = load_stage1(path)
    art = open_artifact(chain_data / "dataset.zarr")
    prox = art.array("data/prox")[...]
    prox = torch.as_tensor(prox[np.isfinite(prox).all(axis=1)])
    with torch.no_grad():
        recon, _, _ = model.vae(prox)
    mse = ((recon - prox) ** 2).sum(1).mean().item()
    variance = ((prox - prox.mean(0)) ** 2).sum(1).mean().item()
    assert mse < 0.25 * variance


def test_artifact_round_trip_is_bit_identical(trained, chain_data: Path) -> None:
    path, metrics = trained
    art = open_artifact(path)
    assert art.meta.kind == "stage1-model" and art.meta.inputs[0].kind == "dataset"
    assert art.array("metrics/val_traj").shape == (len(metrics),)
    assert (path.parent / "stage1.zarr.metrics.csv").read_text().startswith("epoch,")
    a, b = load_stage1(path), load_stage1(path)
    state = torch.load(path.parent / "stage1.zarr.ckpt", weights_only=False)["model"]
    data = WindowDataset(chain_data / "dataset.zarr", "val", 3, 2)
    batch = torch.utils.data.default_collate([data[i] for i in range(8)])
    za = a.encode(batch["point_cloud"][:, 0], batch["state"][:, 0])
    assert torch.equal(za, b.encode(batch["point_cloud"][:, 0], batch["state"][:, 0]))
    for name, value in a.state_dict().items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, state[name]), name


def test_resume_is_bit_identical(chain_data: Path, tmp_path: Path) -> None:
    ds = chain_data / "dataset.zarr"
    # stopped in the joint stage (after the VAE epoch and one joint epoch), resumed to the end
    straight = train_stage1(ds, tmp_path / "a.zarr", _tiny(epochs=3, vae_epochs=1), "cpu", checkpoint_every=1)
    steps_per_epoch = int(straight.metrics[0]["step"])
    train_stage1(
        ds, tmp_path / "b.zarr", _tiny(epochs=3, vae_epochs=1, max_steps=2 * steps_per_epoch), "cpu", checkpoint_every=1
    )
    resumed = train_stage1(
        ds, tmp_path / "b.zarr", _tiny(epochs=3, vae_epochs=1), "cpu", resume=True, force=True, checkpoint_every=1
    )
    assert [m.get("val_forward") for m in resumed.metrics] == [m.get("val_forward") for m in straight.metrics]
    a, b = load_stage1(tmp_path / "a.zarr").state_dict(), load_stage1(tmp_path / "b.zarr").state_dict()
    for name in a:
        if isinstance(a[name], torch.Tensor):
            assert torch.equal(a[name], b[name]), name


def test_train_cli_and_bad_inputs(cli, chain_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.zarr"
    r = cli(
        "train",
        "stage1",
        str(chain_data / "dataset.zarr"),
        "--preset",
        "tiny",
        "--epochs",
        "4",
        "--set",
        "vae.epochs=2",
        "-o",
        str(out),
        "--device",
        "cpu",
    )
    assert r.exit_code == 0, r.output
    assert "samples/s" in r.stderr and out.is_dir()
    _one_line_error(
        cli("train", "stage1", str(chain_data / "episodes.zarr"), "--preset", "tiny", "-o", str(tmp_path / "x.zarr")),
        "expected a 'dataset' artifact, found 'episodes'",
    )
    _one_line_error(
        cli(
            "train",
            "stage1",
            str(chain_data / "dataset.zarr"),
            "--set",
            "fdm.hiden=4",
            "-o",
            str(tmp_path / "x.zarr"),
        ),
        "did you mean 'fdm.hidden'",
    )
    _one_line_error(
        cli("train", "stage1", str(chain_data / "dataset.zarr"), "--preset", "huge", "-o", str(tmp_path / "x.zarr")),
        "--preset",
    )
    _one_line_error(
        cli(
            "train",
            "stage1",
            str(chain_data / "dataset.zarr"),
            "--preset",
            "tiny",
            "--resume",
            "-o",
            str(tmp_path / "new.zarr"),
        ),
        "no checkpoint",
    )
    _one_line_error(
        cli(
            "train",
            "stage1",
            str(chain_data / "dataset.zarr"),
            "--preset",
            "tiny",
            "--set",
            "optim.lr=1e30",
            "--set",
            "vae.epochs=1",
            "--epochs",
            "3",
            "-o",
            str(tmp_path / "n.zarr"),
        ),
        "loss is",
        "at step",
    )
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "n.zarr").exists()
    base = ("train", "stage1", str(chain_data / "dataset.zarr"), "--preset", "tiny", "-o", str(tmp_path / "x.zarr"))
    _one_line_error(cli(*base, "--log-every", "0", "--tensorboard", str(tmp_path / "tb")), "--log-every")
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "wandb", None)  # the extra not installed
        _one_line_error(cli(*base, "--wandb", "proj"), "--wandb", "pip install 'pdx[wandb]'")
    assert not (tmp_path / "x.zarr").exists()


def test_torchrun_two_cpu_processes(chain_data: Path, tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    out = tmp_path / "ddp.zarr"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "-m",
            "pdx_cli",
            "train",
            "stage1",
            str(chain_data / "dataset.zarr"),
            "--preset",
            "tiny",
            "--epochs",
            "3",
            "--set",
            "vae.epochs=1",
            "--device",
            "cpu",
            "-o",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.count("trained 3 epochs") == 1  # rank 0 alone reports and writes
    art = open_artifact(out)
    assert art.meta.kind == "stage1-model" and art.array("metrics/epoch").shape == (3,)
    model = load_stage1(out)
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_resume_into_other_dimensions_is_one_line(cli, chain_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.zarr"
    base = (
        "train",
        "stage1",
        str(chain_data / "dataset.zarr"),
        "--preset",
        "tiny",
        "--epochs",
        "2",
        "--set",
        "vae.epochs=1",
        "--device",
        "cpu",
        "-o",
        str(out),
    )
    assert cli(*base).exit_code == 0
    state = torch.load(tmp_path / "s.zarr.ckpt", weights_only=False)
    state["model"]["vae.encoder.0.weight"] = torch.zeros(32, 99)  # as if trained on K = 99 regions
    torch.save(state, tmp_path / "s.zarr.ckpt")
    _one_line_error(cli(*base, "--resume", "--force"), "--resume", "does not fit this dataset's dimensions")
    calls = []
    from pipelines.learning.train_stage1 import train_stage1 as train

    train(
        chain_data / "dataset.zarr",
        tmp_path / "p.zarr",
        _tiny(epochs=2, vae_epochs=1),
        "cpu",
        step_progress=lambda *a: calls.append(a),
    )
    assert calls and calls[-1][2] == calls[-1][3] and "forward" in calls[-1][4]


def test_tiny_model_overfits_a_small_batch_and_logs_its_scalars(chain_data: Path, tmp_path: Path, monkeypatch) -> None:
    from pipelines.learning.stage1 import Stage1Model, joint_step_loss
    from pipelines.learning.training import fit_dataset_normalizer

    torch.manual_seed(0)
    data = WindowDataset(chain_data / "dataset.zarr", "train", 3, 2)
    art = open_artifact(chain_data / "dataset.zarr")
    cfg = dataclasses.replace(stage1_preset("tiny"), action_dropout=0.0, negative_sampling=0.0)
    model = Stage1Model(
        cfg,
        torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64)),
        art.array("data/state").shape[1],
        art.array("data/action").shape[1],
        art.array("data/prox").shape[1],
        fit_dataset_normalizer(data.store, data.train_frames()),
    )
    batch = torch.utils.data.default_collate([data[i] for i in range(60, 68)])
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    g = torch.Generator().manual_seed(0)
    masked = {**batch, "valid": torch.zeros_like(batch["valid"])}  # invalid or padded frames add nothing
    _, nothing = joint_step_loss(model, masked, g)
    assert nothing["forward"] == nothing["inverse"] == nothing["traj"] == 0.0
    first = None
    for _ in range(150):
        loss, parts = joint_step_loss(model, batch, g)
        first = first or parts
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert parts["traj"] < 0.05 * first["traj"] and parts["phase_acc"] == 1.0
    assert parts["inverse"] < 0.2 * first["inverse"]
    # the scalars: every 3 optimiser steps (train_step/*) and per epoch, to TensorBoard and wandb (offline)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.setenv("WANDB_SILENT", "true")
    tb = tmp_path / "tb"
    out = train_stage1(
        chain_data / "dataset.zarr",
        tmp_path / "t.zarr",
        _tiny(epochs=2, vae_epochs=1),
        "cpu",
        tracking=Tracking(tensorboard=tb, wandb="pdx-test", every=3),
    )
    events = EventAccumulator(str(tb))
    events.Reload()
    vae_end, steps = (int(r["step"]) for r in out.metrics)  # one VAE epoch, then one joint epoch
    # a point every 3 steps, each part's from the steps that had it (the VAE's last ones may end in a joint point)
    assert [e.step for e in events.Scalars("train_step/vae")] == list(range(3, vae_end + 3, 3))
    assert [e.step for e in events.Scalars("train_step/forward")] == [s for s in range(3, steps + 1, 3) if s > vae_end]
    assert [e.step for e in events.Scalars("val/forward")] == [steps]
    assert events.Scalars("train/forward")[-1].value == pytest.approx(out.metrics[-1]["train_forward"], rel=1e-5)
    runs = list((tmp_path / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 1 and runs[0].stat().st_size > 0


def test_a_shared_vae_pretraining_gives_the_weights_of_a_training_alone(chain_data: Path, tmp_path: Path) -> None:
    """Two rows that differ only in their joint stage (the w/o FDM ablation): the second takes the first's
    VAE epochs from .pdx-shared/ and ends bit-identical to the same row trained in a folder of its own."""
    ds = chain_data / "dataset.zarr"
    no_fdm = _tiny(epochs=3, vae_epochs=2)
    no_fdm = dataclasses.replace(no_fdm, loss=dataclasses.replace(no_fdm.loss, forward=0.0))
    said: list[str] = []
    train_stage1(ds, tmp_path / "rows" / "full.zarr", _tiny(epochs=3, vae_epochs=2), "cpu", checkpoint_every=0)
    assert len(list((tmp_path / "rows" / ".pdx-shared").glob("stage1-vae-*.pt"))) == 1
    shared = train_stage1(
        ds, tmp_path / "rows" / "no_fdm.zarr", no_fdm, "cpu", checkpoint_every=0, progress=said.append
    )
    assert any(
        "VAE pre-training shared with an earlier training" in line and "2 epochs skipped" in line for line in said
    )
    alone = train_stage1(ds, tmp_path / "alone" / "no_fdm.zarr", no_fdm, "cpu", checkpoint_every=0)
    assert [m.get("val_inverse") for m in shared.metrics] == [m.get("val_inverse") for m in alone.metrics]
    a = load_stage1(tmp_path / "rows" / "no_fdm.zarr").state_dict()
    b = load_stage1(tmp_path / "alone" / "no_fdm.zarr").state_dict()
    for name in a:
        if isinstance(a[name], torch.Tensor):
            assert torch.equal(a[name], b[name]), name
    # what the VAE epochs read enters the key; what only the joint stage reads does not
    flat = flatten(_tiny(epochs=4, vae_epochs=2))
    key = vae_phase_key("sha256:d", flat, 2, 10)
    assert key == vae_phase_key("sha256:d", {**flat, "loss.inverse": 0.0, "optim.epochs": 9}, 2, 10)
    for other in ({**flat, "vae.lambda_kl": 0.5}, {**flat, "optim.seed": 1}, {**flat, "encoder.latent": 16}):
        assert vae_phase_key("sha256:d", other, 2, 10) != key
    assert vae_phase_key("sha256:d", flat, 3, 10) != key and vae_phase_key("sha256:e", flat, 2, 10) != key


def test_a_training_waits_for_the_vae_pretraining_another_one_is_running(tmp_path: Path) -> None:
    holder = (
        "import sys, time; from pathlib import Path; from pipelines.learning.shared_pretraining import SharedVaePhase\n"
        "s = SharedVaePhase(Path(sys.argv[1]), 'k'); assert s.acquire(print) is None; print('held', flush=True)\n"
        "time.sleep(1.5); s.save({'epoch': 7})\n"
    )
    first = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert first.stdout.readline().strip() == "held"
    said: list[str] = []
    state = SharedVaePhase(tmp_path, "k").acquire(said.append)
    assert first.wait(timeout=60) == 0
    assert state == {"epoch": 7} and said[0].startswith("waiting for another training's VAE pre-training")


def test_the_hinge_margin_is_the_batch_median_one_step_latent_change() -> None:
    step = torch.tensor([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [5.0, 5.0]])  # mean squares 0.01, 0.04, 0.09, 25
    valid = torch.tensor([True, True, True, False])  # the last pair spans an invalid frame
    cfg = Stage1Config()
    assert negative_margin(cfg, step, valid).item() == pytest.approx(0.04)
    double = dataclasses.replace(cfg, negative_margin_steps=2.0)
    assert negative_margin(double, step, valid).item() == pytest.approx(0.08)
    fixed = dataclasses.replace(cfg, negative_margin_steps=0.0)
    assert negative_margin(fixed, step, valid).item() == pytest.approx(cfg.negative_margin)
