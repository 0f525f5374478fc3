"""1-D temporal convolution U-Net denoiser with FiLM conditioning (the diffusion_policy / DP3 backbone).

The condition is one global vector: the diffusion-step embedding concatenated with the flattened
z^obs of the T_o observation frames and (unless the variant drops them) the flattened gated
z^prox. Every residual block modulates its features with a per-channel scale and bias from it.
Sequence length T must be divisible by 2^(levels-1) (T = 16 with three levels).
"""

from __future__ import annotations

import torch
from torch import nn

from pipelines.learning.models.fdm import timestep_embedding


class ConvBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the first one's output scaled and shifted by the condition; 1x1 residual."""

    def __init__(self, cin: int, cout: int, cond: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.first, self.second = ConvBlock(cin, cout, kernel, groups), ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(c)[..., None].chunk(2, dim=1)
        return self.second(self.first(x) * scale + bias) + self.residual(x)


class UnetDenoiser(nn.Module):
    """epsilon_theta(A_k, k | z^obs, z^prox) over (B, T, A) with channels (base, 2 base, 4 base)."""

    def __init__(
        self,
        action_dim: int,
        obs_dim: int,
        prox_dim: int,
        obs_horizon: int,
        prox_tokens: int,
        base: int = 256,
        levels: int = 3,
        kernel: int = 5,
        groups: int = 8,
        step_embed: int = 128,
    ) -> None:
        super().__init__()
        self.step_embed, self.proximity = step_embed, prox_dim > 0
        self.step = nn.Sequential(
            nn.Linear(step_embed, 4 * step_embed), nn.Mish(), nn.Linear(4 * step_embed, step_embed)
        )
        cond = step_embed + obs_horizon * obs_dim + prox_tokens * prox_dim
        dims = [action_dim] + [base * 2**i for i in range(levels)]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == levels - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(cin, cout, cond, kernel, groups),
                        FiLMResBlock(cout, cout, cond, kernel, groups),
                        nn.Identity() if last else nn.Conv1d(cout, cout, 3, 2, 1),
                    ]
                )
            )
        mid = dims[-1]
        self.mid = nn.ModuleList([FiLMResBlock(mid, mid, cond, kernel, groups) for _ in range(2)])
        self.up = nn.ModuleList()
        for cin, cout in reversed(list(zip(dims[1:-1], dims[2:], strict=True))):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(2 * cout, cin, cond, kernel, groups),
                        FiLMResBlock(cin, cin, cond, kernel, groups),
                        nn.ConvTranspose1d(cin, cin, 4, 2, 1),
                    ]
                )
            )
        self.final = nn.Sequential(ConvBlock(base, base, kernel, groups), nn.Conv1d(base, action_dim, 1))

    def prepare(self, z_obs: torch.Tensor, z_prox: torch.Tensor | None) -> torch.Tensor:
        """The global condition (B, T_o D + L P) from z^obs (B, T_o, D) and gated z^prox (B, L, P) or None."""
        parts = [z_obs.flatten(1)] + ([z_prox.flatten(1)] if self.proximity else [])
        return torch.cat(parts, dim=-1)

    def forward(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, want_weights: bool = False
    ) -> tuple[torch.Tensor, None]:
        """Noise estimate (B, T, A) of x (B, T, A) at steps k (B,); a U-Net has no attention weights."""
        c = torch.cat([self.step(timestep_embedding(k, self.step_embed)), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for first, second, down in self.down:
            h = second(first(h, c), c)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, c)
        for first, second, up in self.up:
            h = up(second(first(torch.cat([h, skips.pop()], dim=1), c), c))
        return self.final(h).transpose(1, 2), None
