"""Success rate and speed of the scripted experts (docs/sim.md): each task's expert from ``env.reset(seed)``
for seeds 0..N-1, scored by both success rules.

    python benchmarks/sim_experts.py [--episodes 100] [--tasks relocate]

Prints one line per task: success under the ``steps`` rule (goal achieved on more than 25 steps,
mj_envs / VRL3) and the ``end`` rule (achieved after the last step, DP3), mean goal steps, seconds
per episode. An expert below 80 % is not used for training (``pdx sim record`` refuses one that
solves fewer than half of its tries).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipelines.sim.experts import EXPERTS
from pipelines.sim.record import expert_rollout
from pipelines.sim.robot import SimRobot
from pipelines.sim.tasks import task_spec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--tasks", nargs="+", default=sorted(EXPERTS))
    args = ap.parse_args()
    for task in args.tasks:
        spec = task_spec(task)
        robot, expert = SimRobot(spec), EXPERTS[task]()
        start = time.perf_counter()
        runs = [expert_rollout(robot, expert, seed) for seed in range(args.episodes)]
        seconds = (time.perf_counter() - start) / args.episodes
        robot.close()
        steps = np.mean([r.success("steps", spec) for r in runs])
        end = np.mean([r.success("end", spec) for r in runs])
        goal = np.mean([r.achieved.sum() for r in runs])
        print(f"{task}: success {steps:.0%} (steps rule) / {end:.0%} (end rule) over {args.episodes} episodes, "
              f"{goal:.0f} goal steps of {spec.episode_steps} on average, {seconds:.2f} s per episode")


if __name__ == "__main__":
    main()
