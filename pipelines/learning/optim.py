"""AdamW on torch's fused kernel, with its learning-rate schedule, outside ``torch.optim``.

Every ``torch.optim`` optimiser imports ``torch._dynamo`` when it is built (its constructor is wrapped to
keep graph capture out): 1.2-1.4 s of each training's start-up on one CPU thread, a tenth of a short
training (docs/training.md). This optimiser runs the same fused AdamW kernel (``torch._fused_adamw_``:
decoupled weight decay, one pass over all parameters a step, CPU and CUDA) and carries its schedule, so no
``torch.optim`` object is built. Under ``torchrun`` it steps each rank's parameters after DDP has averaged
their gradients, as any optimiser does.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import torch

from pipelines.errors import PdxError


def constant(_step: int) -> float:
    """Learning-rate factor 1 at every step."""
    return 1.0


def cosine(total: int) -> Callable[[int], float]:
    """Learning-rate factor 1 -> 0 along half a cosine over ``total`` optimiser steps (held at 0 after)."""
    span = max(1, total)
    return lambda step: 0.5 * (1 + math.cos(math.pi * min(1.0, step / span)))


def warmup_cosine(warmup: int, total: int) -> Callable[[int], float]:
    """Learning-rate factor: linear 0 -> 1 over ``warmup`` steps, then cosine 1 -> 0 at step ``total``."""
    span = max(1, total - warmup)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / max(1, warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / span)))

    return factor


class AdamW:
    """AdamW (Loshchilov & Hutter) whose step ``k`` (0-based) uses the rate ``lr * schedule(k)``.

    ``step()`` updates the parameters that have a gradient; ``state_dict()`` holds the step count and the
    moment estimates, so a resumed training continues the schedule where it stopped."""

    def __init__(
        self,
        params: Iterable[torch.nn.Parameter],
        lr: float,
        weight_decay: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        schedule: Callable[[int], float] = constant,
    ) -> None:
        self.params = list(params)
        self.base_lr, self.weight_decay, self.betas, self.eps, self.schedule = lr, weight_decay, betas, eps, schedule
        self.count = 0  # optimiser steps taken
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        # the kernel's bias correction reads each parameter's own step count (a float tensor on its device)
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    @property
    def lr(self) -> float:
        """The learning rate the next step uses."""
        return self.base_lr * self.schedule(self.count)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        lr = self.lr
        groups: dict[tuple[torch.device, torch.dtype], list[int]] = {}
        for i, p in enumerate(self.params):
            if p.grad is not None:
                groups.setdefault((p.device, p.dtype), []).append(i)
        for idx in groups.values():
            steps = [self.steps[i] for i in idx]
            torch._foreach_add_(steps, 1)
            torch._fused_adamw_(
                [self.params[i] for i in idx],
                [self.params[i].grad for i in idx],
                [self.exp_avg[i] for i in idx],
                [self.exp_avg_sq[i] for i in idx],
                [],
                steps,
                amsgrad=False,
                lr=lr,
                beta1=self.betas[0],
                beta2=self.betas[1],
                weight_decay=self.weight_decay,
                eps=self.eps,
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )
        self.count += 1

    def state_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "steps": [s.clone() for s in self.steps],
            "exp_avg": [m.clone() for m in self.exp_avg],
            "exp_avg_sq": [v.clone() for v in self.exp_avg_sq],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()``'s state; a state of another layout (a ``torch.optim`` optimiser's, from an
        older pdx) or of other parameter shapes is refused."""
        if not {"count", "steps", "exp_avg", "exp_avg_sq"} <= set(state):
            raise PdxError(
                "the checkpoint's optimiser state is not pdx's AdamW state (a checkpoint of an older pdx); "
                "train again without --resume"
            )
        shapes = [tuple(p.shape) for p in self.params]
        if [tuple(m.shape) for m in state["exp_avg"]] != shapes:
            raise PdxError("the checkpoint's optimiser state is for other parameters than this model's")
        self.count = int(state["count"])
        for mine, theirs in zip(
            self.steps + self.exp_avg + self.exp_avg_sq,
            list(state["steps"]) + list(state["exp_avg"]) + list(state["exp_avg_sq"]),
            strict=True,
        ):
            mine.copy_(theirs)
