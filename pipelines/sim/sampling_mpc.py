"""Predictive-sampling MPC over copies of the simulator state (the planner behind the Pen expert).

Every ``replan_every`` control steps: ``samples`` control sequences ``horizon`` steps long are drawn
around a nominal one (Gaussian noise on ``knots`` knots, linearly interpolated, standard deviation
``sigma`` of each actuator's half range; the nominal itself is sample 0), rolled out from the current
full physics state with MuJoCo's native ``rollout`` (C, no Python per simulator step), and scored by a
task cost over the states they reach. The best sequence's first ``replan_every`` controls are executed
and the rest, its last control held to fill the horizon, becomes the next nominal. Controls are in
actuator units (the Adroit hand's position servos: joint targets, rad).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

Cost = Callable[[np.ndarray], np.ndarray]  # qpos (S, H, nq) after each control step -> cost (S,)


@dataclass(frozen=True)
class SamplingConfig:
    samples: int = 24  # control sequences per planning step, the nominal one included
    horizon: int = 12  # control steps looked ahead
    knots: int = 3  # noise knots over the horizon
    sigma: float = 0.3  # noise standard deviation, share of each actuator's half range
    replan_every: int = 1  # control steps executed from one plan


class SamplingPlanner:
    """Holds the nominal control sequence between steps and the rollout buffers; ``plan`` is one step."""

    def __init__(self, mujoco: Any, model: Any, frame_skip: int, config: SamplingConfig, threads: int = 1) -> None:
        from mujoco import rollout

        self.mujoco, self.model, self.rollout = mujoco, model, rollout
        self.frame_skip, self.config = frame_skip, config
        self.datas = [mujoco.MjData(model) for _ in range(max(1, threads))]
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state = np.zeros(mujoco.mj_stateSize(model, self.spec))
        self.lo, self.hi = model.actuator_ctrlrange.T.copy()
        knot_at = np.linspace(0.0, 1.0, config.knots)
        steps = np.linspace(0.0, 1.0, config.horizon)
        self.blend = np.stack([np.interp(steps, knot_at, np.eye(config.knots)[k]) for k in range(config.knots)], 1)
        self.nominal = np.zeros((config.horizon, model.nu))
        self.qpos = slice(1, 1 + model.nq)  # qpos within a full-physics state (after the time)
        self.queue: list[np.ndarray] = []  # the current plan's controls still to execute

    def reset(self, ctrl: np.ndarray) -> None:
        """Start from holding ``ctrl`` (nu,) for the whole horizon."""
        self.nominal[:] = ctrl
        self.queue = []

    def plan(self, data: Any, cost: Cost, rng: np.random.Generator) -> np.ndarray:
        """The control (nu,) to execute now from ``data``'s state: the current plan's next one, or the first of
        a new plan."""
        if not self.queue:
            self._replan(data, cost, rng)
        return self.queue.pop(0)

    def _replan(self, data: Any, cost: Cost, rng: np.random.Generator) -> None:
        c, mj = self.config, self.mujoco
        mj.mj_getState(self.model, data, self.state, self.spec)
        noise = rng.standard_normal((c.samples, c.knots, self.model.nu)) * (c.sigma * (self.hi - self.lo) / 2)
        noise[0] = 0.0
        seqs = np.clip(self.nominal[None] + np.einsum("hk,sku->shu", self.blend, noise), self.lo, self.hi)
        states, _ = self.rollout.rollout(self.model, self.datas, self.state, np.repeat(seqs, self.frame_skip, axis=1))
        best = seqs[int(np.argmin(cost(states[:, self.frame_skip - 1 :: self.frame_skip, self.qpos])))]
        k = min(c.replan_every, c.horizon)
        self.queue = [u.copy() for u in best[:k]]
        self.nominal = np.concatenate([best[k:], np.repeat(best[-1:], k, axis=0)], 0)
