"""Predictive-sampling MPC over copies of the simulator state (the planner behind the Pen expert).

Every ``replan_every`` control steps: ``samples`` control sequences ``horizon`` steps long are drawn
around a nominal one (Gaussian noise on ``knots`` knots, linearly interpolated, standard deviation
``sigma`` of each actuator's half range; the nominal itself is sample 0), rolled out from the current
full physics state with MuJoCo's native ``rollout`` (C, no Python per simulator step), and scored by a
task cost over the states they reach. The best sequence's first ``replan_every`` controls are executed
and the rest, its last control held to fill the horizon, becomes the next nominal. Controls are in
actuator units (the Adroit hand's position servos: joint targets, rad).

``search_episode`` plans a whole episode ahead on a scratch copy of the simulator and backtracks: the
planner runs closed loop on the copy, a checkpoint (simulator and planner state) is kept every ``segment``
control steps, and when the task says the episode is lost, the search returns to an earlier checkpoint
and plans again from there with fresh noise. The controls it returns replay the found episode exactly
on a simulator in the start state (MuJoCo is deterministic on one thread).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

Cost = Callable[[np.ndarray], np.ndarray]  # qpos (S, H, nq) after each control step -> cost (S,)
Step = Callable[[Any, np.ndarray], None]  # advance an MjData by one control period of controls (nu,)
Check = Callable[[Any], tuple[bool, bool]]  # MjData after a control step -> (goal achieved, episode lost)
Accept = Callable[[np.ndarray], bool]  # goal achieved (T,) per step of a finished episode -> the episode is kept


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
        """Start from ``ctrl``: one control (nu,) held for the whole horizon, or a sequence (k, nu) whose
        last control is held past its end."""
        ctrl = np.atleast_2d(ctrl)[: self.config.horizon]
        self.nominal[: len(ctrl)] = ctrl
        self.nominal[len(ctrl) :] = ctrl[-1]
        self.queue = []

    def snapshot(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """The planner's state between steps (the nominal and the controls still queued), for ``restore``."""
        return self.nominal.copy(), [u.copy() for u in self.queue]

    def restore(self, state: tuple[np.ndarray, list[np.ndarray]]) -> None:
        nominal, queue = state
        self.nominal, self.queue = nominal.copy(), [u.copy() for u in queue]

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


@dataclass(frozen=True)
class SearchConfig:
    segment: int = 10  # control steps between checkpoints
    back: int = 2  # segments a lost episode returns by
    retries: int = 3  # returns to one checkpoint before the search goes back a segment further
    budget: float = 8.0  # control steps simulated, in episodes, before the search stops (the last attempt is kept)


@dataclass
class EpisodePlan:
    controls: np.ndarray  # (T, nu) in actuator units
    qpos: np.ndarray  # (T, nq) after each control step, as the replay reaches them
    achieved: np.ndarray  # (T,) bool, the goal achieved after each step
    kept: bool  # never lost and taken by ``accept`` (False: the budget ran out first)
    returns: int  # returns to a checkpoint
    simulated: int  # control steps simulated in all


def search_episode(
    planner: SamplingPlanner,
    data: Any,
    steps: int,
    step: Step,
    cost: Cost,
    check: Check,
    accept: Accept,
    rng_for: Callable[[int], np.random.Generator],
    config: SearchConfig,
) -> EpisodePlan:
    """Plan an episode of ``steps`` control steps from ``data``'s state (left untouched) by MPC on a copy,
    with backtracking (module docstring). ``rng_for(k)``: the planner's noise after the k-th return
    (k = 0 at the start), so the search is reproducible."""
    mj, model = planner.mujoco, planner.model
    sim = mj.MjData(model)
    mj.mj_copyData(sim, model, data)
    controls, qpos = np.zeros((steps, model.nu)), np.zeros((steps, model.nq))
    achieved, lost_at = np.zeros(steps, bool), np.zeros(steps, bool)
    checkpoints: dict[int, tuple[Any, tuple[np.ndarray, list[np.ndarray]]]] = {}
    returned: dict[int, int] = {}
    t, simulated, returns, rng = 0, 0, 0, rng_for(0)
    while t < steps:
        if t % config.segment == 0 and t not in checkpoints:
            saved = mj.MjData(model)
            mj.mj_copyData(saved, model, sim)
            checkpoints[t] = (saved, planner.snapshot())
        controls[t] = planner.plan(sim, cost, rng)
        step(sim, controls[t])
        qpos[t] = sim.qpos
        achieved[t], lost_at[t] = check(sim)
        lost = lost_at[t]
        t, simulated = t + 1, simulated + 1
        if t == steps and not lost:
            lost = not accept(achieved)
        if not lost or simulated >= config.budget * steps:
            continue
        t = max(0, (t // config.segment - config.back) * config.segment)
        returned[t] = returned.get(t, 0) + 1
        while returned[t] > config.retries and t > 0:
            t -= config.segment
            returned[t] = returned.get(t, 0) + 1
        for later in [k for k in checkpoints if k > t]:
            del checkpoints[later]
        saved, planner_state = checkpoints[t]
        mj.mj_copyData(sim, model, saved)
        planner.restore(planner_state)
        returns += 1
        rng = rng_for(returns)
    kept = bool(accept(achieved)) and not lost_at.any()
    return EpisodePlan(controls, qpos, achieved, kept, returns, simulated)
