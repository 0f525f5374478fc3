"""Stage 2: causal proximity mask, gate schedules, EMA, DDIM, variants, round trips, inference API, bad inputs."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from test_cli_calibrate import _one_line_error

from pipelines.artifacts import open_artifact
from pipelines.errors import PdxError
from pipelines.evaluation.controller import DreamController
from pipelines.learning.cloud_features import (
    cloud_geometry,
    geometry_dim,
    held_geometry,
    part_moments,
    part_touches_hand,
)
from pipelines.learning.data import FrameStore
from pipelines.learning.diffusion import NoiseSchedule
from pipelines.learning.ema import EMA, ema_decay
from pipelines.learning.latents import frame_latents
from pipelines.learning.model_io import load_policy, load_stage1
from pipelines.learning.models.transformer_denoiser import TransformerDenoiser, memory_mask
from pipelines.learning.models.unet_denoiser import Conv1d, UnetDenoiser, im2col_pays
from pipelines.learning.policy import PolicyRunner
from pipelines.learning.stage2 import VARIANTS, GateConfig, gate_entropy_loss, gate_schedule, stage2_preset
from pipelines.learning.train_stage2 import train_stage2, window_conditions


def _tiny(variant: str = "proxidex", epochs: int = 1, max_steps: int = 0, **gate) -> object:
    cfg = stage2_preset("tiny")
    return dataclasses.replace(
        cfg,
        policy=dataclasses.replace(cfg.policy, variant=variant),
        gate=dataclasses.replace(cfg.gate, **gate),
        optim=dataclasses.replace(cfg.optim, epochs=epochs, max_steps=max_steps, batch_size=16),
    )


# ---------------------------------------------------------------------------- mask and backbones


def test_memory_mask_layout() -> None:
    m = memory_mask(6, 3, proximity=True, causal=True)
    assert m.shape == (6, 6) and m[:, :3].all()  # observation tokens: always visible
    assert m[:, 3:].tolist() == [[True, False, False], [True, True, False]] + [[True, True, True]] * 4
    assert memory_mask(6, 3, proximity=True, causal=False).all()
    assert memory_mask(6, 3, proximity=False, causal=True).shape == (6, 3)


@pytest.mark.parametrize("causal", [True, False])
def test_later_proximity_token_cannot_change_earlier_actions(causal: bool) -> None:
    torch.manual_seed(0)
    T, To, A = 8, 4, 5
    net = TransformerDenoiser(A, 6, 3, T, To, layers=2, heads=2, dim=16, dropout=0.0, causal=causal).eval()
    assert isinstance(net.memory_allowed, torch.Tensor) and "memory_allowed" in dict(net.named_buffers())
    z_obs, z_prox, x = torch.randn(1, To, 6), torch.randn(1, To, 3), torch.randn(1, T, A)
    k = torch.tensor([40])
    base, _ = net(x, k, net.prepare(z_obs, z_prox))
    changed = z_prox.clone()
    changed[:, 2] += 5.0  # the proximity token of frame 2
    moved, _ = net(x, k, net.prepare(z_obs, changed))
    delta = (moved - base).abs().amax(dim=-1)[0]
    if causal:
        assert torch.all(delta[:2] == 0) and torch.all(delta[2:] > 1e-4)
    else:
        assert torch.all(delta > 1e-4)  # the standard transformer sees everything


@pytest.mark.parametrize("causal", [True, False])
def test_the_causal_mask_changes_an_executed_action(causal: bool) -> None:
    """With proximity tokens along the action horizon (token j = frame j, j < T), the executed steps
    s = T_o - 1 .. T_o + T_a - 2 see different proximity tokens, so the mask acts on what runs: a
    predicted token of frame T_o + 1 leaves the first executed action (step T_o - 1) unchanged under
    the mask and changes it without."""
    torch.manual_seed(0)
    T, To, A = 16, 4, 5
    net = TransformerDenoiser(
        A, 6, 3, T, To, layers=2, heads=2, dim=16, dropout=0.0, causal=causal, prox_tokens=T
    ).eval()
    z_obs, z_prox, x = torch.randn(1, To, 6), torch.randn(1, T, 3), torch.randn(1, T, A)
    k = torch.tensor([40])
    base, _ = net(x, k, net.prepare(z_obs, z_prox))
    changed = z_prox.clone()
    changed[:, To + 1] += 5.0
    moved, _ = net(x, k, net.prepare(z_obs, changed))
    delta = (moved - base).abs().amax(dim=-1)[0]
    executed_first, executed_later = delta[To - 1], delta[To + 1 : To + 7]
    if causal:
        assert executed_first == 0 and torch.all(executed_later > 1e-4)
    else:
        assert executed_first > 1e-4


def test_attention_weights_respect_the_mask_and_sum_to_one() -> None:
    net = TransformerDenoiser(5, 6, 3, 8, 4, layers=2, heads=2, dim=16, dropout=0.0, causal=True).eval()
    _, w = net(
        torch.randn(2, 8, 5),
        torch.tensor([3, 50]),
        net.prepare(torch.randn(2, 4, 6), torch.randn(2, 4, 3)),
        want_weights=True,
    )
    assert w.shape == (2, 8, 8) and torch.allclose(w.sum(-1), torch.ones(2, 8))
    assert torch.all(w[:, 0, 5:] == 0) and torch.all(w[:, 1, 6:] == 0)


def test_unet_shapes_and_conditioning() -> None:
    net = UnetDenoiser(5, 6, 3, 4, 16, base=16, groups=4).eval()
    x, k = torch.randn(2, 16, 5), torch.tensor([1, 70])
    a, none = net(x, k, net.prepare(torch.randn(2, 4, 6), torch.randn(2, 16, 3)))
    b, _ = net(x, k, net.prepare(torch.randn(2, 4, 6), torch.randn(2, 16, 3)))
    assert a.shape == (2, 16, 5) and none is None and not torch.allclose(a, b)


@pytest.mark.parametrize(
    ("channels", "length", "kernel", "stride", "padding"),
    [(8, 1, 5, 1, 2), (8, 2, 5, 1, 2), (8, 16, 5, 1, 2), (128, 4, 5, 1, 2), (128, 4, 3, 2, 1), (8, 2, 1, 1, 0)],
)
def test_conv1d_equals_torchs_on_either_path(channels, length, kernel, stride, padding) -> None:
    """The U-Net's Conv1d (one matrix product of the unfolded input where that pays, else torch's) gives
    nn.Conv1d's output and gradients: at 1-2 steps and from 128 channels by im2col, otherwise by torch."""
    out_len = (length + 2 * padding - kernel) // stride + 1
    assert im2col_pays(channels, out_len) == (length != 16)  # every case but one takes the im2col path
    torch.manual_seed(0)
    ref = torch.nn.Conv1d(channels, 6, kernel, stride, padding)
    conv = Conv1d(channels, 6, kernel, stride, padding)
    conv.load_state_dict(ref.state_dict())
    x = torch.randn(3, channels, length, requires_grad=True)
    out, expected = conv(x), ref(x)
    assert out.shape == expected.shape and torch.allclose(out, expected, atol=1e-5)
    w = torch.randn(expected.shape)
    got = torch.autograd.grad((out * w).sum(), [x, conv.weight, conv.bias])
    want = torch.autograd.grad((expected * w).sum(), [x, ref.weight, ref.bias])
    for g, r in zip(got, want, strict=True):
        assert torch.allclose(g, r, atol=1e-4)


# ---------------------------------------------------------------------------- schedules, EMA, diffusion


def test_gate_schedule_values_at_chosen_steps() -> None:
    g = GateConfig()  # the seed's 2,000 / 50,000 / 20,000
    assert gate_schedule(0, g) == (0.0, 2.0, True)
    assert gate_schedule(1999, g) == (0.0, 2.0, True)
    assert gate_schedule(2000, g) == (0.0, 2.0, False)
    alpha, tau, warm = gate_schedule(12000, g)
    assert not warm and alpha == pytest.approx(0.5) and tau == pytest.approx(2.0 - 1.3 * 0.2)
    assert gate_schedule(22000, g)[0] == 1.0 and gate_schedule(22000, g)[1] == pytest.approx(1.48)
    assert gate_schedule(52000, g)[1] == pytest.approx(0.7) and gate_schedule(10**6, g)[:2] == (1.0, pytest.approx(0.7))
    half = gate_entropy_loss(torch.tensor([0.5]), 1e-6)
    assert half.item() == pytest.approx(-math.log(2), abs=1e-5)  # the maximum entropy: lowest L_gate
    assert gate_entropy_loss(torch.tensor([1e-9]), 1e-6).item() > half.item()


def test_ema_decay_follows_diffusion_policy_schedule() -> None:
    assert ema_decay(0) == 0.0
    assert ema_decay(1) == pytest.approx(1 - 2**-0.75)
    assert ema_decay(10**9) == 0.9999
    net = torch.nn.Linear(2, 2)
    ema = EMA(net)
    ema.update(net)  # decay 0: a copy
    assert torch.equal(ema.model.weight, net.weight)
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update(net)
    assert torch.allclose(ema.model.weight, net.weight - ema_decay(1))
    other = torch.nn.Linear(2, 2)  # another model: its own tensors are averaged, not the first one's
    ema.load_state_dict({"model": other.state_dict(), "step": 0})
    ema.update(other)
    assert torch.equal(ema.model.weight, other.weight) and not torch.equal(ema.model.weight, net.weight)


@pytest.mark.parametrize(
    ("steps", "spacing", "timesteps"),
    [
        (10, "leading", [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]),
        (4, "leading", [75, 50, 25, 0]),
        (2, "leading", [50, 0]),
        (1, "leading", [0]),
        (10, "trailing", [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]),
        (4, "trailing", [99, 74, 49, 24]),
        (2, "trailing", [99, 49]),
    ],
)
@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_ddim_with_an_oracle_estimate_returns_the_clean_sequence(
    steps: int, spacing: str, timesteps: list[int], prediction: str
) -> None:
    ns = NoiseSchedule(100, steps, spacing)
    assert ns.timesteps.tolist() == timesteps
    assert torch.all(ns.alpha_bar[1:] < ns.alpha_bar[:-1]) and ns.alpha_bar[0] > 0.99
    x0 = torch.rand(3, 16, 4) * 1.6 - 0.8
    x = torch.randn(3, 16, 4)
    for i, k in enumerate(ns.timesteps.tolist()):
        ab = ns.alpha_bar[k]
        eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        x = ns.ddim_step(x, eps if prediction == "epsilon" else x0, i, prediction)
    assert torch.allclose(x, x0, atol=1e-5)
    with pytest.raises(ValueError, match="spacing must be one of leading, trailing"):
        NoiseSchedule(100, steps, "middle")


def test_transformer_denoiser_recovers_known_sequences() -> None:
    torch.manual_seed(0)
    B, T, A, To = 8, 16, 4, 4
    z = torch.randn(B, To, 8)
    t = torch.linspace(-1, 1, T)[None, :, None]
    x0 = torch.tanh(torch.randn(B, 1, A) * 0.5 + t * torch.randn(B, 1, A) * 0.5)
    net = TransformerDenoiser(A, 8, 0, T, To, layers=2, heads=4, dim=64, dropout=0.0, causal=True)
    ns = NoiseSchedule(100, 10)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    for _ in range(500):
        k = torch.randint(0, 100, (B,))
        e = torch.randn_like(x0)
        pred, _ = net(ns.add_noise(x0, e, k), k, net.prepare(z, None))
        loss = ((pred - e) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        x = torch.randn(B, T, A, generator=torch.Generator().manual_seed(1))
        for i, k in enumerate(ns.timesteps.tolist()):
            x = ns.ddim_step(x, net(x, torch.full((B,), k), net.prepare(z, None))[0], i)
    spread = ((x0 - x0.mean(0)) ** 2).mean().item()
    assert ((x - x0) ** 2).mean().item() < 0.25 * spread


# ---------------------------------------------------------------------------- training on the sample dataset


# the variants that read the interaction cloud; dp3 reads a simulated depth camera's (tests/test_scene_camera.py)
CLOUD_VARIANTS = [name for name, v in VARIANTS.items() if v.cloud == "point_cloud"]


@pytest.fixture(scope="module")
def trained_variants(chain_stage1: Path, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("s2")
    out = {}
    for name in CLOUD_VARIANTS:
        path = root / f"{name}.zarr"
        stage1 = None if not VARIANTS[name].pretrained else chain_stage1 / "stage1.zarr"
        outcome = train_stage2(
            chain_stage1 / "dataset.zarr", path, _tiny(name, epochs=2, max_steps=4), stage1, "cpu", checkpoint_every=1
        )
        assert outcome.metrics and math.isfinite(outcome.metrics[-1]["val_loss"])
        out[name] = path
    return out


@pytest.mark.parametrize("name", CLOUD_VARIANTS)
def test_each_variant_trains_and_loads_back_bit_identically(trained_variants, name: str) -> None:
    path = trained_variants[name]
    art = open_artifact(path)
    assert art.meta.kind == "policy" and art.attrs["variant"] == name
    assert art.attrs["variant_flags"]["backbone"] == VARIANTS[name].backbone
    roles = [i.role for i in art.meta.inputs]
    assert roles == (["dataset"] if not VARIANTS[name].pretrained else ["dataset", "stage1"])
    ckpt = torch.load(path.parent / f"{name}.zarr.ckpt", weights_only=False)
    assert ckpt["variant"] == name
    for use_ema, stored in ((False, ckpt["model"]), (True, ckpt["ema"]["model"])):
        policy = load_policy(path, use_ema=use_ema)
        for key, value in policy.state_dict().items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, stored[key]), key
    policy = load_policy(path)
    assert (policy.stage1 is None) == (not VARIANTS[name].pretrained)
    if name == "lowdim":  # joint state and cloud geometry, nothing else
        cfg = art.attrs["config"]
        assert cfg["policy.state_condition"] and cfg["policy.geometry_condition"]
        assert policy.denoiser.obs_in.in_features == art.attrs["state_dim"] + geometry_dim(policy.geometry_part)
        assert not any(k.startswith(("encoder.", "stage1.")) for k in policy.state_dict())
    assert policy.gate_state.tolist()[0] == art.attrs["schedule"]["alpha"]


def test_resume_is_bit_identical(chain_stage1: Path, tmp_path: Path) -> None:
    ds, s1 = chain_stage1 / "dataset.zarr", chain_stage1 / "stage1.zarr"
    cfg = _tiny(epochs=2, warmup_steps=5, alpha_steps=10, tau_steps=20)
    straight = train_stage2(ds, tmp_path / "a.zarr", cfg, s1, "cpu", checkpoint_every=1)
    per_epoch = int(straight.metrics[0]["step"])
    short = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, max_steps=per_epoch))
    train_stage2(ds, tmp_path / "b.zarr", short, s1, "cpu", checkpoint_every=1)
    resumed = train_stage2(ds, tmp_path / "b.zarr", cfg, s1, "cpu", resume=True, force=True, checkpoint_every=1)
    assert [m["val_loss"] for m in resumed.metrics] == [m["val_loss"] for m in straight.metrics]
    # DDIM samples every optim.sample_every (10) epochs and at the last; they draw on no training generator
    assert "val_action_mse" not in straight.metrics[0]
    assert resumed.metrics[-1]["val_action_mse"] == straight.metrics[-1]["val_action_mse"] > 0
    assert [m["sched_alpha"] for m in straight.metrics] == sorted(m["sched_alpha"] for m in straight.metrics)
    a, b = load_policy(tmp_path / "a.zarr").state_dict(), load_policy(tmp_path / "b.zarr").state_dict()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
    kept = sorted((tmp_path / "a.zarr.topk").iterdir())
    assert 1 <= len(kept) <= 3 and all(p.name.startswith("epoch=") for p in kept)
    losses = sorted(m["val_loss"] for m in straight.metrics)[: len(kept)]
    assert sorted(float(p.stem.split("val_loss=")[1]) for p in kept) == pytest.approx(losses, abs=1e-6)


def test_validating_every_other_epoch_trains_the_same_weights(chain_stage1: Path, tmp_path: Path) -> None:
    """optim.val_every 2 over 3 epochs: val_loss at epochs 2 and 3 (the last) only, the top-k checkpoints from
    those epochs, and the same weights as validating every epoch (validation draws on no training generator)."""
    ds, s1 = chain_stage1 / "dataset.zarr", chain_stage1 / "stage1.zarr"
    cfg = _tiny(epochs=3, warmup_steps=5, alpha_steps=10, tau_steps=20)
    every = train_stage2(ds, tmp_path / "a.zarr", cfg, s1, "cpu")
    sparse = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, val_every=2))
    other = train_stage2(ds, tmp_path / "b.zarr", sparse, s1, "cpu")
    assert ["val_loss" in m for m in other.metrics] == [False, True, True]
    assert [m["val_loss"] for m in other.metrics[1:]] == [m["val_loss"] for m in every.metrics[1:]]
    assert {int(p.name[6:10]) for p in (tmp_path / "b.zarr.topk").iterdir()} == {1, 2}
    a, b = load_policy(tmp_path / "a.zarr").state_dict(), load_policy(tmp_path / "b.zarr").state_dict()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
    assert np.isnan(open_artifact(tmp_path / "b.zarr").read("metrics/val_loss")[0])


def test_training_and_inference_take_the_same_proximity_path(chain_outputs: Path) -> None:
    art = open_artifact(chain_outputs / "dataset.zarr")
    stage1 = load_stage1(chain_outputs / "stage1.zarr")
    ends = art.array("meta/episode_ends")[...]
    lat = frame_latents(stage1, FrameStore(art), ends, torch.device("cpu"))
    valid = art.array("data/valid")[...].astype(bool)
    assert (~valid).any() and valid.any()
    assert torch.equal(lat["z_prox"][valid], lat["z_vae"][valid])
    assert torch.equal(lat["z_prox"][~valid], lat["z_idm"][~valid])
    with torch.no_grad():
        prox = torch.as_tensor(art.array("data/prox")[10:11], dtype=torch.float32)
        assert torch.allclose(lat["z_vae"][10], stage1.vae.posterior(prox)[0][0], atol=1e-6)
        assert torch.allclose(lat["z_idm"][10], stage1.idm(lat["z_obs"][10], lat["z_obs"][9]), atol=1e-5)
        first = int(ends[0])  # an episode's first frame: zero difference
        assert torch.allclose(lat["z_idm"][first], stage1.idm(lat["z_obs"][first], lat["z_obs"][first]), atol=1e-5)

    runner = PolicyRunner.load(chain_outputs / "policy.zarr")
    cloud = torch.as_tensor(art.array("data/point_cloud")[20:25], dtype=torch.float32)
    state = torch.as_tensor(art.array("data/state")[20:25], dtype=torch.float32)
    z_obs, z_prox = runner.latent_conditions(cloud, state)
    with torch.no_grad():
        z = runner.policy.stage1.encode(cloud, state)
        assert torch.allclose(z_obs[0], z[1:], atol=1e-5)
        assert torch.allclose(z_prox[0], runner.policy.stage1.idm(z[1:], z[:-1]), atol=1e-5)
    # stage 2 trains on the IDM estimate (policy.proximity_source = "idm"), the controller's computation
    policy = runner.policy
    assert policy.cfg.policy.proximity_source == "idm"
    frames = torch.arange(30, 30 + policy.cfg.policy.horizon)[None]
    _, z_train, _, _ = window_conditions(policy, {"frames": frames}, lat)
    assert torch.equal(z_train[0], lat["z_idm"][30 : 30 + policy.cfg.policy.obs_horizon])
    policy.cfg.policy.proximity_source = "vae"
    _, z_seed, _, _ = window_conditions(policy, {"frames": frames}, lat)
    assert torch.equal(z_seed[0], lat["z_prox"][30 : 30 + policy.cfg.policy.obs_horizon])


def test_predict_returns_actions_within_the_data_range(chain_outputs: Path) -> None:
    art = open_artifact(chain_outputs / "dataset.zarr")
    actions = art.array("data/action")[...]
    lo, hi = actions.min(0), actions.max(0)
    a = PolicyRunner.load(chain_outputs / "policy.zarr", seed=3)
    b = PolicyRunner.load(chain_outputs / "policy.zarr", seed=3)
    for start in (0, 150, 400):
        history = {
            "point_cloud": art.array("data/point_cloud")[start : start + 4],
            "state": art.array("data/state")[start : start + 4],
        }
        out = a.predict_detailed(history, attention=True)
        assert out.actions.shape == (8, actions.shape[1])
        assert np.all(out.actions >= lo - 1e-4) and np.all(out.actions <= hi + 1e-4)
        assert out.p_int.shape == (4,) and np.all((out.p_int > 0) & (out.p_int < 1))
        assert np.allclose(out.gate, 1 - 1.0 + 1.0 * out.p_int)  # alpha = 1 at the end of the tiny schedule
        assert out.attention_obs + out.attention_prox == pytest.approx(1.0)
        assert np.array_equal(out.actions, b.predict_detailed(history, attention=True).actions)  # same seed
        fast, explained = PolicyRunner(a.policy, seed=7), PolicyRunner(a.policy, seed=7)
        detailed = explained.predict_detailed(history, attention=True).actions
        assert np.allclose(fast.predict_action_chunk(history), detailed, atol=1e-4)  # fused attention = softmax
    metrics = open_artifact(chain_outputs / "policy.zarr").attrs
    assert metrics["val_action_mse"] < 0.5 and metrics["val_loss"] < 0.2


def test_fewer_denoising_steps(chain_outputs: Path) -> None:
    art = open_artifact(chain_outputs / "dataset.zarr")
    actions = art.array("data/action")[...]
    history = {k: art.array(f"data/{k}")[150:154] for k in ("point_cloud", "state")}
    ten = PolicyRunner.load(chain_outputs / "policy.zarr", seed=3)
    two = PolicyRunner.load(chain_outputs / "policy.zarr", seed=3)
    two.policy.set_denoise_steps(2)
    assert two.policy.noise.timesteps.tolist() == [50, 0] and ten.policy.noise.timesteps.tolist()[0] == 90
    a, b = ten.predict_action_chunk(history), two.predict_action_chunk(history)
    assert b.shape == a.shape and not np.allclose(a, b)
    assert np.all(b >= actions.min(0) - 1e-4) and np.all(b <= actions.max(0) + 1e-4)
    for bad in (0, 101):
        with pytest.raises(PdxError, match=r"--denoise-steps must lie in 1\.\.100"):
            two.policy.set_denoise_steps(bad)
    with pytest.raises(PdxError, match="--denoise-spacing must be one of leading, trailing"):
        two.policy.set_denoise_steps(2, "middle")
    two.policy.set_denoise_steps(2, "trailing")
    assert two.policy.noise.timesteps.tolist() == [99, 49]


def test_the_planning_recipe_is_saved_with_the_policy(chain_stage1: Path, tmp_path: Path) -> None:
    cfg = _tiny(epochs=1, max_steps=2)
    p = dataclasses.replace(cfg.policy, prediction="sample", inference_steps=2, inference_spacing="trailing")
    path = tmp_path / "fast.zarr"
    train_stage2(chain_stage1 / "dataset.zarr", path, dataclasses.replace(cfg, policy=p), chain_stage1 / "stage1.zarr")
    policy = PolicyRunner.load(path).policy
    assert policy.noise.timesteps.tolist() == [99, 49] and policy.noise.spacing == "trailing"
    policy.set_denoise_steps(4, policy.noise.spacing)  # what `pdx eval sim --denoise-steps 4` does
    assert policy.noise.timesteps.tolist() == [99, 74, 49, 24]


def test_runner_and_controller_offer_one_policy_interface(chain_outputs: Path) -> None:
    art = open_artifact(chain_outputs / "dataset.zarr")
    runner = PolicyRunner.load(chain_outputs / "policy.zarr", seed=2)
    frames = [
        {"point_cloud": art.array("data/point_cloud")[t], "state": art.array("data/state")[t]} for t in range(20, 30)
    ]
    T_a, n = runner.policy.cfg.policy.action_horizon, runner.obs_horizon
    first = np.stack([runner.select_action(f) for f in frames])
    assert first.shape == (len(frames), int(art.array("data/action").shape[1]))
    # the first chunk is planned from the first frame alone (repeated), the next one after T_a frames
    padded = {k: np.stack([frames[0][k]] * (n + 1)) for k in ("point_cloud", "state")}
    assert np.allclose(first[:T_a], PolicyRunner(runner.policy, seed=2).predict_action_chunk(padded), atol=1e-5)
    runner.reset()
    assert np.array_equal(first, np.stack([runner.select_action(f) for f in frames]))  # reset: the same again
    ctrl = DreamController(runner.policy, tau_dyn=1e9, seed=2)
    one = {k: v[None] for k, v in frames[0].items()}
    assert np.allclose(ctrl.predict_action_chunk(one), first[:T_a], atol=1e-5)  # the same policy step
    ctrl.reset()
    assert np.allclose(ctrl.select_action(frames[0]), first[0], atol=1e-5)
    history = {k: np.stack([f[k] for f in frames[:n]]) for k in ("point_cloud", "state")}
    assert ctrl.predict_action_chunk(history).shape == (T_a, first.shape[1])
    with pytest.raises(PdxError, match="no frame"):
        ctrl.predict_action_chunk({"point_cloud": np.zeros((0, 3, 3)), "state": np.zeros((0, 2))})


def test_state_conditioned_policy_sees_the_state(chain_stage1: Path, tmp_path: Path) -> None:
    cfg = _tiny(epochs=1, max_steps=3)
    cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, state_condition=True))
    path = tmp_path / "state.zarr"
    train_stage2(chain_stage1 / "dataset.zarr", path, cfg, chain_stage1 / "stage1.zarr", "cpu")
    runner = PolicyRunner.load(path)
    policy = runner.policy
    latent = policy.stage1.cfg.encoder.latent
    state_dim = int(open_artifact(path).attrs["state_dim"])
    assert policy.denoiser.obs_in.in_features == latent + state_dim
    art = open_artifact(chain_stage1 / "dataset.zarr")
    cloud = torch.as_tensor(art.array("data/point_cloud")[20:24], dtype=torch.float32)
    state = torch.as_tensor(art.array("data/state")[20:24], dtype=torch.float32)
    z_obs, z_prox = runner.latent_conditions(cloud, state)
    same, other = (
        PolicyRunner(policy, seed=1).act(z_obs, z_prox, state=s[None]).sequence for s in (state, state + 0.3)
    )
    assert not np.allclose(same, other)  # the latents are equal: only the state differs
    with pytest.raises(PdxError, match="state_condition"):
        runner.act(z_obs, z_prox)
    history = {"point_cloud": cloud.numpy(), "state": state.numpy()}
    assert np.allclose(
        PolicyRunner(policy, seed=1).predict_action_chunk(history),
        PolicyRunner(policy, seed=1).act(z_obs, z_prox, state=state[None]).actions,
    )


def test_cloud_geometry_is_centroids_relative_to_the_hand() -> None:
    part = torch.tensor([0, 0, 1, -1, -1, -2])
    cloud = torch.tensor([[[0.0, 0, 0], [2, 0, 0], [1, 3, 0], [5, 5, 5], [7, 5, 5], [1, 1, -1]]])
    g = cloud_geometry(cloud, part)
    assert g.shape == (1, geometry_dim(part)) == (1, 9)
    torch.testing.assert_close(g[0], torch.tensor([1.0, 1, 0, 5, 4, 5, 0, 0, -1]))
    cloud[0, 3:5] = float("nan")  # an untracked object: its features are NaN, the others stay
    g = cloud_geometry(cloud, part)[0]
    assert torch.isnan(g[3:6]).all() and torch.isfinite(g[:3]).all() and torch.isfinite(g[6:]).all()


def test_part_moments_give_an_elongated_part_its_axis() -> None:
    """A rod's second moments are (L²/12) a aᵀ for its axis a — its orientation, the same for -a — and
    they do not move with the rod; ``shape`` appends them to the centroids, NaN for an untracked part."""
    axis = torch.tensor([0.6, 0.0, 0.8])
    s = torch.linspace(-0.1, 0.1, 201)  # a 20 cm rod, 201 points
    rod = s[:, None] * axis + torch.tensor([0.3, -0.2, 0.5])
    ball = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]) * 0.05
    hand = torch.zeros(2, 3)
    part = torch.tensor([0, 0] + [-1] * 201 + [-2] * 6)
    cloud = torch.cat([hand, rod, ball])[None]
    m = part_moments(cloud, part)[0]
    var = float((s**2).mean())  # about L² / 12
    outer = var * torch.outer(axis, axis)
    iu = torch.triu_indices(3, 3)
    torch.testing.assert_close(m[0], outer[iu[0], iu[1]])
    torch.testing.assert_close(m[1], torch.tensor([1.0, 0, 0, 1, 0, 1]) * 0.05**2 / 3)  # isotropic: no axis
    flipped = torch.cat([hand, -s[:, None] * axis + 1.0, ball])[None]  # turned end over end and moved
    torch.testing.assert_close(part_moments(flipped, part), part_moments(cloud, part))
    g = cloud_geometry(cloud, part, shape=True)
    assert g.shape == (1, geometry_dim(part, shape=True)) == (1, 21)
    torch.testing.assert_close(g[0, :9], cloud_geometry(cloud, part)[0])
    torch.testing.assert_close(g[0, 9:], m.flatten())
    cloud[0, 2:203] = float("nan")
    g = cloud_geometry(cloud, part, shape=True)[0]
    assert torch.isnan(g[9:15]).all() and torch.isfinite(g[15:]).all()


def test_held_geometry_moves_a_touching_part_with_the_hand() -> None:
    part = torch.tensor([0, 0, -1, -2])
    cloud = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.115, 0, 0], [1, 0, 0]])  # part 1 at 1.5 cm, part 2 at 0.9 m
    assert part_touches_hand(cloud, part, 0.02).tolist() == [True, False]
    assert part_touches_hand(cloud, part, 0.01).tolist() == [False, False]
    cloud[2] = float("nan")
    assert part_touches_hand(cloud, part, 0.02).tolist() == [False, False]  # an unseen part touches nothing
    # last trusted: hand at (0.05, 0, 0), part 1 at (0.115, 0, 0), part 2 at (1, 0, 0); the hand moved by (0, 0.2, 0)
    base = torch.tensor([[0.115, 0, 0], [1.0, 0, 0]])
    rel = base - torch.tensor([0.05, 0, 0])
    hand = torch.tensor([0.05, 0.2, 0])
    g = held_geometry(hand, base, rel, torch.tensor([True, False]))
    torch.testing.assert_close(g, torch.tensor([0.05, 0.2, 0, 0.065, 0, 0, 0.95, -0.2, 0]))
    moments = torch.arange(12.0).reshape(2, 6)  # a shape geometry's moments are held as they were
    g = held_geometry(hand, base, rel, torch.tensor([True, False]), moments)
    torch.testing.assert_close(
        g, torch.cat([torch.tensor([0.05, 0.2, 0, 0.065, 0, 0, 0.95, -0.2, 0]), moments.flatten()])
    )


def test_geometry_conditioned_policy_sees_the_cloud_geometry(chain_stage1: Path, tmp_path: Path) -> None:
    cfg = _tiny(epochs=1, max_steps=3)
    cfg = dataclasses.replace(
        cfg, policy=dataclasses.replace(cfg.policy, geometry_condition=True, future_proximity=True)
    )
    path = tmp_path / "geometry.zarr"
    train_stage2(chain_stage1 / "dataset.zarr", path, cfg, chain_stage1 / "stage1.zarr", "cpu")
    runner = PolicyRunner.load(path)
    policy = runner.policy
    part = policy.stage1.point_part
    assert policy.denoiser.obs_in.in_features == policy.stage1.cfg.encoder.latent + geometry_dim(part)
    art = open_artifact(chain_stage1 / "dataset.zarr")
    cloud = torch.as_tensor(art.array("data/point_cloud")[20:24], dtype=torch.float32)
    state = torch.as_tensor(art.array("data/state")[20:24], dtype=torch.float32)
    z_obs, z_prox = runner.latent_conditions(cloud, state)
    geometry = policy.observation_geometry(cloud)
    same, other = (
        PolicyRunner(policy, seed=1).act(z_obs, z_prox, geometry=g[None]).sequence for g in (geometry, geometry + 0.05)
    )
    assert not np.allclose(same, other)  # the latents are equal: only the geometry differs
    with pytest.raises(PdxError, match="geometry_condition"):
        runner.act(z_obs, z_prox)
    history = {"point_cloud": cloud.numpy(), "state": state.numpy()}
    assert np.allclose(
        PolicyRunner(policy, seed=1).predict_action_chunk(history),
        PolicyRunner(policy, seed=1).act(z_obs, z_prox, geometry=geometry[None]).actions,
    )
    # the controller (Algorithm 1) plans from the same geometry: its first plan, from padded histories
    plan = DreamController(policy, float("inf"), dream=False, seed=1).step(cloud[0].numpy(), state[0].numpy()).plan
    with torch.no_grad():
        z0 = policy.encode(cloud[:1], state[:1])
        pad = lambda x: x.expand(4, *x.shape[1:])[None]  # noqa: E731
        z_prox = policy.with_future_proximity(pad(policy.proximity_from_idm(z0, z0)), z0)
        assert z_prox.shape[1] == policy.cfg.policy.horizon  # T_o observed + T - T_o predicted tokens
        ref = PolicyRunner(policy, seed=1).act(pad(z0), z_prox, geometry=pad(geometry[:1])).actions
    np.testing.assert_allclose(plan, ref, atol=1e-5)


def test_shape_geometry_policy_sees_and_holds_the_part_moments(chain_stage1: Path, tmp_path: Path) -> None:
    """``policy.geometry_shape``: the condition gains each part's moments (the normaliser fitted on them too),
    the label says so, Dream mode holds the last trusted frame's moments; without the geometry condition it is
    refused in one line."""
    from pipelines.evaluation.controller import DREAM
    from pipelines.evaluation.offline import EvalConfig, evaluation_label

    cfg = _tiny(epochs=1, max_steps=3)
    shaped = dataclasses.replace(cfg.policy, geometry_condition=True, geometry_shape=True)
    path = tmp_path / "shape.zarr"
    train_stage2(
        chain_stage1 / "dataset.zarr",
        path,
        dataclasses.replace(cfg, policy=shaped),
        chain_stage1 / "stage1.zarr",
        "cpu",
    )
    policy = load_policy(path)
    part = policy.geometry_part
    dim = geometry_dim(part, shape=True)
    assert dim == 3 + 9 * int(-part.min())
    assert policy.denoiser.obs_in.in_features == policy.stage1.cfg.encoder.latent + dim
    assert policy.normalizer.normalize("geometry", torch.zeros(dim)).shape == (dim,)
    assert evaluation_label(open_artifact(path), EvalConfig()).startswith("proxidex + geometry + shape")
    art = open_artifact(chain_stage1 / "dataset.zarr")
    clouds = art.array("data/point_cloud")[20:26].astype(np.float32)
    states, actions = art.array("data/state")[20:26], art.array("data/action")[20:26]
    clouds[3:5, part.numpy() < 0] = np.nan  # the tracker lost the objects: Dream mode
    ctrl = DreamController(policy, float("inf"))
    seen = []
    for t in range(6):
        ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
        seen.append((ctrl.mode, ctrl._geometry[-1][0].clone()))
    trusted = cloud_geometry(torch.as_tensor(clouds[2]), part, shape=True)
    parts = int(-part.min())
    for t in (3, 4):
        assert seen[t][0] == DREAM
        torch.testing.assert_close(seen[t][1][3 + 3 * parts :], trusted[3 + 3 * parts :])
    torch.testing.assert_close(seen[5][1], cloud_geometry(torch.as_tensor(clouds[5]), part, shape=True))
    with pytest.raises(PdxError, match="set policy.geometry_condition too"):
        train_stage2(
            chain_stage1 / "dataset.zarr",
            tmp_path / "bad.zarr",
            dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, geometry_shape=True)),
            chain_stage1 / "stage1.zarr",
            "cpu",
        )
    assert not (tmp_path / "bad.zarr").exists()


def test_stage2_cli_and_bad_inputs(cli, chain_stage1: Path, tmp_path: Path) -> None:
    ds, s1 = str(chain_stage1 / "dataset.zarr"), str(chain_stage1 / "stage1.zarr")
    out = tmp_path / "p.zarr"
    base = ("train", "stage2", ds, "--stage1", s1, "--preset", "tiny", "--device", "cpu")
    r = cli(*base, "--epochs", "1", "--max-steps", "2", "-o", str(out))
    assert r.exit_code == 0, r.output
    assert "samples/s" in r.stderr and "val_loss" not in r.stderr.split("validation:")[1][:0]
    assert cli(*base, "--epochs", "1", "--max-steps", "2", "-o", str(out)).stderr.count("up to date") == 1
    bad = str(tmp_path / "x.zarr")
    _one_line_error(cli(*base, "--variant", "dp4", "-o", bad), "unknown variant 'dp4'", "no-pretrain")
    _one_line_error(cli("train", "stage2", ds, "--preset", "tiny", "-o", bad), "needs a stage-1 model")
    _one_line_error(
        cli(*base, "--variant", "unet", "--epochs", "1", "--resume", "--force", "-o", str(out)),
        "checkpoint of variant 'proxidex', not 'unet'",
    )
    _one_line_error(cli("train", "stage2", ds, "--stage1", ds, "-o", bad), "stage1-model")
    _one_line_error(cli(*base, "--set", "optim.sample_every=0", "-o", bad), "optim.sample_every must be 1 or more")
    _one_line_error(cli(*base, "--set", "optim.val_every=0", "-o", bad), "optim.val_every must be 1 or more")
    _one_line_error(
        cli(*base, "--set", "policy.prediction=x0", "-o", bad), "policy.prediction must be 'epsilon' or 'sample'"
    )
    _one_line_error(
        cli(*base, "--set", "policy.inference_spacing=middle", "-o", bad),
        "policy.inference_spacing must be one of leading, trailing, got 'middle'",
    )
    _one_line_error(
        cli(*base, "--set", "policy.inference_steps=0", "-o", bad), "policy.inference_steps must lie in 1..100, got 0"
    )
    _one_line_error(
        cli(*base, "--set", "optim.lr=1e30", "--epochs", "3", "-o", str(tmp_path / "n.zarr")), "loss is", "at step"
    )
    other = tmp_path / "other_s1.zarr"
    shutil.copytree(s1, other)
    meta = json.loads((other / "zarr.json").read_text())
    meta["attributes"]["regions"] = 8
    (other / "zarr.json").write_text(json.dumps(meta))
    _one_line_error(cli("train", "stage2", ds, "--stage1", str(other), "-o", bad), "trained with regions 8", "has 12")
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "n.zarr").exists()
