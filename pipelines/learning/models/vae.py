"""Proximity VAE: o^prox (K) -> Gaussian posterior -> z^prox -> reconstruction (seed App. B.1)."""

from __future__ import annotations

import torch
from torch import nn


def mlp(sizes: list[int], layer_norm: bool = True, activation: type[nn.Module] = nn.Mish) -> nn.Sequential:
    """Linear layers with LayerNorm and an activation between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
            layers.append(activation())
    return nn.Sequential(*layers)


class ProximityVAE(nn.Module):
    """Encoder to (mu, log_var) of z^prox, decoder back to the K region proximities."""

    def __init__(self, regions: int, latent: int = 16, hidden: int = 128) -> None:
        super().__init__()
        self.encoder = mlp([regions, hidden, hidden, 2 * latent])
        self.decoder = mlp([latent, hidden, hidden, regions])
        self.latent = latent

    def posterior(self, prox: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_var = self.encoder(prox).chunk(2, dim=-1)
        return mu, log_var.clamp(-10.0, 10.0)

    def forward(self, prox: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstruction (reparameterised sample when training, the mean otherwise), mu, log_var."""
        mu, log_var = self.posterior(prox)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * log_var) if self.training else mu
        return self.decoder(z), mu, log_var


def vae_loss(
    recon: torch.Tensor,
    target: torch.Tensor,
    mu: torch.Tensor,
    log_var: torch.Tensor,
    weight: torch.Tensor,
    lambda_rec: float = 1.0,
    lambda_kl: float = 0.01,
) -> torch.Tensor:
    """lambda_rec ||o_hat - o||^2 + lambda_kl KL(q || N(0, I)), averaged over frames with ``weight`` (0/1)."""
    rec = ((recon - target) ** 2).sum(dim=-1)
    kl = -0.5 * (1 + log_var - mu**2 - log_var.exp()).sum(dim=-1)
    per = lambda_rec * rec + lambda_kl * kl
    return (per * weight).sum() / weight.sum().clamp(min=1.0)
