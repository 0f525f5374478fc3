"""IDM (latent difference -> proximity latent) and the phase head (z^obs -> p^int logit)."""

from __future__ import annotations

import torch
from torch import nn

from pipelines.learning.models.vae import mlp


class InverseDifferentialModule(nn.Module):
    """z^prox_hat_{t+h} = IDM(z_hat_{t+h} - z_hat_{t+h-1}): MLP with LayerNorm (seed App. B.1)."""

    def __init__(self, latent: int, prox_latent: int, hidden: int = 256) -> None:
        super().__init__()
        self.net = mlp([latent, hidden, hidden, prox_latent])

    def forward(self, dz: torch.Tensor) -> torch.Tensor:
        return self.net(dz)


class PhaseHead(nn.Module):
    """Logit of the interaction probability p^int from z^obs."""

    def __init__(self, latent: int, hidden: int = 128) -> None:
        super().__init__()
        self.net = mlp([latent, hidden, 1])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).squeeze(-1)
