"""What a Pen policy must observe (docs/sim.md, "Pen: what its rows lacked"): a plain MLP clones pdx's Pen
expert from N of its episodes (the expert's mean action, its own observation, no noise) with parts of the
observation left out, and is scored in the loop on fresh goals by both success rules.

    python benchmarks/pen_observation_probe.py [--demos 30] [--goals 60] [--features full no-axes moments]

Feature sets (of the environment's 45-d observation, docs/sim.md "Pen's expert"): ``full``; ``no-velocity``
(the pen's 6 velocities out); ``no-axes`` (the hand's 24 joint angles and the pen's position only: what
pdx's centroid-only geometry condition gives); ``pen-axis`` (those and the pen's axis); ``axes`` (those,
the pen's axis and the target's); ``moments`` (the joint angles, the pen's position and the upper triangle
of each axis' outer product a aᵀ — what ``policy.geometry_shape``'s part moments carry, sign-free). Prints
one line per set: success (steps rule, end rule), mean goal steps, the training loss. The expert's own
line comes first. One CPU thread; about 30 s a set.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch import nn

from pipelines.sim.expert_policy import evaluate, load_expert_policy
from pipelines.sim.experts import SHIPPED_PEN_POLICY
from pipelines.sim.pen_batch import PenBatch
from pipelines.sim.tasks import task_spec

JOINTS, PEN_POS, PEN_AXIS, TARGET_AXIS = slice(0, 24), slice(24, 27), slice(33, 36), slice(36, 39)
UPPER = np.triu_indices(3)


def features(obs: np.ndarray, name: str) -> np.ndarray:
    """The probe's input (N, F) from environment observations (N, 45)."""
    base = [obs[:, JOINTS], obs[:, PEN_POS]]
    if name == "full":
        return obs
    if name == "no-velocity":
        return np.concatenate([obs[:, :27], obs[:, 33:]], axis=1)
    if name == "no-axes":
        return np.concatenate(base, axis=1)
    if name == "pen-axis":
        return np.concatenate([*base, obs[:, PEN_AXIS]], axis=1)
    if name == "axes":
        return np.concatenate([*base, obs[:, PEN_AXIS], obs[:, TARGET_AXIS]], axis=1)
    if name == "moments":
        outer = [np.einsum("ni,nj->nij", obs[:, a], obs[:, a])[:, UPPER[0], UPPER[1]] for a in (PEN_AXIS, TARGET_AXIS)]
        return np.concatenate([*base, *outer], axis=1)
    raise SystemExit(f"unknown feature set '{name}'")


def demonstrations(expert: nn.Module, episodes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's observation (E·T, 45) and the expert's mean action (E·T, 24) over ``episodes`` goals."""
    batch = PenBatch(episodes, 1)
    obs_all, act_all = [], []
    try:
        obs = batch.reset(np.random.default_rng(seed).uniform(-1.0, 1.0, (episodes, 2)))
        for _ in range(task_spec("pen").episode_steps):
            with torch.no_grad():
                action = expert.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            obs_all.append(obs.copy())
            act_all.append(action)
            obs = batch.step(action)
    finally:
        batch.close()
    return np.concatenate(obs_all), np.concatenate(act_all)


class ClonedPolicy(nn.Module):
    """An MLP on one feature set, normalised by the demonstrations' mean and spread, tanh actions."""

    def __init__(self, name: str, obs: np.ndarray, width: int = 256) -> None:
        super().__init__()
        self.name = name
        x = features(obs, name)
        self.register_buffer("mean_", torch.as_tensor(x.mean(0), dtype=torch.float32))
        self.register_buffer("std_", torch.as_tensor(x.std(0) + 1e-3, dtype=torch.float32))
        self.net = nn.Sequential(
            nn.Linear(x.shape[1], width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(), nn.Linear(width, 24), nn.Tanh()
        )

    def inputs(self, obs: np.ndarray) -> torch.Tensor:
        return (torch.as_tensor(features(obs, self.name), dtype=torch.float32) - self.mean_) / self.std_

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The action (N, 24) for environment observations (N, 45), as ``evaluate`` calls a policy."""
        return self.net(self.inputs(obs.numpy()))


def clone(name: str, obs: np.ndarray, act: np.ndarray, steps: int, seed: int) -> tuple[ClonedPolicy, float]:
    """The probe trained by MSE on the expert's actions (Adam 1e-3, batch 256); its last batch loss."""
    torch.manual_seed(seed)
    policy = ClonedPolicy(name, obs)
    x, y = policy.inputs(obs), torch.as_tensor(act, dtype=torch.float32)
    opt = torch.optim.Adam(policy.net.parameters(), 1e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(len(x), (256,), generator=g)
        loss = ((policy.net(x[i]) - y[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy, float(loss.detach())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demos", type=int, default=30, help="expert episodes to clone from")
    ap.add_argument("--goals", type=int, default=60, help="fresh goals each probe is scored on")
    ap.add_argument("--steps", type=int, default=6000, help="optimiser steps")
    ap.add_argument("--features", nargs="+", default=["full", "no-velocity", "no-axes", "pen-axis", "axes", "moments"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    expert = load_expert_policy(SHIPPED_PEN_POLICY)
    obs, act = demonstrations(expert, args.demos, seed=1234)
    goals = 77  # the goals' stream: not the demonstrations'
    steps, end, goal_steps = evaluate(expert, args.goals, seed=goals)
    print(f"expert            steps {100 * steps:5.1f} %  end {100 * end:5.1f} %  goal steps {goal_steps:5.1f}")
    for name in args.features:
        features(obs[:1], name)  # an unknown set fails before a training
        policy, loss = clone(name, obs, act, args.steps, args.seed)
        with torch.no_grad():
            steps, end, goal_steps = evaluate(policy, args.goals, seed=goals)
        print(
            f"{name:<17} steps {100 * steps:5.1f} %  end {100 * end:5.1f} %  goal steps {goal_steps:5.1f}"
            f"  (train loss {loss:.4f}, {args.demos} demonstrations)"
        )


if __name__ == "__main__":
    main()
