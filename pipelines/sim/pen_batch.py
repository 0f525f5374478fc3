"""Many Adroit Pen simulations stepped together, for training Pen's expert policy (``sim/expert_policy.py``).

Each simulation is the environment's own physics (``AdroitHandPen-v1``: its model, its actuator scaling, 5
simulator steps per control step of 0.01 s) on a model copy of its own, since the target pen's orientation —
the goal, drawn at every reset — lives in the model. The observation and the dense reward are the
environment's (``pen_observation``, ``pen_reward``), so a policy trained here runs unchanged on the
environment (``robot.sim._get_obs()``). Positions in metres, world frame (= the robot's base frame).
"""

from __future__ import annotations

import copy
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from pipelines.sim.tasks import make_env, task_spec

OBS_DIM = 45  # 24 hand joints, pen position (3), pen velocities (6), pen axis, target axis, their differences
ACT_DIM = 24  # wrist and finger position servos, normalised to [-1, 1] by the actuators' ranges
GOAL_M, GOAL_DOT, DROP_Z_M = 0.075, 0.95, 0.075  # the environment's success and drop thresholds
_POSITION, _AXIS, _TARGET_AXIS, _OFFSET = slice(24, 27), slice(33, 36), slice(36, 39), slice(39, 42)


def pen_reward(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The environment's dense reward (N,) and whether the goal is achieved (N,) for observations (N, 45):
    ``-distance + axis similarity``, +10 within 7.5 cm and similarity above 0.9, +50 more above 0.95, -5 for a
    pen below 7.5 cm (dropped)."""
    distance = np.linalg.norm(obs[:, _OFFSET], axis=1)
    similarity = np.sum(obs[:, _AXIS] * obs[:, _TARGET_AXIS], axis=1)
    near = distance < GOAL_M
    achieved = near & (similarity > GOAL_DOT)
    reward = -distance + similarity + 10.0 * (near & (similarity > 0.9)) + 50.0 * achieved
    return reward - 5.0 * dropped(obs), achieved


def dropped(obs: np.ndarray) -> np.ndarray:
    """Whether the pen has fallen (N,): its centre below 7.5 cm."""
    return obs[:, _POSITION][:, 2] < DROP_Z_M


class PenBatch:
    """``n`` Pen simulations from the environment's initial state, stepped by ``threads`` threads (MuJoCo
    releases the GIL while it steps)."""

    def __init__(self, n: int, threads: int = 1) -> None:
        self.env = make_env(task_spec("pen")).unwrapped
        self.env.reset(seed=0)
        import mujoco
        from gymnasium_robotics.utils.rotations import euler2quat

        self.mujoco, self.euler2quat = mujoco, euler2quat
        e = self.env
        self.models = [copy.copy(e.model) for _ in range(n)]
        self.datas = [mujoco.MjData(m) for m in self.models]
        self.threads = threads
        self.pool = ThreadPoolExecutor(threads)
        self.act_mean, self.act_rng = e.act_mean.copy(), e.act_rng.copy()
        self.frame_skip = int(e.frame_skip)
        self.sites = (e.eps_ball_site_id, e.obj_t_site_id, e.obj_b_site_id, e.tar_t_site_id, e.tar_b_site_id)
        self.body, self.target_body = e.obj_body_id, e.target_obj_body_id
        self.pen_length = float(e.pen_length)

    @property
    def n(self) -> int:
        return len(self.datas)

    def reset_one(self, i: int, goal: np.ndarray) -> None:
        """Simulation ``i`` back to the initial state with the target at Euler angles ``goal`` (x, y) rad."""
        m, d, e = self.models[i], self.datas[i], self.env
        m.body_quat[self.target_body] = self.euler2quat(np.array([goal[0], goal[1], 0.0]))
        self.mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = e.init_qpos, e.init_qvel
        self.mujoco.mj_forward(m, d)

    def reset(self, goals: np.ndarray) -> np.ndarray:
        """Every simulation from the initial state with its goal (n, 2) rad; the observations (n, 45)."""
        for i, goal in enumerate(goals):
            self.reset_one(i, goal)
        return self.observe()

    def observe(self) -> np.ndarray:
        """The environment's observation of every simulation (n, 45)."""
        out = np.empty((self.n, OBS_DIM))
        ball, top, bottom, target_top, target_bottom = self.sites
        for i, d in enumerate(self.datas):
            position, goal = d.xpos[self.body], d.site_xpos[ball]
            axis = (d.site_xpos[top] - d.site_xpos[bottom]) / self.pen_length
            target = (d.site_xpos[target_top] - d.site_xpos[target_bottom]) / self.pen_length
            out[i] = np.concatenate([d.qpos[:-6], position, d.qvel[-6:], axis, target, position - goal, axis - target])
        return out

    def _step_share(self, k: int, ctrl: np.ndarray) -> None:
        for i in range(k, self.n, self.threads):
            d = self.datas[i]
            d.ctrl[:] = ctrl[i]
            self.mujoco.mj_step(self.models[i], d, nstep=self.frame_skip)

    def step(self, actions: np.ndarray) -> np.ndarray:
        """One control step of every simulation with normalised ``actions`` (n, 24) (clipped to [-1, 1]); the
        observations after it (n, 45)."""
        ctrl = self.act_mean + np.clip(actions, -1.0, 1.0) * self.act_rng
        list(self.pool.map(lambda k: self._step_share(k, ctrl), range(self.threads)))
        return self.observe()

    def close(self) -> None:
        self.pool.shutdown()
        self.env.close()


def targets_from_action(sim: Any, action: np.ndarray) -> np.ndarray:
    """Joint targets (24,) rad for ``SimRobot.step`` from a normalised action: Pen's actuators are position
    servos, so the target is the control ``act_mean + action · act_rng``."""
    return sim.act_mean + np.clip(action, -1.0, 1.0) * sim.act_rng
