"""Scripted demonstrations of the sample gantry hand and can: joint trajectories and object poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from pipelines.geometry.mesh import Mesh

SAMPLE_JOINT_NAMES = [f"joint_{i}" for i in range(1, 8)] + [
    "thumb_proximal_yaw_joint",
    "thumb_proximal_pitch_joint",
    "index_proximal_joint",
    "middle_proximal_joint",
    "ring_proximal_joint",
    "pinky_proximal_joint",
]
# The sample robot is a gantry: joint_1..3 move the hand along base x, y, z (metres), joint_4..7 turn it
# (yaw about z, pitch about y, roll about x, wrist about z; radians); then six actuated hand joints.
SAMPLE_JOINT_LOWER = np.array([-1.5, -1.5, -1.5, -np.pi, -np.pi, -np.pi, -np.pi, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
SAMPLE_JOINT_UPPER = np.array([1.5, 1.5, 1.5, np.pi, np.pi, np.pi, np.pi, 1.3, 0.5, 1.7, 1.7, 1.7, 1.7])
PHASE_TIMES_S = (0.0, 2.0, 3.0, 4.5, 6.0, 6.5, 7.5)  # start, reached, grasped, lifted, placed, released, home
CAN_RADIUS_M = 0.033
CAN_HALF_HEIGHT_M = 0.061
PALM_HALF_THICKNESS_M = 0.01
GRASP_GAP_M = 0.003
HAND_OPEN = np.array([0.1, 0.05, 0.05, 0.05, 0.05, 0.05])
HAND_CLOSED = np.array([1.0, 0.4, 1.0, 1.0, 1.0, 1.0])


def can_mesh() -> Mesh:
    """The sample can: a closed cylinder in metres, its axis along z, centred on its origin."""
    tm = trimesh.creation.cylinder(radius=CAN_RADIUS_M, height=2 * CAN_HALF_HEIGHT_M, sections=48)
    return Mesh(vertices=np.asarray(tm.vertices, np.float64), faces=np.asarray(tm.faces, np.int64))


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


@dataclass(frozen=True)
class Demonstration:
    """A scripted reach-grasp-lift-place demonstration of the sample gantry hand and can.

    Analytic functions of time (seconds since ``start_s``, UNIX seconds). The hand approaches the
    standing can from the side (palm facing it, fingers horizontal), closes, lifts it 15 cm while
    carrying it 18 cm and turning it 0.5 rad, sets it down, opens and retreats. A demonstration of
    several cycles carries the can back and forth, so every stream stays continuous.
    """

    index: int
    start_s: float
    cycles: int = 1

    @property
    def duration_s(self) -> float:
        return PHASE_TIMES_S[-1] * self.cycles

    def _places(self) -> tuple[np.ndarray, np.ndarray]:
        p0 = np.array([0.45 + 0.04 * self.index, -0.05 + 0.03 * self.index, CAN_HALF_HEIGHT_M])
        return p0, p0 + np.array([-0.10, 0.15, 0.0])

    def _cycle(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time within the cycle and the cycle's index (the end of the last cycle stays in it)."""
        period = PHASE_TIMES_S[-1]
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration_s)
        index = np.minimum(np.floor(t / period), self.cycles - 1)
        return t - index * period, index.astype(int)

    def _object(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Can centre (N, 3) and yaw (N,) in the base frame."""
        a, b = self._places()
        tc, cycle = self._cycle(t)
        forward = (cycle % 2 == 0)[:, None]
        p0, p1 = np.where(forward, a, b), np.where(forward, b, a)
        lift = _min_jerk((tc - PHASE_TIMES_S[2]) / (PHASE_TIMES_S[3] - PHASE_TIMES_S[2]))
        carry = _min_jerk((tc - PHASE_TIMES_S[3]) / (PHASE_TIMES_S[4] - PHASE_TIMES_S[3]))
        pos = p0 + carry[:, None] * (p1 - p0)
        pos[:, 2] += 0.15 * lift * (1 - carry)
        yaw = np.where(forward[:, 0], 0.5 * carry, 0.5 * (1 - carry))
        return pos, yaw

    def object_pose_base(self, t: np.ndarray) -> np.ndarray:
        """Can poses (N, 4, 4) in the base frame."""
        pos, yaw = self._object(t)
        T = np.zeros((len(pos), 4, 4))
        T[:, :3, :3] = _rot_z(yaw)
        T[:, :3, 3] = pos
        T[:, 3, 3] = 1.0
        return T

    def joint_pos(self, t: np.ndarray) -> np.ndarray:
        """Joint positions (N, 13): hand position (m), yaw/pitch/roll/wrist (rad), hand joints (rad)."""
        tc, _ = self._cycle(t)
        pos, yaw = self._object(t)
        grasp_offset = np.array([-0.01, -(CAN_RADIUS_M + PALM_HALF_THICKNESS_M + GRASP_GAP_M), 0.0])
        pre = grasp_offset + np.array([0.0, -0.05, 0.0])
        home = pre + np.array([-0.10, -0.15, 0.15])
        # Offset of the palm from the can (can frame), by phase: approach, close, carry, open, retreat.
        approach = _min_jerk(tc / PHASE_TIMES_S[1])[:, None]
        close = _min_jerk((tc - PHASE_TIMES_S[1]) / (PHASE_TIMES_S[2] - PHASE_TIMES_S[1]))[:, None]
        retreat = _min_jerk((tc - PHASE_TIMES_S[5]) / (PHASE_TIMES_S[6] - PHASE_TIMES_S[5]))[:, None]
        offset = np.where(
            tc[:, None] < PHASE_TIMES_S[1],
            home + approach * (pre - home),
            np.where(
                tc[:, None] < PHASE_TIMES_S[2],
                pre + close * (grasp_offset - pre),
                grasp_offset + retreat * (home - grasp_offset),
            ),
        )
        palm = pos + np.einsum("nij,nj->ni", _rot_z(yaw), offset)
        opening = _min_jerk((tc - PHASE_TIMES_S[4]) / (PHASE_TIMES_S[5] - PHASE_TIMES_S[4]))[:, None]
        grip = np.clip(close - opening, 0.0, 1.0)
        fingers = HAND_OPEN + grip * (HAND_CLOSED - HAND_OPEN)
        n = len(tc)
        return np.column_stack([palm, yaw, np.full(n, np.pi / 2), np.zeros(n), np.zeros(n), fingers])

    def action(self, t: np.ndarray) -> np.ndarray:
        """Commanded joint positions (N, 13): the state 0.1 s ahead (the controller lags the command)."""
        return self.joint_pos(np.minimum(np.asarray(t) + 0.1, self.duration_s))
