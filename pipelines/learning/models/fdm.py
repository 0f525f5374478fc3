"""FDM: a DiT-style conditional denoiser of the future observation latent (seed App. B.1).

Input: the noised future latent z~_{t+h} at diffusion step l, conditioned on z_t^obs and the
actions a_{t:t+h-1} (each embedded to ``action_embed``; steps beyond h are zero and masked by a
horizon embedding). Conditioning enters every block by adaLN-Zero (shift, scale and gate from the
condition). The network predicts x0 (the clean latent) directly as z_t plus a predicted change (the
output layer starts at zero, so an untrained FDM predicts "no change"). Inference is one
deterministic step at the last diffusion step l = K - 1 (pure noise under the squared-cosine
schedule), averaged over 8 fixed noise draws: the conditional mean of the future latent given z_t
and the actions. ``predict`` is that path.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from pipelines.learning.diffusion import cosine_betas


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of integer steps t (B,)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class AdaLNBlock(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(hidden, 4 * hidden), nn.GELU(), nn.Linear(4 * hidden, hidden))
        self.modulation = nn.Linear(hidden, 3 * hidden)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale, gate = self.modulation(c).chunk(3, dim=-1)
        return x + gate * self.mlp(self.norm(x) * (1 + scale) + shift)


class ForwardDynamicsModel(nn.Module):
    """x0-predicting denoiser f(z~_{t+h}, l | z_t, a_{t:t+h-1}) for h = 1..horizon."""

    def __init__(
        self,
        latent: int,
        action_dim: int,
        horizon: int = 2,
        hidden: int = 256,
        depth: int = 3,
        action_embed: int = 16,
        diffusion_steps: int = 100,
    ) -> None:
        super().__init__()
        self.horizon, self.steps, self.hidden = horizon, diffusion_steps, hidden
        self.action = nn.Linear(action_dim, action_embed)
        self.cond = nn.Sequential(
            nn.Linear(latent + horizon * action_embed + 2 * hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden)
        )
        self.inp = nn.Linear(latent, hidden)
        self.blocks = nn.ModuleList(AdaLNBlock(hidden) for _ in range(depth))
        self.out_norm = nn.LayerNorm(hidden, elementwise_affine=False)
        self.out = nn.Linear(hidden, latent)
        nn.init.zeros_(self.out.weight)  # starts as "no change": z_{t+h} = z_t
        nn.init.zeros_(self.out.bias)
        # squared-cosine schedule: at the last step the input is (almost) pure noise, so the one-step
        # prediction from the noise mean at that step is in the training distribution
        self.register_buffer("alpha_bar", torch.cumprod(1.0 - cosine_betas(diffusion_steps), dim=0).float())

    def forward(
        self, noisy: torch.Tensor, step: torch.Tensor, z_t: torch.Tensor, actions: torch.Tensor, h: torch.Tensor
    ) -> torch.Tensor:
        """noisy (B, D), step (B,), z_t (B, D), actions (B, horizon, A), h (B,) in 1..horizon -> x0 (B, D)."""
        keep = (torch.arange(self.horizon, device=actions.device)[None] < h[:, None]).float()[..., None]
        a = (self.action(actions) * keep).flatten(1)
        c = self.cond(
            torch.cat([z_t, a, timestep_embedding(step, self.hidden), timestep_embedding(h, self.hidden)], dim=-1)
        )
        x = self.inp(noisy)
        for block in self.blocks:
            x = block(x, c)
        return z_t + self.out(self.out_norm(x))

    def noise(self, x0: torch.Tensor, step: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """q(x_l | x0): sqrt(abar_l) x0 + sqrt(1 - abar_l) eps."""
        ab = self.alpha_bar[step][:, None]
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps

    def predict(self, z_t: torch.Tensor, actions: torch.Tensor, h: torch.Tensor, draws: int = 8) -> torch.Tensor:
        """Deterministic one-step prediction of z_{t+h} (the inference path of Algorithm 1): the mean of the
        x0 predictions at the last diffusion step from ``draws`` fixed noise draws (seed 0) — an estimate of
        the conditional mean that stays in the training distribution (a zero input would not)."""
        B = len(z_t)
        g = torch.Generator(device=z_t.device).manual_seed(0)
        noise = torch.randn((draws, 1, z_t.shape[-1]), generator=g, device=z_t.device)  # the same for every item
        noise = noise.expand(draws, B, -1).reshape(draws * B, -1)
        last = torch.full((draws * B,), self.steps - 1, dtype=torch.long, device=z_t.device)
        out = self(noise, last, z_t.repeat(draws, 1), actions.repeat(draws, 1, 1), h.repeat(draws))
        return out.view(draws, B, -1).mean(dim=0)
