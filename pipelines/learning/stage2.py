"""Stage 2: the trajectory-adaptive proximity diffusion policy and its variants (seed Sec. 4.3, App. B.2, Table 5).

The frozen stage-1 model supplies z^obs (encoder), z^prox (VAE posterior mean when training, IDM
estimate at inference) and the interaction logit c (phase head). The policy denoises a T-step
action sequence conditioned on the T_o observation latents and the gated proximity latents
``g(p^int) z^prox`` with ``g(p) = 1 - alpha + alpha p`` and
``L_stage2 = L_diff + lambda_gate L_gate``.

Choices where the seed is silent (docs/training.md): the gate acts on each observation frame's
proximity token with that frame's p^int; the policy owns a copy of the stage-1 phase head, frozen
by default (trained through the gate it drifts away from o^traj; ``gate.train_phase_head`` opts
in, and only then does L_gate act on a parameter); the policy predicts epsilon (the seed's loss;
``policy.prediction = "sample"``: the clean sequence) and samples with deterministic DDIM.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from pipelines.errors import PdxError
from pipelines.learning.cloud_features import cloud_geometry, geometry_dim
from pipelines.learning.config import override
from pipelines.learning.diffusion import SPACINGS, NoiseSchedule
from pipelines.learning.latents import rollout_proximity
from pipelines.learning.models.point_encoder import ObservationEncoder, SceneEncoder
from pipelines.learning.models.transformer_denoiser import TransformerDenoiser
from pipelines.learning.models.unet_denoiser import UnetDenoiser
from pipelines.learning.normalizer import Normalizer
from pipelines.learning.stage1 import EncoderConfig, OptimConfig, Stage1Model


@dataclass(frozen=True)
class Variant:
    """What a variant changes: backbone, causal proximity mask, gate, proximity tokens, stage-1 pre-training."""

    backbone: str
    causal: bool
    gate: bool
    proximity: bool
    pretrained: bool
    summary: str
    point_encoder: bool = True  # False: no latent at all, the robot state and the cloud geometry only
    cloud: str = "point_cloud"  # the dataset array the encoder reads: the interaction cloud, or SCENE_CLOUD's

    @property
    def reads_scene_cloud(self) -> bool:
        """Whether the encoder reads a depth camera's scene cloud (no parts, no tracked poses) instead of the
        interaction cloud."""
        return self.cloud != "point_cloud"

    @property
    def trains_encoder(self) -> bool:
        """Whether the policy trains its own point encoder end to end (no stage 1): every optimiser step encodes
        its windows' clouds, which makes it the longest training of a benchmark file (dp3: about five times a
        pre-trained row's step at the tiny preset)."""
        return self.point_encoder and not self.pretrained


VARIANTS: dict[str, Variant] = {
    "proxidex": Variant(
        "transformer", True, True, True, True, "asymmetric causal transformer with the phase gate (ProxiDex)"
    ),
    "transformer": Variant(
        "transformer", False, False, True, True, "standard transformer: no causal proximity mask, no gate (ProxiDex-2)"
    ),
    "unet": Variant("unet", False, True, True, True, "1-D temporal U-Net with FiLM conditioning (ProxiDex-1)"),
    "no-prox": Variant("transformer", True, False, False, True, "proximity tokens removed (w/o Prox)"),
    "no-pretrain": Variant(
        "unet",
        False,
        False,
        False,
        False,
        "no stage 1: the interaction-cloud encoder trained end to end with a U-Net policy",
    ),
    "dp3": Variant(
        "unet",
        False,
        False,
        False,
        False,
        "DP3 as published: a depth camera's scene cloud, DP3's encoder, U-Net, x0 prediction, 2 observation steps",
        cloud="scene_cloud",
    ),
    "lowdim": Variant(
        "transformer",
        True,
        False,
        False,
        False,
        "privileged low-dim sanity row: joint state + object and goal positions (cloud centroids), no point encoder",
        point_encoder=False,
    ),
}


def variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise PdxError(f"unknown variant '{name}' (known: {', '.join(VARIANTS)})")
    return VARIANTS[name]


@dataclass
class PolicyConfig:
    variant: str = "proxidex"
    horizon: int = 16  # T
    obs_horizon: int = 4  # T_o
    action_horizon: int = 8  # T_a
    train_steps: int = 100  # K
    inference_steps: int = 10  # DDIM steps a planned chunk takes (the seed's 10)
    inference_spacing: str = "leading"  # the noise levels they visit (learning/diffusion.py); "trailing" for few steps
    layers: int = 8
    heads: int = 8
    embed: int = 256
    dropout: float = 0.1  # attention dropout (diffusion_policy uses 0.3 at 256 wide)
    unet_base: int = 256  # U-Net channels base, 2 base, 4 base (diffusion_policy's 256, 512, 1024)
    unet_kernel: int = 5
    unet_groups: int = 8
    state_condition: bool = False  # also condition the denoiser on the normalised robot state (docs/training.md)
    proximity_source: str = "idm"  # "idm": train on the IDM estimate the controller computes; "vae": the seed's
    geometry_condition: bool = False  # also condition on the cloud's part centroids (docs/training.md)
    geometry_shape: bool = False  # with geometry_condition, also each part's second moments (docs/training.md)
    future_proximity: bool = False  # proximity tokens along the action horizon, FDM-predicted (docs/training.md)
    prediction: str = "epsilon"  # what the denoiser predicts: "epsilon" (the seed's L_stage2) or "sample" (x0, DP3)


@dataclass
class GateConfig:
    warmup_steps: int = 2000  # p^int = 0.5 before this step
    tau_start: float = 2.0
    tau_end: float = 0.7
    tau_steps: int = 50000  # linear anneal after the warm-up
    alpha_steps: int = 20000  # alpha 0 -> 1, linear, after the warm-up
    weight: float = 1e-3  # lambda_gate
    eps: float = 1e-6
    train_phase_head: bool = False  # True: fine-tune the phase head through the gate (may drift from o^traj)


@dataclass
class PolicyOptimConfig(OptimConfig):
    lr: float = 1e-4
    weight_decay: float = 1e-6
    batch_size: int = 128
    epochs: int = 301
    lr_warmup_steps: int = 500  # linear warm-up, then cosine decay (diffusion_policy)
    ema_power: float = 0.75
    top_k: int = 3  # checkpoints kept by validation loss
    sample_every: int = 10  # epochs between val_action_mse (DDIM samples); always at the last epoch
    val_every: int = 1  # epochs between validations (val_loss, top-k); always at the last epoch
    episode_fraction: float = 1.0  # share of the training episodes used (data-scalability sweeps)


@dataclass
class Stage2Config:
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)  # only the no-pretrain variant trains one
    optim: PolicyOptimConfig = field(default_factory=PolicyOptimConfig)


# DP3's recipe (its dp3.yaml and pointnet_extractor.py): 2 observation steps, a 4-step horizon of which 3
# actions are executed before it plans again, x0 prediction, the point MLP 3 -> 64 -> 128 -> 256 with a
# 64-wide output, a 64-wide state MLP; at the default preset its U-Net's (512, 1024, 2048) channels.
# Training steps, batch and learning rate stay the preset's, as for every row.
DP3_RECIPE = {
    "policy.obs_horizon": 2,
    "policy.horizon": 4,
    "policy.action_horizon": 3,
    "policy.prediction": "sample",
    "encoder.point_feature": 64,
    "encoder.point_hidden": 256,
    "encoder.state_hidden": 64,
}
DP3_UNET_BASE = 512


def stage2_preset(name: str, variant: str | None = None) -> Stage2Config:
    """``default`` (the seed's Table 5) or ``tiny`` (small and short, for tests and the demo); for ``variant``
    ``dp3`` with DP3's own recipe (``DP3_RECIPE``) on top."""
    if name == "default":
        cfg = Stage2Config()
    elif name == "tiny":
        cfg = Stage2Config(
            policy=PolicyConfig(layers=2, heads=4, embed=64, unet_base=32),
            gate=GateConfig(warmup_steps=100, tau_steps=1000, alpha_steps=500),
            encoder=EncoderConfig(point_feature=32, point_hidden=64, state_hidden=16, latent=32),
            optim=PolicyOptimConfig(lr=1e-3, batch_size=32, epochs=100, lr_warmup_steps=20),
        )
    else:
        raise ValueError(f"unknown preset '{name}' (default, tiny)")
    if variant == "dp3":
        unet = {"policy.unet_base": DP3_UNET_BASE} if name == "default" else {}
        # pdx's choice, not DP3's: its validation encodes every validation cloud (a tenth of an epoch's time on
        # Pen), so it validates with its DDIM samples, every sample_every epochs; no weight changes
        val = {"optim.val_every": cfg.optim.sample_every}
        cfg = override(
            cfg, {"policy.variant": "dp3", **DP3_RECIPE, **unet, **val}, source=f"the dp3 recipe ({name} preset)"
        )
    return cfg


def gate_schedule(step: int, g: GateConfig) -> tuple[float, float, bool]:
    """(alpha, tau, warm) at global optimiser step ``step``: warm-up (p^int = 0.5, alpha 0), then alpha
    rises linearly to 1 over ``alpha_steps`` and tau falls linearly to ``tau_end`` over ``tau_steps``."""
    if step < g.warmup_steps:
        return 0.0, g.tau_start, True
    s = step - g.warmup_steps
    alpha = min(1.0, s / max(1, g.alpha_steps))
    tau = g.tau_start + (g.tau_end - g.tau_start) * min(1.0, s / max(1, g.tau_steps))
    return alpha, tau, False


def gate_entropy_loss(p: torch.Tensor, eps: float) -> torch.Tensor:
    """L_gate = E[p log(p + eps) + (1 - p) log(1 - p + eps)] (negative binary entropy; minimising it
    keeps p^int away from 0 and 1)."""
    return (p * torch.log(p + eps) + (1 - p) * torch.log(1 - p + eps)).mean()


@dataclass
class Conditioning:
    """What the denoiser is conditioned on for one policy step, and the gate that produced it."""

    cond: object  # the backbone's prepared memory / global vector
    p_int: torch.Tensor | None  # (B, T_o)
    gate: torch.Tensor | None  # (B, T_o)


class Stage2Policy(nn.Module):
    """The policy of one variant with everything inference needs (frozen stage 1, normaliser, gate state)."""

    def __init__(
        self,
        cfg: Stage2Config,
        action_dim: int,
        normalizer: Normalizer,
        stage1: Stage1Model | None = None,
        point_part: torch.Tensor | None = None,
        state_dim: int = 0,
    ) -> None:
        super().__init__()
        self.cfg, self.variant = cfg, variant(cfg.policy.variant)
        p = cfg.policy
        if not 1 <= p.action_horizon <= p.horizon - p.obs_horizon + 1:
            raise PdxError(
                f"policy.action_horizon must lie in 1..{p.horizon - p.obs_horizon + 1} "
                f"(horizon {p.horizon}, obs_horizon {p.obs_horizon})"
            )
        if p.proximity_source not in ("idm", "vae"):
            raise PdxError(f"policy.proximity_source must be 'idm' or 'vae', got '{p.proximity_source}'")
        if p.prediction not in ("epsilon", "sample"):
            raise PdxError(f"policy.prediction must be 'epsilon' or 'sample', got '{p.prediction}'")
        # the cloud array the policy observes: its stage 1's (interaction or scene cloud), else its variant's
        self.cloud = stage1.cfg.cloud if self.variant.pretrained and stage1 is not None else self.variant.cloud
        if self.reads_scene_cloud and p.geometry_condition:
            reader = f"variant '{p.variant}'" if not self.variant.pretrained else "a stage 1 of the scene cloud"
            raise PdxError(
                f"{reader} reads the scene cloud, which has no parts: policy.geometry_condition does not apply"
            )
        self.normalizer = normalizer
        if self.variant.pretrained:
            if stage1 is None:
                raise PdxError(f"variant '{p.variant}' needs a stage-1 model (--stage1)")
            self.stage1 = stage1.requires_grad_(False).eval()
            obs_dim = stage1.cfg.encoder.latent
            prox_dim = stage1.cfg.vae.latent if self.variant.proximity else 0
            self.phase = copy.deepcopy(stage1.phase).requires_grad_(cfg.gate.train_phase_head and self.variant.gate)
        elif self.variant.reads_scene_cloud:  # dp3: DP3's encoder of the scene cloud
            e = cfg.encoder
            self.stage1 = None
            hidden = (e.point_hidden // 4, e.point_hidden // 2, e.point_hidden)
            self.encoder = SceneEncoder(state_dim, e.point_feature, e.state_hidden, hidden)
            obs_dim, prox_dim = self.encoder.latent, 0
        elif self.variant.point_encoder:
            e = cfg.encoder
            self.stage1 = None
            self.encoder = ObservationEncoder(
                point_part,
                state_dim,
                e.point_feature,
                e.state_hidden,
                e.latent,
                (e.point_hidden // 4, e.point_hidden // 2, e.point_hidden),
            )
            obs_dim, prox_dim = e.latent, 0
        else:  # lowdim: conditioned on the state and the cloud geometry alone
            if not (p.state_condition and p.geometry_condition):
                raise PdxError(
                    f"variant '{p.variant}' is conditioned on the state and the cloud geometry: set "
                    "policy.state_condition and policy.geometry_condition (pdx train stage2 does)"
                )
            self.stage1 = None
            obs_dim, prox_dim = 0, 0
        if p.state_condition:
            obs_dim += state_dim
        layout = torch.zeros(0, dtype=torch.long)  # the point parts the cloud geometry is computed over
        if p.geometry_shape and not p.geometry_condition:
            raise PdxError("policy.geometry_shape adds to the geometry condition: set policy.geometry_condition too")
        if p.geometry_condition:
            layout = (stage1.point_part if stage1 is not None else point_part).clone()
            obs_dim += geometry_dim(layout, p.geometry_shape)
        self.register_buffer("geometry_part", layout, persistent=False)
        if p.inference_spacing not in SPACINGS:
            raise PdxError(
                f"policy.inference_spacing must be one of {', '.join(SPACINGS)}, got '{p.inference_spacing}'"
            )
        if not 1 <= p.inference_steps <= p.train_steps:
            raise PdxError(f"policy.inference_steps must lie in 1..{p.train_steps}, got {p.inference_steps}")
        self.noise = NoiseSchedule(p.train_steps, p.inference_steps, p.inference_spacing)
        self.future_steps = p.horizon - p.obs_horizon if p.future_proximity and self.variant.proximity else 0
        prox_tokens = p.obs_horizon + self.future_steps
        if self.variant.backbone == "transformer":
            self.denoiser: nn.Module = TransformerDenoiser(
                action_dim,
                obs_dim,
                prox_dim,
                p.horizon,
                p.obs_horizon,
                p.layers,
                p.heads,
                p.embed,
                p.dropout,
                self.variant.causal,
                prox_tokens,
            )
        else:
            self.denoiser = UnetDenoiser(
                action_dim, obs_dim, prox_dim, p.obs_horizon, prox_tokens, p.unet_base, 3, p.unet_kernel, p.unet_groups
            )
        self.action_dim = action_dim
        # alpha, tau, warm (1/0) of the gate schedule at the last training step: used at inference
        self.register_buffer("gate_state", torch.tensor([0.0, cfg.gate.tau_start, 1.0]))
        # action features that never changed in the training data: commanded at their constant value
        self.register_buffer("action_fixed", torch.zeros(action_dim, dtype=torch.bool))

    @property
    def has_fdm(self) -> bool:
        """Whether the policy has a trained forward dynamics model, the one Dream mode rolls out: not without
        stage 1 (``no-pretrain``, ``lowdim``), nor from a stage 1 trained without its loss (w/o FDM,
        ``loss.forward = 0``)."""
        return self.stage1 is not None and self.stage1.cfg.loss.forward > 0

    def train(self, mode: bool = True) -> Stage2Policy:
        super().train(mode)
        if self.stage1 is not None:
            self.stage1.eval()  # frozen: never in training mode
        return self

    def set_denoise_steps(self, steps: int, spacing: str = "leading") -> None:
        """Sample with ``steps`` DDIM steps from now on, spaced as ``spacing`` says (diffusion.py; training fixed
        the K = ``train_steps`` noise levels, DDIM may skip any of them); a PdxError outside 1..K."""
        if not 1 <= steps <= self.noise.train_steps:
            raise PdxError(f"--denoise-steps must lie in 1..{self.noise.train_steps}, got {steps}")
        if spacing not in SPACINGS:
            raise PdxError(f"--denoise-spacing must be one of {', '.join(SPACINGS)}, got '{spacing}'")
        device = self.noise.alpha_bar.device
        self.noise = NoiseSchedule(self.noise.train_steps, steps, spacing).to(device)

    @property
    def reads_scene_cloud(self) -> bool:
        """Whether the policy observes a depth camera's scene cloud (no parts, no tracked poses): the dp3
        variant, or a policy on a stage 1 of the scene cloud (the seed's w/o Int. PC row)."""
        return self.cloud != "point_cloud"

    def set_schedule(self, step: int) -> tuple[float, float, bool]:
        alpha, tau, warm = gate_schedule(step, self.cfg.gate)
        self.gate_state.copy_(torch.tensor([alpha, tau, float(warm)]))
        return alpha, tau, warm

    # ------------------------------------------------------------------ observation side

    def encode(self, cloud: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """z^obs of raw clouds (..., N, 3) (the policy's ``cloud``: the interaction cloud, or the scene cloud) and
        states (..., S): frozen stage-1 encoder, or the policy's own."""
        lead = cloud.shape[:-2]
        c, s = cloud.reshape(-1, *cloud.shape[-2:]), state.reshape(-1, state.shape[-1])
        if self.stage1 is not None:
            z = self.stage1.encode(c, s)
        elif not self.variant.point_encoder:
            z = c.new_zeros(len(c), 0)
        else:
            cloud = self.normalizer.normalize(self.cloud, c)
            z = self.encoder(cloud, self.normalizer.normalize("state", s))
        return z.view(*lead, -1)

    def observation_geometry(self, cloud: torch.Tensor) -> torch.Tensor | None:
        """The raw cloud geometry (..., G) a ``geometry_condition`` policy is conditioned on, else None."""
        p = self.cfg.policy
        return cloud_geometry(cloud, self.geometry_part, p.geometry_shape) if p.geometry_condition else None

    def proximity_from_idm(self, z: torch.Tensor, z_before: torch.Tensor) -> torch.Tensor:
        """The inference path: z^prox estimated by the stage-1 IDM from the latent difference."""
        return self.stage1.idm(z, z_before)

    def with_future_proximity(self, z_prox: torch.Tensor, z_now: torch.Tensor) -> torch.Tensor:
        """The proximity tokens (B, T_o + F, P): those of the observation frames (B, T_o, P) and, with
        ``policy.future_proximity``, the F = T - T_o frames after the current latent z_now (B, D), predicted
        by the frozen FDM and IDM (latents.rollout_proximity) — the same computation in training and inference."""
        if not self.future_steps:
            return z_prox
        return torch.cat([z_prox, rollout_proximity(self.stage1, z_now, self.future_steps)], dim=1)

    def proximity_from_vae(self, prox: torch.Tensor) -> torch.Tensor:
        """The training path: the frozen VAE's posterior mean of the measured region proximity."""
        return self.stage1.vae.posterior(prox)[0]

    def interaction_gate(self, z_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """p^int and g(p^int) of latents (..., D) under the current gate schedule state."""
        alpha, tau, warm = self.gate_state.unbind()
        logit = self.phase(z_obs)
        p_int = torch.full_like(logit, 0.5) if bool(warm > 0.5) else torch.sigmoid(logit / tau)
        return p_int, 1 - alpha + alpha * p_int

    def condition(
        self,
        z_obs: torch.Tensor,
        z_prox: torch.Tensor | None,
        state: torch.Tensor | None = None,
        geometry: torch.Tensor | None = None,
    ) -> Conditioning:
        """Gate the proximity tokens and build the backbone's condition. z_obs (B, T_o, D), z_prox (B, T_o, P);
        ``state`` (B, T_o, S) radians, raw: needed (and only used) with ``policy.state_condition``;
        ``geometry`` (B, T_o, G) metres, raw (``observation_geometry``): with ``policy.geometry_condition``."""
        p_int = gate = None
        if self.variant.proximity and self.variant.gate:
            p_int, gate = self.interaction_gate(z_obs)
            future = z_prox.shape[1] - gate.shape[1]  # predicted frames take the current frame's gate
            z_prox = torch.cat([gate, gate[:, -1:].expand(-1, future)], dim=1)[..., None] * z_prox
        obs = z_obs
        if self.cfg.policy.state_condition:
            if state is None:
                raise PdxError("this policy is conditioned on the robot state (policy.state_condition): pass the state")
            obs = torch.cat([z_obs, self.normalizer.normalize("state", state)], dim=-1)
        if self.cfg.policy.geometry_condition:
            if geometry is None:
                raise PdxError("this policy is conditioned on the cloud geometry (policy.geometry_condition): pass it")
            obs = torch.cat([obs, torch.nan_to_num(self.normalizer.normalize("geometry", geometry))], dim=-1)
        return Conditioning(self.denoiser.prepare(obs, z_prox if self.variant.proximity else None), p_int, gate)

    # ------------------------------------------------------------------ diffusion

    def loss(
        self,
        z_obs: torch.Tensor,
        z_prox: torch.Tensor | None,
        action: torch.Tensor,
        generator: torch.Generator | None,
        state: torch.Tensor | None = None,
        geometry: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """L_diff + lambda_gate L_gate for raw actions (B, T, A); ``state`` as in ``condition``."""
        x0 = self.normalizer.normalize("action", action)
        B = len(x0)
        k = torch.randint(0, self.noise.train_steps, (B,), generator=generator, device=x0.device)
        eps = torch.randn(x0.shape, generator=generator, device=x0.device)
        c = self.condition(z_obs, z_prox, state, geometry)
        pred, _ = self.denoiser(self.noise.add_noise(x0, eps, k), k, c.cond)
        diff = F.mse_loss(pred, eps if self.cfg.policy.prediction == "epsilon" else x0)
        gate_loss = gate_entropy_loss(c.p_int, self.cfg.gate.eps) if c.p_int is not None else torch.zeros_like(diff)
        parts = {"diffusion": diff, "gate_loss": gate_loss}
        if c.p_int is not None:
            parts["p_int"] = c.p_int.mean()
        return diff + self.cfg.gate.weight * gate_loss, parts

    def initial_noise(self, generator: torch.Generator | None = None, batch: int = 1) -> torch.Tensor:
        """The DDIM start (B, T, A): standard normal noise drawn from ``generator``."""
        shape = (batch, self.cfg.policy.horizon, self.action_dim)
        return torch.randn(shape, generator=generator, device=self.gate_state.device)

    def sample(
        self,
        c: Conditioning,
        generator: torch.Generator | None = None,
        batch: int = 1,
        want_weights: bool = False,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """DDIM: normalised action sequences (B, T, A) for a prepared condition, from ``noise`` (B, T, A) or
        from noise drawn from ``generator``; with ``want_weights`` the last denoising step's cross-attention
        weights (B, T, M) (transformer backbones). The steps are deterministic (DDIM with eta 0)."""
        device = self.gate_state.device
        x = self.initial_noise(generator, batch) if noise is None else noise
        batch = len(x)
        weights = None
        for i, k in enumerate(self.noise.timesteps.tolist()):
            last = i == len(self.noise.timesteps) - 1
            pred, w = self.denoiser(
                x, torch.full((batch,), k, device=device, dtype=torch.long), c.cond, want_weights and last
            )
            weights = w if w is not None else weights
            x = self.noise.ddim_step(x, pred, i, self.cfg.policy.prediction)
        return x, weights

    def to_robot(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised actions (..., A) -> robot units; features fixed in the training data keep their value."""
        a = self.normalizer.unnormalize("action", x)
        return torch.where(self.action_fixed, self.normalizer.action_offset, a)

    def executed(self, x: torch.Tensor) -> torch.Tensor:
        """The T_a executed actions (B, T_a, A) in robot units: steps T_o - 1 .. T_o - 2 + T_a of a sequence."""
        p = self.cfg.policy
        start = p.obs_horizon - 1
        return self.to_robot(x[:, start : start + p.action_horizon])
