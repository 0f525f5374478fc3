"""Success rate and speed of the scripted experts (docs/sim.md): each task's expert from ``env.reset(seed)``
for seeds S..S+N-1 (S = ``--first-seed``, 0 by default; seeds an expert was not tuned on are fresh), scored
by both success rules.

    python benchmarks/sim_experts.py [--episodes 100] [--first-seed 100] [--tasks relocate] [--noise 0 0.01 0.02]
    python benchmarks/sim_experts.py --tasks pen --episodes 100 --first-seed 100 [--expert-policy runs/pen-expert.zarr]
    python benchmarks/sim_experts.py --tasks pen --pen-planner --episodes 8 --first-seed 100 --smooth 1 2 4

Prints one line per task and noise level: success under the ``steps`` rule (goal achieved on more
than 25 steps, mj_envs / VRL3) and the ``end`` rule (achieved after the last step, DP3), mean goal
steps, seconds per episode. ``--noise`` levels (rad) perturb the executed arm targets as ``pdx sim
record --noise`` does: how wide the expert's tube of success is. An expert below 80 % is not used
for training (``pdx sim record`` refuses one that solves fewer than half of its tries).

Pen's expert is the policy pdx ships (``--expert-policy``: another ``pdx sim train-expert`` artifact);
``--pen-planner`` runs its former expert, the sampling planner that searches its episode ahead instead.
``--smooth`` (experts that plan their episode ahead, the planner): each episode's planned controls are also
replayed open loop after a Gaussian smoothing over time of each standard deviation given (control steps),
and the success of those replays printed, with the mean step-to-step change of the controls: how much of
the plan's motion a policy that does not reproduce it exactly could leave out.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d

from pipelines.sim.experts import EXPERTS, PenPlannerExpert, make_expert
from pipelines.sim.record import Rollout, expert_rollout
from pipelines.sim.robot import SimRobot
from pipelines.sim.tasks import task_spec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--tasks", nargs="+", default=sorted(EXPERTS))
    ap.add_argument("--noise", nargs="+", type=float, default=[0.0])
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--smooth", nargs="+", type=float, default=[], metavar="STEPS")
    ap.add_argument("--expert-policy", type=Path, default=None, help="Pen: an expert-policy artifact")
    ap.add_argument("--pen-planner", action="store_true", help="Pen: the sampling planner instead of the policy")
    args = ap.parse_args()
    for task in args.tasks:
        spec = task_spec(task)
        planner = task == "pen" and args.pen_planner
        expert = PenPlannerExpert() if planner else make_expert(task, args.expert_policy if task == "pen" else None)
        robot = SimRobot(spec)
        for noise in args.noise:
            start = time.perf_counter()
            runs = [
                expert_rollout(robot, expert, seed, noise)
                for seed in range(args.first_seed, args.first_seed + args.episodes)
            ]
            seconds = (time.perf_counter() - start) / args.episodes
            steps = np.mean([r.success("steps", spec) for r in runs])
            end = np.mean([r.success("end", spec) for r in runs])
            goal = np.mean([r.achieved.sum() for r in runs])
            print(
                f"{task}, noise {noise:g} rad: success {steps:.0%} (steps rule) / {end:.0%} (end rule) over "
                f"{args.episodes} episodes from seed {args.first_seed}, {goal:.0f} goal steps of "
                f"{spec.episode_steps} on average, "
                f"{seconds:.2f} s per episode"
            )
        if args.smooth:
            smoothed_replays(robot, expert, range(args.first_seed, args.first_seed + args.episodes), args.smooth)
        robot.close()


def smoothed_replays(robot: SimRobot, expert: object, seeds: range, widths: list[float]) -> None:
    """Print, per smoothing width (control steps), the success of the planned controls replayed smoothed."""
    if not hasattr(expert, "plan"):
        raise SystemExit(f"--smooth: the {robot.spec.name} expert does not plan its episode ahead")
    spec, solved = robot.spec, {w: [] for w in [0.0, *widths]}
    change = {w: [] for w in solved}
    for seed in seeds:
        robot.reset(seed)
        expert.reset(robot)
        for width in solved:
            controls = expert.plan.controls
            if width:
                controls = gaussian_filter1d(controls, width, axis=0, mode="nearest")
            robot.reset(seed)
            achieved = np.array([robot.step(u) for u in controls])
            solved[width].append(
                Rollout(controls, controls, np.zeros((len(controls), 1, 4, 4)), achieved).success("steps", spec)
            )
            change[width].append(np.abs(np.diff(controls, axis=0)).mean())
    for width in solved:
        print(
            f"{spec.name}, plan smoothed over {width:g} control steps: {np.mean(solved[width]):.0%} (steps rule) of "
            f"{len(seeds)} episodes replayed open loop, mean control change {np.mean(change[width]):.4f} per step"
        )


if __name__ == "__main__":
    main()
