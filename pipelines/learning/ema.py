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
    """Holds the averaged copy; ``update(model)`` after every optimiser step. The pairs of tensors to average
    and copy are listed at the first update of a model (walking the module tree every step costs about a
    millisecond): its parameters and buffers must stay the same tensors from one update to the next, as the
    optimiser's and ``copy_``'s in-place updates keep them."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).requires_grad_(False).eval()
        self.power, self.max_decay = power, max_decay
        self.step = 0
        self._pairs: tuple[nn.Module, list, list, list, list] | None = None

    def _tensor_pairs(self, model: nn.Module) -> tuple[list, list, list, list]:
        """(averaged, current) parameters that train, (copy, source) buffers: listed once per model."""
        if self._pairs is None or self._pairs[0] is not model:
            pairs = [
                (a, p) for a, p in zip(self.model.parameters(), model.parameters(), strict=True) if p.requires_grad
            ]
            buffers = list(zip(self.model.buffers(), model.buffers(), strict=True))
            self._pairs = (
                model,
                [a for a, _ in pairs],
                [p for _, p in pairs],
                [a for a, _ in buffers],
                [b for _, b in buffers],
            )
        return self._pairs[1:]

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One averaging step over the parameters that train (a frozen one, such as a policy's stage 1, equals
        its copy already: averaging it changes nothing), buffers copied; one fused call per group."""
        d = ema_decay(self.step, self.power, max_decay=self.max_decay)
        averaged, current, copies, sources = self._tensor_pairs(model)
        if averaged:
            torch._foreach_lerp_(averaged, current, 1 - d)  # avg <- d avg + (1 - d) p
        if copies:
            torch._foreach_copy_(copies, sources)
        self.step += 1

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self._pairs = None  # loading may register new buffer tensors
        self.step = int(state["step"])
