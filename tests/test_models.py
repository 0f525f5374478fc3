"""Stage-1 modules: shapes, masks, losses on analytic inputs, config overrides."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch

from pipelines.errors import PdxError
from pipelines.learning.config import flatten, override, parse_sets
from pipelines.learning.models import point_encoder
from pipelines.learning.models.fdm import ForwardDynamicsModel
from pipelines.learning.models.heads import GeometryHead, InverseDifferentialModule, PhaseHead
from pipelines.learning.models.point_encoder import (
    ObservationEncoder,
    PointEncoder,
    part_codes,
    pool_winners,
    winning_points,
)
from pipelines.learning.models.vae import ProximityVAE, vae_loss

PART = torch.tensor([0, 0, 1, 2, -1, -1, -2])


def test_part_codes() -> None:
    codes = part_codes(PART)
    assert codes.shape == (7, 3)
    assert codes[:4, 0].eq(1).all() and codes[4:6, 1].eq(1).all() and codes[6, 2] == 1


def test_encoder_shapes_and_masked_pool() -> None:
    torch.manual_seed(0)
    enc = ObservationEncoder(PART, state_dim=5, feature=16, state_hidden=8, latent=12, hidden=(8, 16))
    cloud = torch.randn(2, 7, 3)
    state = torch.randn(2, 5)
    z = enc(cloud, state)
    assert z.shape == (2, 12) and torch.isfinite(z).all()
    # Object points of an invalid frame are NaN: the pool ignores them, the output stays finite,
    # and it equals the encoding with those points removed from the pool.
    nan_cloud = cloud.clone()
    nan_cloud[1, 4:] = float("nan")
    z_nan = enc(nan_cloud, state)
    assert torch.isfinite(z_nan).all() and torch.equal(z_nan[0], z[0])
    pooled = enc.points(nan_cloud[1:2])
    moved = nan_cloud[1:2].clone()
    moved[0, 4:] = float("nan")
    assert torch.allclose(pooled, enc.points(moved))
    assert "points.codes" in enc.state_dict()


def test_point_pool_equals_relu_on_every_point_then_max() -> None:
    """The encoder pools before its last ReLU; value and gradient equal DP3's order (ReLU per point, then max)."""
    torch.manual_seed(1)
    enc = ObservationEncoder(PART, state_dim=5, feature=16, state_hidden=8, latent=12, hidden=(8, 16)).points
    cloud = torch.randn(3, 7, 3, requires_grad=True)
    cloud_ref = cloud.detach().clone().requires_grad_(True)
    pts = enc.final(enc.point_mlp(enc.xyz(cloud_ref) + enc.code(enc.codes)))
    reference = enc.project(torch.relu(pts).amax(dim=1))
    out = enc(cloud)
    assert torch.allclose(out, reference, atol=1e-6)
    with torch.no_grad():  # without a gradient to carry the pool takes another kernel: the same value
        assert torch.allclose(enc(cloud), reference, atol=1e-6)
    out.square().sum().backward()
    reference.square().sum().backward()
    assert torch.allclose(cloud.grad, cloud_ref.grad, atol=1e-5)


def test_winning_points_are_each_rows_distinct_argmaxes() -> None:
    h = torch.zeros(3, 5, 4)
    h[0, 3, :2] = 1.0  # row 0: point 3 wins channels 0 and 1, point 1 channels 2 and 3
    h[0, 1, 2:] = 1.0
    h[1, 4] = 1.0  # row 1: point 4 wins every channel
    h[1, 2] = 0.5
    h[2] = float("-inf")  # row 2: no point present, no winner
    winners = pool_winners(h.clone())
    assert winners.tolist() == [[False, True, False, True, False], [False, False, False, False, True], [False] * 5]
    keep = winning_points(winners)
    assert keep.shape == (3, 2)
    assert keep[0].tolist() == [1, 3] and keep[1].tolist() == [4, 4]  # padded with its first winner
    assert keep[2].tolist() == [0, 0]  # a placeholder point: not present, it pools to -inf as before


@pytest.mark.parametrize("chunk_values", [1, 1 << 19])  # one frame a chunk; every frame in one
@pytest.mark.parametrize("parts", [PART, None])
def test_training_pass_on_the_winners_gives_the_full_clouds_gradients(parts, chunk_values, monkeypatch) -> None:
    """With a gradient to carry the encoder recomputes only the points that win the pool: its feature and
    every parameter's gradient equal the computation over every point, with missing points and an empty
    frame, whether the winners are searched a frame at a time or on the whole batch; so does its feature
    without a gradient."""
    monkeypatch.setattr(point_encoder, "CHUNK_VALUES", chunk_values)
    torch.manual_seed(2)
    enc = PointEncoder(parts, feature=6, hidden=(8, 16, 32))
    cloud = torch.randn(4, 7, 3)
    cloud[1, 4:] = float("nan")
    cloud[2] = float("nan")
    present = torch.isfinite(cloud).all(-1)
    x = torch.where(present[..., None], cloud, torch.zeros_like(cloud))
    first = enc.xyz(x) if parts is None else enc.xyz(x) + enc.code(enc.codes)
    pts = enc.final(enc.point_mlp(first)).masked_fill(~present[..., None], float("-inf"))
    pooled = torch.relu(pts).amax(dim=1)
    reference = enc.project(torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled)))
    weights = torch.randn(reference.shape)
    reference_grads = torch.autograd.grad((reference * weights).sum(), list(enc.parameters()))
    out = enc(cloud)
    assert torch.allclose(out, reference, atol=1e-6)
    grads = torch.autograd.grad((out * weights).sum(), list(enc.parameters()))
    for (name, _), g, r in zip(enc.named_parameters(), grads, reference_grads, strict=True):
        assert torch.allclose(g, r, atol=1e-5), name
    with torch.no_grad():
        assert torch.allclose(enc(cloud), reference, atol=1e-6)


def test_vae_loss_analytic() -> None:
    target = torch.tensor([[1.0, 0.0]])
    recon = torch.tensor([[0.0, 0.0]])
    mu, log_var = torch.zeros(1, 3), torch.zeros(1, 3)
    assert vae_loss(recon, target, mu, log_var, torch.ones(1)).item() == pytest.approx(1.0)
    mu = torch.ones(1, 3)
    assert vae_loss(recon, target, mu, log_var, torch.ones(1)).item() == pytest.approx(1.0 + 0.01 * 1.5)
    assert vae_loss(recon, target, mu, log_var, torch.zeros(1)).item() == 0.0
    vae = ProximityVAE(regions=4, latent=2, hidden=8).eval()
    out, m, _ = vae(torch.rand(3, 4))
    assert out.shape == (3, 4) and torch.equal(vae.decoder(m), out)  # eval: the mean, deterministic


def test_fdm_masks_unused_actions_and_predicts_deterministically() -> None:
    torch.manual_seed(0)
    fdm = ForwardDynamicsModel(
        latent=6, action_dim=3, horizon=2, hidden=16, depth=2, action_embed=4, diffusion_steps=10
    )
    for p in fdm.parameters():  # adaLN-Zero starts as identity: perturb so the test can see the conditioning
        p.data.add_(0.1 * torch.randn_like(p))
    z = torch.randn(4, 6)
    a = torch.randn(4, 2, 3)
    h1 = torch.ones(4, dtype=torch.long)
    other = a.clone()
    other[:, 1] += 5.0  # a_{t+1} does not matter for h = 1 ...
    assert torch.allclose(fdm.predict(z, a, h1), fdm.predict(z, other, h1))
    h2 = torch.full((4,), 2, dtype=torch.long)
    assert not torch.allclose(fdm.predict(z, a, h2), fdm.predict(z, other, h2))  # ... but does for h = 2
    assert torch.equal(fdm.predict(z, a, h2), fdm.predict(z, a, h2))
    x0 = torch.randn(4, 6)
    last = torch.full((4,), 9, dtype=torch.long)
    assert fdm.noise(x0, last, torch.zeros(4, 6)).abs().max() < x0.abs().max()


def test_heads_shapes() -> None:
    idm = InverseDifferentialModule(6, 3, hidden=8)
    z, before = torch.randn(5, 6), torch.randn(5, 6)
    assert idm(z, before).shape == (5, 3)
    # the latent itself is an input: the same (zero) difference at two latents gives two estimates
    assert not torch.allclose(idm(z, z), idm(before, before))
    assert PhaseHead(6, hidden=8)(torch.randn(5, 6)).shape == (5,)
    assert GeometryHead(6, 2, hidden=8)(torch.randn(5, 6)).shape == (5, 2, 3)


@dataclass
class _Inner:
    hidden: int = 256
    rate: float = 0.1


@dataclass
class _Outer:
    fdm: _Inner = field(default_factory=_Inner)
    flag: bool = False
    name: str = "a"


def test_config_overrides_and_suggestions() -> None:
    cfg = override(_Outer(), parse_sets(["fdm.hidden=128", "flag=true", "fdm.rate=0.5", "name=b"]))
    assert flatten(cfg) == {"fdm.hidden": 128, "fdm.rate": 0.5, "flag": True, "name": "b"}
    with pytest.raises(PdxError, match="no config key 'fdm.hiden'; did you mean 'fdm.hidden'"):
        override(_Outer(), {"fdm.hiden": 3})
    with pytest.raises(PdxError, match="whole number"):
        override(_Outer(), parse_sets(["fdm.hidden=1.5"]))
    with pytest.raises(PdxError, match="KEY=VALUE"):
        parse_sets(["fdm.hidden"])


def test_config_file_overrides(tmp_path) -> None:
    from pipelines.learning.config import load_overrides

    toml = tmp_path / "c.toml"
    toml.write_text('name = "x"\n[fdm]\nhidden = 64\n')
    yml = tmp_path / "c.yaml"
    yml.write_text("fdm.rate: 0.25\nflag: true\n")
    cfg = override(override(_Outer(), load_overrides(toml)), load_overrides(yml))
    assert flatten(cfg) == {"fdm.hidden": 64, "fdm.rate": 0.25, "flag": True, "name": "x"}
    bad = tmp_path / "c.json"
    bad.write_text("{}")
    with pytest.raises(PdxError, match="c.json: config must be"):
        load_overrides(bad)
