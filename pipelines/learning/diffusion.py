"""DDPM noise schedule for the policy's action sequences, with DDIM sampling for inference.

Training: K = 100 steps of the squared-cosine schedule (``squaredcos_cap_v2``, Nichol & Dhariwal;
diffusion_policy's default), betas capped at 0.999; the network predicts the noise epsilon
(the seed's L_stage2), or with ``policy.prediction = "sample"`` the clean sequence x0 (DP3's choice).
Inference: deterministic DDIM (eta = 0) over ``inference_steps`` evenly spaced steps of the K, samples
clipped to [-1, 1] (the normalised action range). ``leading`` spacing (diffusion_policy's and diffusers'
default) visits K/N - 1 .. 0 below the top level: 90, 80, .., 0 for N = 10, but 50, 0 for N = 2, where
the pure-noise start no longer matches the level; ``trailing`` starts at the top, K - 1, and steps K/N
down (99, 49 for N = 2; Lin et al. 2024, "Common diffusion noise schedules and sample steps are flawed").
"""

from __future__ import annotations

import math

import torch
from torch import nn


def cosine_betas(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """Betas (steps,) of the squared-cosine schedule: alpha_bar(t) = cos^2(((t + 0.008) / 1.008) pi / 2)."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return torch.tensor(
        [min(1 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), max_beta) for i in range(steps)],
        dtype=torch.float64,
    )


SPACINGS = ("leading", "trailing")


class NoiseSchedule(nn.Module):
    """alpha_bar buffers, forward noising q(x_k | x_0) and the DDIM update."""

    def __init__(self, train_steps: int = 100, inference_steps: int = 10, spacing: str = "leading") -> None:
        super().__init__()
        if not 1 <= inference_steps <= train_steps:
            raise ValueError(f"inference steps must lie in 1..{train_steps}, got {inference_steps}")
        if spacing not in SPACINGS:
            raise ValueError(f"spacing must be one of {', '.join(SPACINGS)}, got '{spacing}'")
        self.train_steps, self.inference_steps, self.spacing = train_steps, inference_steps, spacing
        alpha_bar = torch.cumprod(1 - cosine_betas(train_steps), dim=0)
        self.register_buffer("alpha_bar", alpha_bar.float())
        if spacing == "leading":
            ratio = train_steps // inference_steps
            steps = torch.arange(inference_steps - 1, -1, -1) * ratio
        else:
            steps = torch.round(torch.arange(train_steps, 0, -train_steps / inference_steps)) - 1
        self.register_buffer("timesteps", steps.long())

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) eps; x0, eps (B, ...), k (B,)."""
        ab = self.alpha_bar[k].view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * eps

    def ddim_step(self, x: torch.Tensor, pred: torch.Tensor, i: int, prediction: str = "epsilon") -> torch.Tensor:
        """One deterministic DDIM step from ``timesteps[i]`` to the next (or to x0 after the last), given the
        network's ``pred``iction: the noise (``epsilon``) or the clean sequence (``sample``)."""
        k = int(self.timesteps[i])
        ab = self.alpha_bar[k]
        ab_prev = self.alpha_bar[int(self.timesteps[i + 1])] if i + 1 < len(self.timesteps) else ab.new_tensor(1.0)
        if prediction == "epsilon":
            x0 = ((x - (1 - ab).sqrt() * pred) / ab.sqrt()).clamp(-1.0, 1.0)
        else:
            x0 = pred.clamp(-1.0, 1.0)
        eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        return ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
