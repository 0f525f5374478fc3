"""The simulated robot: an Adroit environment behind pdx's joint servo.

``step(targets)`` takes joint position targets (rad or m, one per actuated joint, in
``joint_names`` order): the arm joints go through the gravity-compensated PD servo
(``servo.servo_ctrl``), the wrist and finger actuators are position servos already and get the
target as their control. Everything reaches the simulator through ``env.step`` (normalised
controls). ``observe()`` returns the joint positions and the tracked objects' poses (world = robot
base frame, metres).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipelines.errors import PdxError
from pipelines.sim.scene_camera import SceneCamera, SceneCameraSetup, scene_setup
from pipelines.sim.servo import position_ik, servo_ctrl
from pipelines.sim.tasks import TaskSpec, make_env, simulator


@dataclass(frozen=True)
class Observation:
    joint_pos: np.ndarray  # (J,) rad or m
    object_pose: np.ndarray  # (O, 4, 4) T_base_obj, metres


class SimRobot:
    """One environment of a task, its joint servo and an IK helper for the experts."""

    def __init__(self, spec: TaskSpec, render: bool = False) -> None:
        self.mujoco, _ = simulator()
        self.spec = spec
        self.env = make_env(spec, render)
        self.sim = self.env.unwrapped
        m = self.model
        mj = self.mujoco
        name = lambda kind, i: mj.mj_id2name(m, kind, i)  # noqa: E731
        joints = [int(m.actuator_trnid[a, 0]) for a in range(m.nu)]
        self.joint_names = [name(mj.mjtObj.mjOBJ_JOINT, j) for j in joints]
        self.qadr = np.array([m.jnt_qposadr[j] for j in joints])
        self.dofadr = np.array([m.jnt_dofadr[j] for j in joints])
        self.lo, self.hi = m.jnt_range[joints].T.copy()
        self.arm = np.array([self.joint_names.index(j) for j in spec.arm_gains], dtype=int)
        # what recording noise perturbs: the arm's targets, or every target of a hand without an arm (Pen)
        self.perturbed = self.arm if len(self.arm) else np.arange(len(self.joint_names))
        self.kp = np.array([g[0] for g in spec.arm_gains.values()])
        self.kd = np.array([g[1] for g in spec.arm_gains.values()])
        self.object_ids = self._ids(mj.mjtObj.mjOBJ_BODY, spec.objects, "body")
        goal_body = spec.goal_kind == "body"
        self.goal_ids = self._ids(
            mj.mjtObj.mjOBJ_BODY if goal_body else mj.mjtObj.mjOBJ_SITE, spec.goals, spec.goal_kind
        )
        self.scratch = mj.MjData(m)
        self.steps = 0
        self.seed = 0
        self._cameras: list[SceneCamera] = []

    def _ids(self, kind: Any, names: tuple[str, ...], what: str) -> list[int]:
        """MuJoCo ids of named bodies or sites; a PdxError naming one the model lacks."""
        ids = [int(self.mujoco.mj_name2id(self.model, kind, n)) for n in names]
        missing = [n for n, i in zip(names, ids, strict=True) if i < 0]
        if missing:
            raise PdxError(f"task {self.spec.name}: the simulator model has no {what} '{missing[0]}'")
        return ids

    @property
    def model(self) -> Any:
        return self.sim.model

    @property
    def data(self) -> Any:
        return self.sim.data

    @property
    def dt(self) -> float:
        """Control period, seconds (one env step)."""
        return float(self.sim.dt)

    @property
    def episode_steps(self) -> int:
        """Control steps of one episode."""
        return self.spec.episode_steps

    def render(self) -> np.ndarray:
        """An RGB frame (H, W, 3) uint8 of the current state (needs ``render=True``)."""
        return self.env.render()

    def scene_camera(self, setup: SceneCameraSetup | None = None) -> SceneCamera:
        """A depth camera on this simulator (``setup``, default the task's: :func:`scene_setup`), closed with it."""
        self._cameras.append(SceneCamera(self.model, self.data, setup or scene_setup(self.spec)))
        return self._cameras[-1]

    def reset(self, seed: int) -> Observation:
        """A new episode from the environment's seeded initial state distribution."""
        self.env.reset(seed=int(seed))
        self.steps, self.seed = 0, int(seed)
        return self.observe()

    def observe(self) -> Observation:
        """Joint positions and the poses of the tracked objects, then of the goal sites (base frame)."""
        d = self.data
        n = len(self.object_ids)
        poses = np.zeros((n + len(self.goal_ids), 4, 4))
        poses[:, 3, 3] = 1.0
        poses[:n, :3, :3] = d.xmat[self.object_ids].reshape(-1, 3, 3)
        poses[:n, :3, 3] = d.xpos[self.object_ids]
        goal_body = self.spec.goal_kind == "body"
        poses[n:, :3, :3] = (d.xmat if goal_body else d.site_xmat)[self.goal_ids].reshape(-1, 3, 3)
        poses[n:, :3, 3] = (d.xpos if goal_body else d.site_xpos)[self.goal_ids]
        return Observation(d.qpos[self.qadr].copy(), poses)

    def step(self, targets: np.ndarray) -> bool:
        """Drive towards joint ``targets`` (J,) for one control period; True when the task's goal is achieved."""
        _, _, _, _, info = self.env.step(self._action(targets, self.data))
        self.steps += 1
        return bool(info["success"])

    def simulate(self, data: Any, targets: np.ndarray) -> None:
        """One control period towards ``targets`` on another MjData of this model (a planner's scratch copy),
        the physics of ``step`` exactly: the environment's actuator scaling, then its simulator steps."""
        a = self._action(targets, data)
        data.ctrl[:] = self.sim.act_mean + a * self.sim.act_rng
        self.mujoco.mj_step(self.model, data, nstep=int(self.sim.frame_skip))

    def _action(self, targets: np.ndarray, d: Any) -> np.ndarray:
        """The environment's action in [-1, 1] (nu,) for joint ``targets`` from state ``d``: the arm joints
        through the servo, the hand's position servos directly."""
        targets = np.asarray(targets, dtype=np.float64)
        if targets.shape != (len(self.joint_names),) or not np.all(np.isfinite(targets)):
            raise PdxError(
                f"task {self.spec.name}: action must be {len(self.joint_names)} finite joint targets, "
                f"got shape {targets.shape}"
            )
        m = self.model
        ctrl = targets.copy()
        arm_act = self.arm
        ctrl[arm_act] = servo_ctrl(
            targets[arm_act],
            d.qpos[self.qadr[arm_act]],
            d.qvel[self.dofadr[arm_act]],
            d.qfrc_bias[self.dofadr[arm_act]],
            m.actuator_gainprm[arm_act, 0],
            m.actuator_biasprm[arm_act, 1],
            self.kp,
            self.kd,
        )
        lo, hi = m.actuator_ctrlrange.T
        return np.clip((ctrl - (lo + hi) / 2) / ((hi - lo) / 2), -1.0, 1.0)

    def site_id(self, site: str) -> int:
        return int(self.mujoco.mj_name2id(self.model, self.mujoco.mjtObj.mjOBJ_SITE, site))

    def reach(self, site: int, target: np.ndarray, joints: tuple[str, ...] | None = None) -> np.ndarray:
        """Joint targets that bring ``site`` to ``target`` (3,) metres (position IK): one per arm joint
        (n_arm,), or one per name in ``joints`` (the others stay where they are)."""
        m = self.model
        return self.reach_point(int(m.site_bodyid[site]), m.site_pos[site], target, joints)

    def reach_point(
        self,
        body: int,
        point: np.ndarray,
        target: np.ndarray,
        joints: tuple[str, ...] | None = None,
        start: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint targets that bring ``point`` (3,) metres in ``body``'s frame to ``target`` (3,) metres,
        world frame: one per arm joint (n_arm,), or one per name in ``joints``; the search starts from
        ``start`` (one value per joint) or from where the joints are now."""
        idx = self.arm if joints is None else np.array([self.joint_names.index(j) for j in joints])
        qpos = self.data.qpos.copy()
        if start is not None:
            qpos[self.qadr[idx]] = start
        return position_ik(
            self.mujoco,
            self.model,
            self.scratch,
            qpos,
            body,
            np.asarray(point, dtype=np.float64),
            target,
            self.qadr[idx],
            self.dofadr[idx],
            self.lo[idx],
            self.hi[idx],
        )

    def close(self) -> None:
        for camera in self._cameras:
            camera.close()
        self.env.close()
