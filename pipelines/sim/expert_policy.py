"""Pen's expert: a Gaussian MLP policy over the environment's privileged observation, trained here by PPO.

``pdx sim train-expert pen`` trains it (:func:`train_expert`) on :class:`~pipelines.sim.pen_batch.PenBatch`
simulations with the environment's dense reward and writes an ``expert-policy`` artifact; ``PenExpert``
(``sim/experts.py``) runs the policy's mean as a feedback law. A sampling planner's demonstrations are not
learnable on Pen (docs/sim.md, "Pen"); a policy's are, which is how the seed's and DP3's Pen demonstrations were
made (RL experts). Actions are normalised to the actuators' ranges, [-1, 1].
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pipelines.artifacts import EXPERT_POLICY, ArtifactWriter, artifact_input, open_artifact, plan_output
from pipelines.errors import PdxError
from pipelines.sim.pen_batch import ACT_DIM, OBS_DIM, PenBatch, dropped, pen_reward
from pipelines.sim.tasks import task_spec
from pipelines.step_params import param, recipe_params

Progress = Callable[[str], None]
TRAINABLE = ("pen",)  # tasks whose expert is a trained policy
EVAL_SEED = 12345  # the goals of the evaluation during training (fixed, so iterations compare)


class GaussianPolicy(nn.Module):
    """Actions ~ N(mlp(normalised obs), exp(log_std)²): two tanh hidden layers; the observation's mean and
    standard deviation are buffers saved with the weights."""

    def __init__(self, hidden: int = 128, log_std: float = -1.0) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(OBS_DIM, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, ACT_DIM)
        )
        self.log_std = nn.Parameter(torch.full((ACT_DIM,), float(log_std)))
        self.register_buffer("obs_mean", torch.zeros(OBS_DIM))
        self.register_buffer("obs_std", torch.ones(OBS_DIM))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean action (..., 24) for observations (..., 45); normalised inputs clipped to ±10."""
        return self.net(((obs - self.obs_mean) / self.obs_std).clamp(-10.0, 10.0))

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Log density (...,) of ``action`` under the policy at ``obs``, up to its constant."""
        z = (action - self.mean(obs)) / self.log_std.exp()
        return (-0.5 * z**2 - self.log_std).sum(-1)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action (24,) for one observation (45,): the mean, clipped to [-1, 1]."""
        with torch.no_grad():
            a = self.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        return np.clip(a, -1.0, 1.0)


def value_net(hidden: int = 256) -> nn.Module:
    """The critic: observation and the episode's elapsed share (46,) → value."""
    return nn.Sequential(
        nn.Linear(OBS_DIM + 1, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1)
    )


@dataclass(frozen=True)
class PPOConfig:
    """PPO's settings (docs/sim.md, "Pen's expert"). Training episodes end at ``episode_steps`` or when the pen
    drops (then a new goal); the evaluation runs the task's full 200 steps."""

    segment: int = 64  # control steps per environment between updates
    episode_steps: int = 100  # a training episode's length (the seed's Pen horizon, 1 s)
    epochs: int = 5
    minibatch: int = 2048
    lr: float = 3e-4
    gamma: float = 0.995
    gae_lambda: float = 0.95
    clip: float = 0.2
    reward_scale: float = 0.01
    hidden: int = 128
    log_std: float = -1.0  # initial exploration: 0.37 of each actuator's half range
    eval_every: int = 10
    eval_episodes: int = 64
    max_grad_norm: float = 1.0


@dataclass(frozen=True)
class TrainExpertRequest:
    """What to train (:mod:`pipelines.step_params`)."""

    task: str = param(help=f"Task whose expert is a trained policy ({', '.join(TRAINABLE)}).", flag="")
    iterations: int = param(600, help="PPO iterations (each: envs × 64 control steps, then 5 epochs of updates).")
    envs: int = param(200, help="Simulations run at once.")
    seed: int = param(0, help="Seed of the goals, the exploration noise and the initial weights.")
    threads: int = param(2, help="Threads stepping the simulations (the result does not depend on it).", recipe=False)
    init: Path | None = param(None, help="Continue from this expert-policy artifact (its policy and critic).")
    anneal: bool = param(
        False, help="Lower the learning rate linearly to 0 over the iterations (a continuation that settles a policy)."
    )

    def check(self) -> None:
        task_spec(self.task)
        if self.task not in TRAINABLE:
            raise PdxError(f"task '{self.task}' has no trained expert (tasks with one: {', '.join(TRAINABLE)})")
        for name in ("iterations", "envs", "threads"):
            if getattr(self, name) < 1:
                raise PdxError(f"--{name} must be 1 or more, got {getattr(self, name)}")


def evaluate(
    policy: GaussianPolicy, episodes: int, seed: int = EVAL_SEED, threads: int = 1
) -> tuple[float, float, float]:
    """The deterministic policy on ``episodes`` goals drawn from ``seed`` for the task's full length: the success
    rates by the steps rule and by the end rule (docs/sim.md), and the mean number of goal steps."""
    spec = task_spec("pen")
    batch = PenBatch(episodes, threads)
    try:
        obs = batch.reset(np.random.default_rng(seed).uniform(-1.0, 1.0, (episodes, 2)))
        hits = np.zeros((spec.episode_steps, episodes), dtype=bool)
        for t in range(spec.episode_steps):
            with torch.no_grad():
                action = policy.mean(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            obs = batch.step(action)
            hits[t] = pen_reward(obs)[1]
    finally:
        batch.close()
    steps = hits.sum(0) > spec.success_steps
    return float(steps.mean()), float((steps & hits[-1]).mean()), float(hits.sum(0).mean())


def _advantages(
    rewards: np.ndarray, values: np.ndarray, last: np.ndarray, done: np.ndarray, cfg: PPOConfig
) -> np.ndarray:
    """GAE advantages (S, N) of a segment; ``done`` ends an episode after that step (no bootstrap across it)."""
    adv = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1])
    for t in reversed(range(len(rewards))):
        following = last if t == len(rewards) - 1 else values[t + 1]
        alive = 1.0 - done[t]
        delta = rewards[t] + cfg.gamma * following * alive - values[t]
        running = delta + cfg.gamma * cfg.gae_lambda * alive * running
        adv[t] = running
    return adv


class _Collector:
    """The training simulations between updates: each runs the exploring policy, and starts again from the
    initial state with a new goal when its pen drops or its episode ends."""

    def __init__(self, req: TrainExpertRequest, cfg: PPOConfig, rng: np.random.Generator, noise: torch.Generator):
        self.cfg, self.rng, self.noise = cfg, rng, noise
        self.batch = PenBatch(req.envs, req.threads)
        self.finished: list[tuple[float, float]] = []  # (return, goal steps) of every ended episode

    def observation_scale(self, policy: GaussianPolicy) -> None:
        """Set the policy's observation normaliser from 100 steps of small random actions."""
        n = self.batch.n
        seen = [self.batch.reset(self.rng.uniform(-1, 1, (n, 2)))]
        for _ in range(100):
            seen.append(self.batch.step(0.3 * self.rng.uniform(-1, 1, (n, ACT_DIM))))
        every = np.concatenate(seen)
        policy.obs_mean[:] = torch.as_tensor(every.mean(0))
        policy.obs_std[:] = torch.as_tensor(every.std(0)).clamp_min(1e-2)

    def start(self) -> None:
        n = self.batch.n
        self.obs = self.batch.reset(self.rng.uniform(-1, 1, (n, 2)))
        self.age = np.zeros(n, dtype=int)
        self.ep_return, self.ep_goal = np.zeros(n), np.zeros(n)

    def critic_input(self) -> np.ndarray:
        """The critic's input (n, 46): the observation and the episode's elapsed share."""
        return np.concatenate([self.obs, (self.age / self.cfg.episode_steps)[:, None]], 1).astype(np.float32)

    @torch.no_grad()
    def segment(self, policy: GaussianPolicy) -> dict[str, np.ndarray]:
        """``cfg.segment`` control steps of every simulation: critic inputs (S, n, 46), actions (S, n, 24), their
        log densities, scaled rewards and episode ends (S, n)."""
        cfg, n = self.cfg, self.batch.n
        x = np.zeros((cfg.segment, n, OBS_DIM + 1), np.float32)
        actions = np.zeros((cfg.segment, n, ACT_DIM), np.float32)
        logp = np.zeros((cfg.segment, n), np.float32)
        rewards, done = np.zeros((cfg.segment, n)), np.zeros((cfg.segment, n), dtype=bool)
        for t in range(cfg.segment):
            x[t] = self.critic_input()
            o = torch.as_tensor(self.obs, dtype=torch.float32)
            m = policy.mean(o)
            a = m + policy.log_std.exp() * torch.randn(m.shape, generator=self.noise)
            actions[t], logp[t] = a.numpy(), policy.log_prob(o, a).numpy()
            self.obs = self.batch.step(actions[t])
            r, achieved = pen_reward(self.obs)
            self.age += 1
            self.ep_return += r
            self.ep_goal += achieved
            rewards[t] = cfg.reward_scale * r
            done[t] = dropped(self.obs) | (self.age >= cfg.episode_steps)
            for i in np.flatnonzero(done[t]):
                self.finished.append((self.ep_return[i], self.ep_goal[i]))
                self.ep_return[i] = self.ep_goal[i] = self.age[i] = 0
                self.batch.reset_one(i, self.rng.uniform(-1, 1, 2))
            if done[t].any():
                self.obs = self.batch.observe()
        return {"x": x, "actions": actions, "logp": logp, "rewards": rewards, "done": done}

    def recent(self) -> dict[str, float]:
        """The mean return and the success (steps rule) of the last 200 episodes that ended."""
        last = np.array(self.finished[-200:]).reshape(-1, 2)
        if not len(last):
            return {"episode_return": 0.0, "train_success": 0.0}
        return {
            "episode_return": float(last[:, 0].mean()),
            "train_success": float((last[:, 1] > task_spec("pen").success_steps).mean()),
        }


def _update(
    policy: GaussianPolicy,
    critic: nn.Module,
    opt: torch.optim.Optimizer,
    seg: dict[str, np.ndarray],
    last: np.ndarray,
    cfg: PPOConfig,
    noise: torch.Generator,
) -> None:
    """PPO's clipped objective and the critic's squared error on one segment, ``cfg.epochs`` passes of
    minibatches (advantages normalised per minibatch)."""
    with torch.no_grad():
        values = critic(torch.as_tensor(seg["x"])).squeeze(-1).numpy()
    adv = _advantages(seg["rewards"], values, last, seg["done"], cfg)
    x = torch.as_tensor(seg["x"].reshape(-1, OBS_DIM + 1))
    actions, logp = torch.as_tensor(seg["actions"].reshape(-1, ACT_DIM)), torch.as_tensor(seg["logp"].reshape(-1))
    flat_adv = torch.as_tensor(adv.reshape(-1), dtype=torch.float32)
    returns = torch.as_tensor((adv + values).reshape(-1), dtype=torch.float32)
    params = [*policy.parameters(), *critic.parameters()]
    for _ in range(cfg.epochs):
        order = torch.randperm(len(x), generator=noise)
        for b in range(0, len(x), cfg.minibatch):
            i = order[b : b + cfg.minibatch]
            a_i = (flat_adv[i] - flat_adv[i].mean()) / (flat_adv[i].std() + 1e-8)
            ratio = torch.exp(policy.log_prob(x[i, :OBS_DIM], actions[i]) - logp[i])
            actor = -torch.min(ratio * a_i, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a_i).mean()
            critic_loss = ((critic(x[i]).squeeze(-1) - returns[i]) ** 2).mean()
            opt.zero_grad()
            (actor + 0.5 * critic_loss).backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            opt.step()


def train_expert(
    req: TrainExpertRequest, cfg: PPOConfig = PPOConfig(), progress: Progress | None = None
) -> tuple[GaussianPolicy, nn.Module, list[dict[str, float]]]:
    """PPO from scratch (or from ``req.init``); returns the policy and critic of the best evaluation (the later
    on a tie) and one metrics row per iteration."""
    say = progress or (lambda _m: None)
    torch.manual_seed(req.seed)
    rng = np.random.default_rng(req.seed)
    noise = torch.Generator().manual_seed(req.seed)
    policy, critic = GaussianPolicy(cfg.hidden, cfg.log_std), value_net()
    collector = _Collector(req, cfg, rng, noise)
    try:
        if req.init is not None:
            policy_w, critic_w = read_expert(req.init)
            policy.load_state_dict(policy_w)
            critic.load_state_dict(critic_w)
        else:
            collector.observation_scale(policy)
        opt = torch.optim.Adam([*policy.parameters(), *critic.parameters()], cfg.lr)
        collector.start()
        metrics: list[dict[str, float]] = []
        best, kept = -1.0, (policy.state_dict(), critic.state_dict())
        t0 = time.perf_counter()
        for it in range(1, req.iterations + 1):
            if req.anneal:
                for group in opt.param_groups:
                    group["lr"] = cfg.lr * (1.0 - (it - 1) / req.iterations)
            seg = collector.segment(policy)
            with torch.no_grad():
                last = critic(torch.as_tensor(collector.critic_input())).squeeze(-1).numpy()
            _update(policy, critic, opt, seg, last, cfg, noise)
            row = {"iteration": float(it), **collector.recent()}
            row.update(exploration_std=float(policy.log_std.detach().exp().mean()), seconds=time.perf_counter() - t0)
            line = (
                f"iteration {it}/{req.iterations}: return {row['episode_return']:.0f}, "
                f"training success {row['train_success']:.2f}"
            )
            if it % cfg.eval_every == 0 or it == req.iterations:
                steps, end, goal_steps = evaluate(policy, cfg.eval_episodes, threads=req.threads)
                row.update(eval_success_steps=steps, eval_success_end=end, eval_goal_steps=goal_steps)
                line += f"; evaluation {steps:.0%} (steps rule), {end:.0%} (end rule)"
                if steps >= best:
                    best = steps
                    kept = (copy.deepcopy(policy.state_dict()), copy.deepcopy(critic.state_dict()))
            metrics.append(row)
            say(line)
    finally:
        collector.batch.close()
    policy.load_state_dict(kept[0])
    critic.load_state_dict(kept[1])
    return policy, critic, metrics


def write_expert(path: Path, req: TrainExpertRequest, cfg: PPOConfig, force: bool, progress: Progress | None = None):
    """Train (unless ``path`` is up to date) and write the ``expert-policy`` artifact; the outcome's plan."""
    req.check()
    inputs = [artifact_input("init", open_artifact(req.init, EXPERT_POLICY))] if req.init is not None else []
    plan = plan_output(path, EXPERT_POLICY, {**recipe_params(req), "ppo": asdict(cfg)}, inputs, force)
    if plan.up_to_date:
        return plan
    policy, critic, metrics = train_expert(req, cfg, progress)
    with ArtifactWriter(plan) as w:
        for group, model in (("weights", policy), ("critic", critic)):
            w.arrays(group, {n: t.detach().cpu().numpy() for n, t in model.state_dict().items()})
        keys = sorted({k for row in metrics for k in row})
        w.arrays("metrics", {k: np.array([row.get(k, np.nan) for row in metrics]) for k in keys})
        w.attrs(task=req.task, hidden=cfg.hidden, obs_dim=OBS_DIM, act_dim=ACT_DIM)
    return plan


def _tensors(art: Any, group: str) -> dict[str, torch.Tensor]:
    """The tensors under ``group`` of an opened artifact (checked: one line on a bad one)."""
    return {k: torch.as_tensor(v) for k, v in art.read_group(group).items()}


def read_expert(path: Path | str) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The policy's and the critic's tensors of an ``expert-policy`` artifact."""
    art = open_artifact(path, EXPERT_POLICY)
    return _tensors(art, "weights"), _tensors(art, "critic")


def load_expert_policy(path: Path | str) -> GaussianPolicy:
    """The trained policy of an ``expert-policy`` artifact."""
    art = open_artifact(path, EXPERT_POLICY)
    policy = GaussianPolicy(int(art.attrs["hidden"]))
    try:
        policy.load_state_dict(_tensors(art, "weights"))
    except RuntimeError as exc:
        raise PdxError(f"{path}: the weights do not fit Pen's expert policy ({str(exc).splitlines()[0]})") from None
    policy.eval()
    return policy
