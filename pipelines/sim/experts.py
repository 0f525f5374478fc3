"""Privileged-state scripted experts: they read simulator state and return joint targets for ``SimRobot.step``.

An expert is stateful per episode: ``reset(robot)`` after the robot's reset, then ``act(robot)``
once per control step. Phases are timed in control steps (100 Hz). Measured success rates:
``benchmarks/sim_experts.py`` (docs/sim.md).
"""

from __future__ import annotations

import numpy as np

from pipelines.sim.robot import SimRobot

FINGERS = ("FF", "MF", "RF", "LF")


def smoothstep(s: float) -> float:
    """0 → 1 with zero slope at both ends, for s clipped to [0, 1]."""
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


def hand_targets(names: list[str], close: float, thumb_rotation: float = 0.8) -> dict[str, float]:
    """Finger joint targets (rad) of a power grasp closed by ``close`` ∈ [0, 1]; the thumb opposed."""
    g: dict[str, float] = {}
    for f in FINGERS:
        g[f + "J2"], g[f + "J1"], g[f + "J0"] = 1.2 * close, 1.3 * close, 1.0 * close
    g.update(THJ4=thumb_rotation, THJ3=1.1 * close, THJ2=0.1 * close, THJ1=0.3 * close, THJ0=-0.5 * close)
    return {n: v for n, v in g.items() if n in names}


class RelocateExpert:
    """Relocate: hover 12 cm above the ball, descend so the grasp point sits 3 cm behind and 1 cm below
    the ball centre (the hand pitches forward over it), close a power grasp, carry on a straight line
    with a 5 cm upward arc to the target, hold."""

    HOVER_STEPS, DESCEND_STEPS, CLOSE_STEPS, CLOSE_RAMP, CARRY_STEPS = 40, 70, 95, 15, 60
    HOVER_M = 0.12
    GRASP_OFFSET_M = np.array([0.0, -0.03, -0.01])
    ARC_M = 0.05

    def reset(self, robot: SimRobot) -> None:
        sim = robot.sim
        self.site = robot.site_id("S_grasp")
        self.ball = robot.data.xpos[sim.obj_body_id].copy()
        self.target = robot.data.site_xpos[sim.target_obj_site_id].copy()
        self.t = 0

    def act(self, robot: SimRobot) -> np.ndarray:
        t, grasp = self.t, self.ball + self.GRASP_OFFSET_M
        if t < self.HOVER_STEPS:
            goal, close = self.ball + np.array([0.0, 0.0, self.HOVER_M]), 0.0
        elif t < self.DESCEND_STEPS:
            goal, close = grasp, 0.0
        elif t < self.CLOSE_STEPS:
            goal, close = grasp, min(1.0, (t - self.DESCEND_STEPS) / self.CLOSE_RAMP)
        else:
            s = smoothstep((t - self.CLOSE_STEPS) / self.CARRY_STEPS)
            goal = grasp + s * (self.target - self.ball) + np.array([0.0, 0.0, self.ARC_M * np.sin(np.pi * s)])
            close = 1.0
        self.t += 1
        q = np.zeros(len(robot.joint_names))
        q[robot.arm] = robot.reach(self.site, goal)
        for name, value in hand_targets(robot.joint_names, close).items():
            q[robot.joint_names.index(name)] = value
        return q


EXPERTS = {"relocate": RelocateExpert}
