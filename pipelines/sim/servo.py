"""Joint servo and inverse kinematics for the Adroit forearm (pure functions over MuJoCo arrays).

Adroit's arm actuators apply ``gain·ctrl + bias·q`` (gain 500, bias −200 N·m/rad or N/m), so a
constant target is not reached 1:1. ``servo_ctrl`` inverts that law so the applied force is a PD
law with gravity compensation: ``force = (−bias + Kp)·(q_des − q) − Kd·q̇ + qfrc_bias``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def servo_ctrl(
    q_des: np.ndarray,
    q: np.ndarray,
    qdot: np.ndarray,
    qfrc_bias: np.ndarray,
    gain: np.ndarray,
    bias: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
) -> np.ndarray:
    """Actuator controls that make ``gain·ctrl + bias·q`` the gravity-compensated PD force towards ``q_des``.

    All arrays (n,): joint targets and positions (rad or m), velocities, MuJoCo's bias forces (gravity,
    Coriolis), the actuators' gain and position bias, servo gains."""
    return (-bias * q_des + kp * (q_des - q) - kd * qdot + qfrc_bias) / gain


def position_ik(
    mujoco: Any,
    model: Any,
    scratch: Any,
    qpos: np.ndarray,
    body: int,
    point: np.ndarray,
    target: np.ndarray,
    qadr: np.ndarray,
    dofadr: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    iters: int = 20,
    damping: float = 0.05,
    tol_m: float = 1e-4,
) -> np.ndarray:
    """Damped-least-squares IK: joint values (n,) of the joints at ``qadr`` / ``dofadr`` that bring ``point``
    (3,) metres in ``body``'s frame to ``target`` (3,) metres, world frame, starting from ``qpos``; position
    only, within [lo, hi]. Works on ``scratch`` (an MjData of ``model``), never on the simulation's own data."""
    scratch.qpos[:] = qpos
    q = qpos[qadr].copy()
    jac = np.zeros((3, model.nv))
    for _ in range(iters):
        scratch.qpos[qadr] = q
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        world = scratch.xpos[body] + scratch.xmat[body].reshape(3, 3) @ point
        err = target - world
        if np.linalg.norm(err) < tol_m:
            break
        mujoco.mj_jac(model, scratch, jac, None, world, body)
        J = jac[:, dofadr]
        q = np.clip(q + J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(len(err)), err), lo, hi)
    return q
