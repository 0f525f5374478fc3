"""Stage 1: latent interaction dynamics (seed Sec. 4.2, App. B.1, Table 4).

Proximity VAE (pre-trained alone, then frozen; its posterior mean is the proximity target),
observation encoder, FDM, IDM and phase head trained jointly with
``L = l_v L_vae + l_f L_for + l_c L_inv + l_t L_traj (+ l_g L_geo)``; L_for and L_inv are squared
L2 norms (summed over latent dimensions), as the seed writes them.

Choices where the seed is silent (docs/training.md):
- the FDM's targets z_{t+h} come from an EMA copy of the encoder (decay ``target_ema``) under
  stop-gradient, as AFRO does: a target taken from the trained encoder itself can collapse to a
  constant latent that makes L_for trivially zero; the per-dimension std of z^obs is logged;
- action dropout (p = 0.1): a sample's action sequence is replaced by zeros, so the FDM also
  learns the action-free prior and does not rely on every command being present;
- negative sampling (p = 0.1): a sample's actions are swapped with another sample's in the batch
  and the FDM's prediction for them (at the last diffusion step, from fresh noise) is pushed at
  least a margin away from the true future: the dynamics must depend on the actions. The margin is
  ``negative_margin_steps`` batch-median one-step latent changes (the fixed ``negative_margin`` when 0).

Deviations from the seed, each measured (docs/training.md, "Deviations from the seed"):
- half of the FDM's training samples (``fdm.inference_share``) sit at the last diffusion step, the
  pure-noise step that inference runs: uniform steps gave it 1/K of the training, and at the
  low-noise steps a denoiser reads the answer from its input, so a falling L_for said nothing
  about the prediction Algorithm 1 uses (measured: 149 times the error of "nothing changes");
- the FDM predicts the future in the online encoder's space: its target is z_t plus the change the
  EMA encoder sees, E'(x_{t+h}) - E'(x_t), so "nothing changes" is its zero and an encoder that
  drifts during training does not count as dynamics;
- the IDM is trained on the path inference runs: real encoder latents IDM(z_{t+1}, z_{t+1} - z_t),
  plus the Dream path on detached FDM predictions, so the IDM term never shapes the FDM;
- the IDM sees the latent beside its difference (a still hand in contact and a still hand in free
  space have the same zero difference);
- a geometry head (weight ``loss.geometry``; 0 is the seed's model) asks z^obs for each tracked
  part's centroid relative to the hand's, in units of ``GEOMETRY_UNIT_M``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from pipelines.errors import PdxError
from pipelines.learning.cloud_features import part_centroids
from pipelines.learning.data import CLOUD_MODES
from pipelines.learning.models.fdm import ForwardDynamicsModel
from pipelines.learning.models.heads import GeometryHead, InverseDifferentialModule, PhaseHead
from pipelines.learning.models.point_encoder import ObservationEncoder
from pipelines.learning.models.vae import ProximityVAE, vae_loss
from pipelines.learning.normalizer import Normalizer


@dataclass
class VAEConfig:
    latent: int = 16
    hidden: int = 128
    lambda_rec: float = 1.0
    lambda_kl: float = 0.01
    epochs: int = 100


@dataclass
class EncoderConfig:
    point_feature: int = 128
    point_hidden: int = 256
    state_hidden: int = 64
    latent: int = 128


@dataclass
class FDMConfig:
    hidden: int = 256
    depth: int = 3
    action_embed: int = 16
    horizon: int = 2
    diffusion_steps: int = 100
    inference_share: float = 0.5  # share of training samples at the last diffusion step, the one inference runs


@dataclass
class LossConfig:
    vae: float = 1.0
    forward: float = 1.0
    inverse: float = 1.0
    traj: float = 1.0
    geometry: float = 1.0  # not in the seed: 0 switches the geometry head's loss off


@dataclass
class OptimConfig:
    lr: float = 5e-5
    weight_decay: float = 1e-6
    batch_size: int = 64
    epochs: int = 301  # all of stage 1: VAE pre-training epochs included
    max_steps: int = 0  # 0: no limit
    seed: int = 0


@dataclass
class Stage1Config:
    vae: VAEConfig = field(default_factory=VAEConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    fdm: FDMConfig = field(default_factory=FDMConfig)
    idm_hidden: int = 256
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    action_dropout: float = 0.1
    negative_sampling: float = 0.1
    negative_margin: float = 0.01  # fixed margin (mean squared error per latent dim), used when the next is 0
    negative_margin_steps: float = 1.0  # margin in the batch's median one-step latent change (docs/training.md)
    target_ema: float = 0.99
    # the dataset array the encoder reads: the interaction cloud, or a depth camera's ``scene_cloud`` (no
    # parts, no tracked poses: the seed's w/o Int. PC row); the interaction cloud stays the geometry head's label
    cloud: str = "point_cloud"


def stage1_preset(name: str) -> Stage1Config:
    """``default`` (the seed's Table 4) or ``tiny`` (small and short, for tests and the demo)."""
    if name == "default":
        return Stage1Config()
    if name == "tiny":
        return Stage1Config(
            vae=VAEConfig(latent=8, hidden=32, epochs=4),
            encoder=EncoderConfig(point_feature=32, point_hidden=64, state_hidden=16, latent=32),
            fdm=FDMConfig(hidden=64, depth=2, action_embed=8, diffusion_steps=20),
            idm_hidden=64,
            optim=OptimConfig(lr=1e-3, batch_size=32, epochs=12),
            target_ema=0.9,
        )
    raise ValueError(f"unknown preset '{name}' (default, tiny)")


class Stage1Model(nn.Module):
    """All stage-1 modules and the normaliser, so one state dict holds everything."""

    def __init__(
        self,
        cfg: Stage1Config,
        point_part: torch.Tensor,
        state_dim: int,
        action_dim: int,
        regions: int,
        normalizer: Normalizer,
    ) -> None:
        super().__init__()
        if cfg.cloud not in CLOUD_MODES:
            raise PdxError(f"cloud must be one of {', '.join(CLOUD_MODES)}, got '{cfg.cloud}'")
        e = cfg.encoder
        self.cfg = cfg
        self.normalizer = normalizer
        self.vae = ProximityVAE(regions, cfg.vae.latent, cfg.vae.hidden)
        self.encoder = ObservationEncoder(
            point_part if cfg.cloud == "point_cloud" else None,  # a scene cloud's points have no part code
            state_dim,
            e.point_feature,
            e.state_hidden,
            e.latent,
            (e.point_hidden // 4, e.point_hidden // 2, e.point_hidden),
        )
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        f = cfg.fdm
        self.fdm = ForwardDynamicsModel(
            e.latent, action_dim, f.horizon, f.hidden, f.depth, f.action_embed, f.diffusion_steps
        )
        self.idm = InverseDifferentialModule(e.latent, cfg.vae.latent, cfg.idm_hidden)
        self.phase = PhaseHead(e.latent, max(16, e.latent))
        self.register_buffer("point_part", point_part.clone(), persistent=False)
        self.geometry = GeometryHead(e.latent, max(1, -int(point_part.min())), max(16, e.latent))

    def forward(
        self, batch: dict[str, torch.Tensor], vae_phase: bool, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The training loss of a batch for the current phase (a forward DistributedDataParallel can wrap)."""
        return vae_step_loss(self, batch) if vae_phase else joint_step_loss(self, batch, generator)

    def encode(self, cloud: torch.Tensor, state: torch.Tensor, target: bool = False) -> torch.Tensor:
        """z^obs of raw (unnormalised) clouds (B, N, 3) of the ``cfg.cloud`` array and states (B, S)."""
        enc = self.target_encoder if target else self.encoder
        return enc(self.normalizer.normalize(self.cfg.cloud, cloud), self.normalizer.normalize("state", state))

    @torch.no_grad()
    def update_target(self) -> None:
        d = self.cfg.target_ema
        for t, s in zip(self.target_encoder.parameters(), self.encoder.parameters(), strict=True):
            t.mul_(d).add_(s.detach(), alpha=1 - d)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.float()
    return (x * m).sum() / m.sum().clamp(min=1.0)


GEOMETRY_UNIT_M = 0.05  # the geometry head's errors are measured in 5 cm units


def vae_step_loss(model: Stage1Model, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
    """VAE pre-training loss on every valid frame of the windows."""
    prox = batch["prox"].flatten(0, 1)
    weight = batch["valid"].flatten().float()
    recon, mu, log_var = model.vae(prox)
    loss = vae_loss(recon, prox, mu, log_var, weight, model.cfg.vae.lambda_rec, model.cfg.vae.lambda_kl)
    return loss, {"vae": loss.item()}


def negative_margin(cfg: Stage1Config, step: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The hinge's margin (mean squared error per latent dimension): ``negative_margin_steps`` times the median
    over the batch's valid samples of the true one-step latent change ``step`` (B, D) (mean square per
    dimension), so that a swapped action must move the prediction about as far as one frame of real motion
    does; with ``negative_margin_steps`` 0 the fixed ``negative_margin``."""
    if cfg.negative_margin_steps <= 0 or not bool(valid.any()):
        return torch.full((), cfg.negative_margin, device=step.device)
    return cfg.negative_margin_steps * (step[valid] ** 2).mean(-1).median().detach()


def joint_step_loss(
    model: Stage1Model, batch: dict[str, torch.Tensor], generator: torch.Generator
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_for + L_inv + L_traj (+ negative term) with the VAE frozen; windows hold frames t..t+H."""
    cfg = model.cfg
    H = cfg.fdm.horizon
    cloud, state, action = batch[cfg.cloud], batch["state"], batch["action"]
    valid = batch["valid"]  # (B, 1 + H)
    B = cloud.shape[0]
    device = cloud.device
    z_both = model.encode(cloud[:, :2].flatten(0, 1), state[:, :2].flatten(0, 1)).view(B, 2, -1)
    z_t, z_next = z_both[:, 0], z_both[:, 1]
    with torch.no_grad():
        seen = model.encode(cloud.flatten(0, 1), state.flatten(0, 1), target=True).view(B, 1 + H, -1)
        targets = z_t.detach()[:, None] + (seen[:, 1:] - seen[:, :1])  # future in the online space
        mu_prox, _ = model.vae.posterior(batch["prox"][:, 1:].flatten(0, 1))
        mu_prox = mu_prox.view(B, H, -1)
    actions = model.normalizer.normalize("action", action[:, :H])
    drop = torch.rand(B, generator=generator, device=device) < cfg.action_dropout
    actions = torch.where(drop[:, None, None], torch.zeros_like(actions), actions)

    loss_for = torch.zeros((), device=device)
    loss_dream = torch.zeros((), device=device)
    previous = z_t.detach()
    for h in range(1, H + 1):
        mask = valid[:, 0] & valid[:, h]
        hh = torch.full((B,), h, dtype=torch.long, device=device)
        step = torch.randint(0, cfg.fdm.diffusion_steps, (B,), generator=generator, device=device)
        last = torch.rand(B, generator=generator, device=device) < cfg.fdm.inference_share
        step = torch.where(last, torch.full_like(step, cfg.fdm.diffusion_steps - 1), step)
        eps = torch.randn(targets[:, h - 1].shape, generator=generator, device=device)
        pred = model.fdm(model.fdm.noise(targets[:, h - 1], step, eps), step, z_t, actions, hh)
        loss_for = loss_for + _masked_mean(((pred - targets[:, h - 1]) ** 2).sum(-1), mask)
        z_dream = model.idm(pred.detach(), previous)  # the Dream path; never shapes the FDM
        loss_dream = loss_dream + _masked_mean(((z_dream - mu_prox[:, h - 1]) ** 2).sum(-1), mask)
        previous = pred.detach()
    loss_for, loss_dream = loss_for / H, loss_dream / H
    z_real = model.idm(z_next, z_t)  # the Normal path: real encoder latents
    loss_real = _masked_mean(((z_real - mu_prox[:, 0]) ** 2).sum(-1), valid[:, 0] & valid[:, 1])
    loss_inv = (loss_real + loss_dream) / 2

    geo_target = part_centroids(batch["point_cloud"][:, 0], model.point_part) / GEOMETRY_UNIT_M  # a label
    geo_err = ((model.geometry(z_t) - torch.nan_to_num(geo_target)) ** 2).sum((-1, -2))
    loss_geo = _masked_mean(geo_err, valid[:, 0] & torch.isfinite(geo_target).all(-1).all(-1))

    neg = (torch.rand(B, generator=generator, device=device) < cfg.negative_sampling) & valid[:, 0] & valid[:, 1]
    loss_neg = torch.zeros((), device=device)
    margin = negative_margin(cfg, targets[:, 0] - z_t.detach(), valid[:, 0] & valid[:, 1])
    if neg.any() and B > 1:
        perm = torch.randperm(B, generator=generator, device=device)
        h1 = torch.ones(B, dtype=torch.long, device=device)
        last = torch.full((B,), cfg.fdm.diffusion_steps - 1, dtype=torch.long, device=device)
        # fresh noise, never predict()'s fixed draws: a hinge on fixed inputs teaches the FDM to recognise
        # them and answer "far from the truth" on exactly the path inference takes
        eps = torch.randn(targets[:, 0].shape, generator=generator, device=device)
        wrong = model.fdm(model.fdm.noise(targets[:, 0], last, eps), last, z_t, actions[perm], h1)
        err = ((wrong - targets[:, 0]) ** 2).mean(-1)  # per dimension: the margin's unit
        loss_neg = _masked_mean(F.relu(margin - err), neg & (perm != torch.arange(B, device=device)))

    logit = model.phase(z_t)
    loss_traj = _masked_mean(
        F.binary_cross_entropy_with_logits(logit, batch["traj"][:, 0], reduction="none"), valid[:, 0]
    )
    w = cfg.loss
    total = w.forward * (loss_for + loss_neg) + w.inverse * loss_inv + w.traj * loss_traj + w.geometry * loss_geo
    with torch.no_grad():
        acc = _masked_mean(((logit > 0).float() == batch["traj"][:, 0]).float(), valid[:, 0])
        z_std = z_t[valid[:, 0]].std(dim=0).mean() if int(valid[:, 0].sum()) > 1 else torch.zeros(())
    parts = {
        "forward": loss_for,
        "inverse": loss_inv,
        "inverse_real": loss_real,
        "inverse_dream": loss_dream,
        "traj": loss_traj,
        "geometry": loss_geo,
        "negative": loss_neg,
        "negative_margin": margin,
        "phase_acc": acc,
        "z_std": z_std,
    }
    return total, {k: v.item() for k, v in parts.items()}
