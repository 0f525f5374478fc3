"""Exponential moving average of a model's weights for evaluation (diffusion_policy's EMAModel schedule).

decay(step) = clamp(1 - (1 + step / inv_gamma) ** -power, min_decay, max_decay) with
inv_gamma 1, power 0.75, max 0.9999: the average follows the model closely early in training and
slowly later. Buffers (normaliser, masks) are copied, not averaged.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def ema_decay(
    step: int, power: float = 0.75, inv_gamma: float = 1.0, min_decay: float = 0.0, max_decay: float = 0.9999
) -> float:
    """The averaging weight of the old EMA at optimiser step ``step`` (0-based count of updates so far)."""
    if step <= 0:
        return 0.0
    return max(min_decay, min(max_decay, 1 - (1 + step / inv_gamma) ** -power))


class EMA:
    """Holds the averaged copy; ``update(model)`` after every optimiser step."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).requires_grad_(False).eval()
        self.power, self.max_decay = power, max_decay
        self.step = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One averaging step over the parameters that train (a frozen one, such as a policy's stage 1, equals
        its copy already: averaging it changes nothing), buffers copied; one fused call per group."""
        d = ema_decay(self.step, self.power, max_decay=self.max_decay)
        pairs = [(a, p) for a, p in zip(self.model.parameters(), model.parameters(), strict=True) if p.requires_grad]
        if pairs:
            averaged, current = zip(*pairs, strict=True)
            torch._foreach_lerp_(list(averaged), list(current), 1 - d)  # avg <- d avg + (1 - d) p
        buffers = list(zip(self.model.buffers(), model.buffers(), strict=True))
        if buffers:
            torch._foreach_copy_([a for a, _ in buffers], [b for _, b in buffers])
        self.step += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.step = int(state["step"])
