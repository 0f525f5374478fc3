"""IDM (latent and its difference -> proximity latent), the phase head (z^obs -> p^int logit) and the
geometry head (z^obs -> each tracked part's centroid relative to the hand's, metres)."""

from __future__ import annotations

import torch
from torch import nn

from pipelines.learning.models.vae import mlp


class InverseDifferentialModule(nn.Module):
    """z^prox_hat_t = IDM([z_t, z_t - z_{t-1}]): MLP with LayerNorm (seed App. B.1 feeds the difference
    alone; docs/training.md says why the latent itself is an input here)."""

    def __init__(self, latent: int, prox_latent: int, hidden: int = 256) -> None:
        super().__init__()
        self.net = mlp([2 * latent, hidden, hidden, prox_latent])

    def forward(self, z: torch.Tensor, z_before: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([z, z - z_before], dim=-1))


class PhaseHead(nn.Module):
    """Logit of the interaction probability p^int from z^obs."""

    def __init__(self, latent: int, hidden: int = 128) -> None:
        super().__init__()
        self.net = mlp([latent, hidden, 1])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).squeeze(-1)


class GeometryHead(nn.Module):
    """Each tracked part's (objects, goals) centroid minus the hand's centroid, (B, O, 3) metres, from z^obs."""

    def __init__(self, latent: int, parts: int, hidden: int = 128) -> None:
        super().__init__()
        self.parts = parts
        self.net = mlp([latent, hidden, 3 * parts])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).view(*z.shape[:-1], self.parts, 3)
