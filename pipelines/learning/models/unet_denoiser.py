"""1-D temporal convolution U-Net denoiser with FiLM conditioning (the diffusion_policy / DP3 backbone).

The condition is one global vector: the diffusion-step embedding concatenated with the flattened
z^obs of the T_o observation frames and (unless the variant drops them) the flattened gated
z^prox. Every residual block modulates its features with a per-channel scale and bias from it.
Sequence length T must be divisible by 2^(levels-1) (T = 16 with three levels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pipelines.learning.models.fdm import timestep_embedding


def im2col_pays(channels: int, length: int) -> bool:
    """Whether a CPU convolution over ``channels`` input channels and ``length`` output steps is faster as one
    matrix product of its unfolded input than by oneDNN: at 1-2 steps always (2-5x, forward and backward), and
    from 128 channels (1.2-2.5x at 4-16 steps); narrower and longer, oneDNN (benchmarks/unet_speed.py)."""
    return length <= 2 or channels >= 128


class Conv1d(nn.Conv1d):
    """``nn.Conv1d`` that on the CPU, where :func:`im2col_pays` (zero padding, no dilation or groups), computes its
    output as one matrix product of the unfolded input (im2col). A U-Net on DP3's 4-step horizon runs its
    deepest levels on sequences of 1 and 2 steps, where oneDNN's backward costs milliseconds a call; the
    parameters, the state dict and the result (to float rounding) are ``nn.Conv1d``'s."""

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        plain = self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros"
        if plain or isinstance(self.padding, str) or x.device.type != "cpu":
            return super()._conv_forward(x, weight, bias)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        length = (x.shape[-1] + 2 * pad - k) // stride + 1
        if not im2col_pays(x.shape[1], length):
            return super()._conv_forward(x, weight, bias)
        batch = x.shape[0]
        cols = F.pad(x, (pad, pad)).unfold(2, k, stride)  # (B, C, L, k)
        cols = cols.permute(0, 2, 1, 3).reshape(batch * length, -1)  # (B L, C k), weight's (O, C, k) order
        w = weight.reshape(weight.shape[0], -1).t()
        out = cols @ w if bias is None else torch.addmm(bias, cols, w)
        return out.reshape(batch, length, -1).transpose(1, 2)


class ConvBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int) -> None:
        super().__init__(Conv1d(cin, cout, kernel, padding=kernel // 2), nn.GroupNorm(groups, cout), nn.Mish())


class FiLMResBlock(nn.Module):
    """Two conv blocks; the first one's output scaled and shifted by the condition; 1x1 residual."""

    def __init__(self, cin: int, cout: int, cond: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.first, self.second = ConvBlock(cin, cout, kernel, groups), ConvBlock(cout, cout, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond, 2 * cout))
        self.residual = Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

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
                        nn.Identity() if last else Conv1d(cout, cout, 3, 2, 1),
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
        self.final = nn.Sequential(ConvBlock(base, base, kernel, groups), Conv1d(base, action_dim, 1))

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
