"""Privileged-state experts: they read simulator state and return joint targets for ``SimRobot.step``
(Relocate, Door, Hammer: scripted phases; Pen: a policy trained by PPO, ``sim/expert_policy.py``; also Pen's
former expert, sampling MPC on copies of the simulator state with the episode planned ahead by backtracking,
whose demonstrations no policy learns: docs/sim.md).

An expert is stateful per episode: ``reset(robot)`` after the robot's reset, then ``act(robot)``
once per control step. Phases are timed in control steps (100 Hz). Measured success rates:
``benchmarks/sim_experts.py`` (docs/sim.md).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.geometry.rotations import axis_rotations, rotvec_to_matrix
from pipelines.sim.robot import SimRobot
from pipelines.sim.sampling_mpc import SamplingConfig, SamplingPlanner, SearchConfig, search_episode

FINGERS = ("FF", "MF", "RF", "LF")


def smoothstep(s: float) -> float:
    """0 → 1 with zero slope at both ends, for s clipped to [0, 1]."""
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


def rot_z(angle: float) -> np.ndarray:
    """Rotation (3, 3) about the world z axis by ``angle`` rad."""
    return rotvec_to_matrix(np.array([0.0, 0.0, angle]))


def rot_y(angle: float) -> np.ndarray:
    """Rotation (3, 3) about the world y axis by ``angle`` rad."""
    return rotvec_to_matrix(np.array([0.0, angle, 0.0]))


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


class DoorExpert:
    """Door: grip the lever, turn it with the forearm roll until the latch is free, pull along the
    door's arc, then let go (fingers open, hand lifted 30 cm off the lever), go round the door's free
    edge and push it open from behind.

    The forearm's yaw (``ARRy``, ±0.75 rad) cannot follow the lever past about 1.05 rad, so the pull
    stops at 0.8 rad and the rest is a push with the back of the hand; without the lift the hand drags
    the lever as it leaves and the door swings back (11/30 instead of 30/30). After the release every target
    is set in the door's own frame from the hinge angle measured at that step, so the path round the
    edge moves with the door however it swings. Door frame: ``u`` metres along the panel from the
    hinge towards the free edge, ``n`` metres off its plane (negative: the robot's side, where the
    lever is), ``z`` metres above the hinge's anchor."""

    REACH_STEPS, GRIP_STEPS, TURN_STEPS, PULL_UNTIL = 30, 45, 65, 150  # phase ends, control steps
    APPROACH_M = np.array([0.0, -0.06, 0.03])  # start of the reach, relative to the grip point
    GRIP_OFFSET_M = np.array([-0.04, -0.02, -0.01])  # grip point relative to the lever's site (4 cm nearer its axis)
    LATCH_TURN = 1.6  # rad; the latch frees past about 1.2
    PULL_LEAD = 0.3  # rad the pull target leads the measured hinge angle
    RELEASE_AT = 0.8  # rad of the hinge where the fingers open
    EDGE_U_M, BEHIND_N_M, PUSH_U_M = 0.62, 0.16, 0.45  # past the edge (0.5 m), behind the panel, push point
    AROUND_STEPS = (8, 10, 10)  # release point → past the edge → behind it → onto the push point
    LIFT_M = 0.3  # the release point is raised by this much, metres
    PUSH_LEAD, PUSH_STEPS, HINGE_MAX = 0.2, 10, 1.6

    def reset(self, robot: SimRobot) -> None:
        mj, m, d = robot.mujoco, robot.model, robot.data
        self.site = robot.site_id("S_grasp")
        self.grip = d.site_xpos[robot.sim.handle_site_id] + self.GRIP_OFFSET_M
        hinge = mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "door_hinge")
        latch = mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "latch")
        self.hinge_adr = int(m.jnt_qposadr[hinge])
        self.hinge = d.xanchor[hinge].copy()
        self.latch_axis = d.xanchor[latch].copy()
        self.ik_joints = tuple(j for j in robot.spec.arm_gains if j != "ARRz")  # the roll turns the lever
        self.ik_index = [robot.joint_names.index(j) for j in self.ik_joints]
        self.roll = robot.joint_names.index("ARRz")
        self.turned = self.latch_axis + rot_y(self.LATCH_TURN) @ (self.grip - self.latch_axis)
        self.release: tuple[int, np.ndarray] | None = None
        self.t = 0

    def door_point(self, angle: float, u: float, n: float, z: float) -> np.ndarray:
        """World position (3,) of door-frame point (u, n, z) m with the hinge at ``angle`` rad."""
        return self.hinge + rot_z(angle) @ np.array([-u, n, 0.0]) + np.array([0.0, 0.0, z])

    def in_door_frame(self, angle: float, p: np.ndarray) -> np.ndarray:
        """Door-frame (u, n, z) m of world point ``p`` (3,) with the hinge at ``angle`` rad."""
        v = rot_z(-angle) @ (p - self.hinge)
        return np.array([-v[0], v[1], v[2]])

    def _after_release(self, angle: float) -> np.ndarray:
        start, p = self.release
        k, p = self.t - start, p + np.array([0.0, 0.0, self.LIFT_M])
        edge = np.array([self.EDGE_U_M, p[1], p[2]])
        behind = np.array([self.EDGE_U_M, self.BEHIND_N_M, p[2]])
        push = np.array([self.PUSH_U_M, self.BEHIND_N_M, p[2]])
        for a, b, n in zip((p, edge, behind), (edge, behind, push), self.AROUND_STEPS, strict=True):
            if k < n:
                return self.door_point(angle, *(a + smoothstep(k / n) * (b - a)))
            k -= n
        onto = push - np.array([0.0, self.BEHIND_N_M, 0.0]) * smoothstep(k / self.PUSH_STEPS)
        return self.door_point(min(angle + self.PUSH_LEAD, self.HINGE_MAX), *onto)

    def act(self, robot: SimRobot) -> np.ndarray:
        t, angle = self.t, float(robot.data.qpos[self.hinge_adr])
        close, roll = 1.0, self.LATCH_TURN
        if self.release is None and t >= self.TURN_STEPS and (angle >= self.RELEASE_AT or t >= self.PULL_UNTIL):
            self.release = (t, self.in_door_frame(angle, robot.data.site_xpos[self.site].copy()))
        if t < self.REACH_STEPS:
            goal, close, roll = self.grip + self.APPROACH_M * (1 - smoothstep(t / self.REACH_STEPS)), 0.0, 0.0
        elif t < self.GRIP_STEPS:
            goal, close, roll = self.grip, (t - self.REACH_STEPS) / (self.GRIP_STEPS - self.REACH_STEPS), 0.0
        elif t < self.TURN_STEPS:
            roll = self.LATCH_TURN * smoothstep((t - self.GRIP_STEPS) / (self.TURN_STEPS - self.GRIP_STEPS))
            goal = self.latch_axis + rot_y(roll) @ (self.grip - self.latch_axis)
        elif self.release is None:
            goal = self.hinge + rot_z(angle + self.PULL_LEAD) @ (self.turned - self.hinge)
        else:
            goal, close = self._after_release(angle), 0.0
        self.t += 1
        q = np.zeros(len(robot.joint_names))
        q[self.ik_index] = robot.reach(self.site, goal, self.ik_joints)
        q[self.roll] = roll
        for name, value in hand_targets(robot.joint_names, close).items():
            q[robot.joint_names.index(name)] = value
        return q


class HammerExpert:
    """Hammer: lower the palm onto the handle (the hammer lies under it), close a power grasp, lift and
    turn the held hammer until its striking face is 4 cm in front of the nail head, then swing the
    forearm's yaw (``ARRy``) to its limit and back, every 14 steps, until the episode ends.

    Only two arm joints exist (``ARRx`` pitches the forearm, ``ARRy`` yaws it); the nail sits near the
    edge of what the held hammer can reach, so the aim solves position IK of the hammer's face
    (its ``tool`` site, held where the palm's frame last saw it) over both arm joints and both wrist
    joints. The grip is re-measured every 5 steps while the hand lifts, so a hammer that droops in
    the hand is still aimed at the nail. The swing is a fixed joint motion, not IK: the strike must
    pass through the nail, which no reachable target does."""

    REACH_STEPS, GRIP_STEPS, AIM_STEPS, SWING_PERIOD = 25, 50, 90, 14  # phase ends / period, control steps
    GRIP_PITCH = 0.34  # rad of ARRx while gripping: past the joint's 0.25 limit, so the servo presses the palm down
    GRIP_FLEX = 0.4  # rad of wrist flexion (WRJ0) while gripping
    CLOSE, THUMB_ROTATION, THUMB_FLEX = 1.0, 0.3, 0.8  # the grip: closure, THJ4 and THJ3 (rad)
    STANDOFF_M = 0.04  # the face's aim point, metres out from the nail head along the nail
    REGRIP_EVERY = 5  # control steps between re-measurements of the grip while aiming
    AIM_JOINTS = ("ARRx", "ARRy", "WRJ1", "WRJ0")

    def reset(self, robot: SimRobot) -> None:
        mj, m, d = robot.mujoco, robot.model, robot.data
        self.tool = robot.site_id("tool")
        self.palm = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "palm"))
        nail = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "nail"))
        head = d.site_xpos[robot.site_id("S_target")]
        self.aim = head + self.STANDOFF_M * d.xmat[nail].reshape(3, 3)[:, 2]  # the nail's axis points out
        self.index = [robot.joint_names.index(j) for j in self.AIM_JOINTS]
        self.yaw = robot.joint_names.index("ARRy")
        self.yaw_limit = float(robot.lo[self.yaw])
        self.grip = np.zeros(len(self.AIM_JOINTS))
        self.grip[[0, 3]] = self.GRIP_PITCH, self.GRIP_FLEX
        self.aimed = self.grip.copy()
        self.t = 0

    def _held_face(self, robot: SimRobot) -> np.ndarray:
        """Where the hammer's face is in the palm's frame now (3,), metres."""
        d = robot.data
        return d.xmat[self.palm].reshape(3, 3).T @ (d.site_xpos[self.tool] - d.xpos[self.palm])

    def act(self, robot: SimRobot) -> np.ndarray:
        t = self.t
        arm, close = self.grip.copy(), self.CLOSE
        if t < self.REACH_STEPS:
            arm[0] *= smoothstep(t / self.REACH_STEPS)
            close = 0.0
        elif t < self.GRIP_STEPS:
            close *= (t - self.REACH_STEPS) / (self.GRIP_STEPS - self.REACH_STEPS)
        elif t < self.AIM_STEPS:
            if (t - self.GRIP_STEPS) % self.REGRIP_EVERY == 0:
                face = self._held_face(robot)
                self.aimed = robot.reach_point(self.palm, face, self.aim, self.AIM_JOINTS, start=self.grip)
            arm += (self.aimed - self.grip) * smoothstep((t - self.GRIP_STEPS) / (self.AIM_STEPS - self.GRIP_STEPS))
        else:
            k, half = (t - self.AIM_STEPS) % self.SWING_PERIOD, self.SWING_PERIOD // 2
            s = smoothstep(k / half) if k < half else 1.0 - smoothstep((k - half) / half)
            arm = self.aimed.copy()
            arm[1] += s * (self.yaw_limit - self.aimed[1])
        self.t += 1
        q = np.zeros(len(robot.joint_names))
        q[self.index] = arm
        for name, value in hand_targets(robot.joint_names, close, self.THUMB_ROTATION).items():
            q[robot.joint_names.index(name)] = value
        q[robot.joint_names.index("THJ3")] = self.THUMB_FLEX * close / self.CLOSE
        return q


class FreeBodyPose:
    """Position and one axis of a body on six chained joints (slides along, then hinges about, the body's
    own x, y, z; Adroit's objects), computed from qpos for many states at once."""

    JOINTS = ("OBJTx", "OBJTy", "OBJTz", "OBJRx", "OBJRy", "OBJRz")

    def __init__(self, robot: SimRobot, body: str) -> None:
        mj, m = robot.mujoco, robot.model
        b = int(mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, body))
        self.adr = [int(m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, j)]) for j in self.JOINTS]
        rot = np.zeros(9)
        mj.mju_quat2Mat(rot, m.body_quat[b])
        self.rest, self.origin = rot.reshape(3, 3), m.body_pos[b].copy()

    def __call__(self, qpos: np.ndarray, axis: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """World position (..., 3) metres and the body's ``axis`` in the world (..., 3) for qpos (..., nq)."""
        slide, hinge = qpos[..., self.adr[:3]], qpos[..., self.adr[3:]]
        rot = self.rest @ axis_rotations(0, hinge[..., 0]) @ axis_rotations(1, hinge[..., 1])
        rot = rot @ axis_rotations(2, hinge[..., 2])
        return self.origin + slide @ self.rest.T, rot[..., :, axis]


class PenPlannerExpert:
    """Pen: predictive-sampling MPC (:mod:`pipelines.sim.sampling_mpc`) over the wrist and finger targets,
    privileged: it plans on copies of the full simulator state. The cost of a rollout, summed over its
    control steps: ``10 · |pen − goal ball centre| − ORIENTATION_WEIGHT · (pen axis · target axis) +
    5 · [pen below 7.5 cm]`` (the environment's success is the pen within 7.5 cm of that centre and the
    axes' dot product above 0.95; below 7.5 cm the pen has fallen).

    At ``reset`` the whole episode is planned ahead on a scratch copy with backtracking (``search_episode``):
    the pen more than ``LOST_M`` from the goal centre, or an episode that ends without the goal held on
    more than the task's success steps and at its last step, sends the planner back to an earlier
    checkpoint. ``act`` replays the found controls while the robot's state is the planned one; once it
    differs (``pdx sim record --noise`` perturbs what is executed) the MPC plans closed loop from there,
    the rest of the plan as its nominal."""

    CONFIG = SamplingConfig(samples=24, horizon=24, knots=4, sigma=0.3, replan_every=2)
    SEARCH = SearchConfig(segment=10, back=2, retries=3, budget=8.0)
    DISTANCE_WEIGHT, ORIENTATION_WEIGHT, DROP_COST, DROP_Z_M = 10.0, 1.0, 5.0, 0.075
    GOAL_M, GOAL_DOT = 0.075, 0.95  # the environment's success: pen within 7.5 cm, axes' dot product above
    LOST_M = 0.05  # pen this far from the goal centre: the search returns to a checkpoint
    THREADS = 1  # rollout threads; recordings run several experts at once (``pdx sim record --workers``)

    def reset(self, robot: SimRobot) -> None:
        sim, d = robot.sim, robot.data
        self.planner = SamplingPlanner(robot.mujoco, robot.model, int(sim.frame_skip), self.CONFIG, self.THREADS)
        self.planner.reset(d.ctrl.copy())
        self.pose = FreeBodyPose(robot, "Object")
        self.goal = d.site_xpos[sim.eps_ball_site_id].copy()
        axis = d.site_xpos[sim.tar_t_site_id] - d.site_xpos[sim.tar_b_site_id]
        self.target_axis = axis / np.linalg.norm(axis)
        seed, steps = robot.seed, robot.spec.episode_steps

        def check(data: Any) -> tuple[bool, bool]:
            distance = np.linalg.norm(data.xpos[sim.obj_body_id] - self.goal)
            pen = data.site_xpos[sim.obj_t_site_id] - data.site_xpos[sim.obj_b_site_id]
            aligned = pen @ self.target_axis / np.linalg.norm(pen) > self.GOAL_DOT
            return bool(distance < self.GOAL_M and aligned), bool(distance > self.LOST_M)

        def accept(achieved: np.ndarray) -> bool:
            return bool(achieved[-1] and achieved.sum() > robot.spec.success_steps)

        # the planner's noise is seeded by the episode's seed (and the return count): a recording is reproducible
        self.plan = search_episode(
            self.planner,
            d,
            steps,
            robot.simulate,
            self.cost,
            check,
            accept,
            lambda k: np.random.default_rng([seed, k]),
            self.SEARCH,
        )
        self.t, self.replaying = 0, True
        self.rng = np.random.default_rng([seed, self.plan.returns + 1])

    def cost(self, qpos: np.ndarray) -> np.ndarray:
        """Cost (S,) of S rollouts from their qpos (S, H, nq) after each control step."""
        position, axis = self.pose(qpos)
        cost = self.DISTANCE_WEIGHT * np.linalg.norm(position - self.goal, axis=-1)
        cost -= self.ORIENTATION_WEIGHT * (axis @ self.target_axis)
        cost += self.DROP_COST * (position[..., 2] < self.DROP_Z_M)
        return cost.sum(axis=1)

    def act(self, robot: SimRobot) -> np.ndarray:
        t, self.t = self.t, self.t + 1  # the episode's control step; the plan covers all of them
        if self.replaying and t > 0 and not np.allclose(robot.data.qpos, self.plan.qpos[t - 1], rtol=0, atol=1e-9):
            self.replaying = False
            self.planner.reset(self.plan.controls[t:])
        if self.replaying:
            return self.plan.controls[t].copy()
        return self.planner.plan(robot.data, self.cost, self.rng)


SHIPPED_PEN_POLICY = Path(__file__).with_name("pen-expert.zarr")  # made by pdx sim train-expert pen (docs/sim.md)


@cache
def _policy(path: Path) -> Any:
    from pipelines.sim.expert_policy import load_expert_policy

    return load_expert_policy(path)


class PenExpert:
    """Pen: a feedback law, the mean action of a policy trained by PPO on the environment's dense reward
    (``pdx sim train-expert pen``; by default the one shipped with pdx, ``SHIPPED_PEN_POLICY``). It reads the
    environment's privileged observation (joint angles, the pen's pose and velocity, the target's axis)."""

    def __init__(self, policy: Path | None = None) -> None:
        self.path = Path(policy) if policy is not None else SHIPPED_PEN_POLICY

    def reset(self, robot: SimRobot) -> None:
        self.policy = _policy(self.path)

    def act(self, robot: SimRobot) -> np.ndarray:
        from pipelines.sim.pen_batch import targets_from_action

        return targets_from_action(robot.sim, self.policy.act(robot.sim._get_obs()))


EXPERTS = {"relocate": RelocateExpert, "door": DoorExpert, "hammer": HammerExpert, "pen": PenExpert}


def make_expert(task: str, policy: Path | None = None) -> Any:
    """A fresh expert of ``task``; ``policy``: another expert-policy artifact for a task whose expert is trained."""
    return EXPERTS[task](policy) if policy is not None else EXPERTS[task]()
