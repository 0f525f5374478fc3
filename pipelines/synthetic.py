"""Synthetic RGB-D views of known objects, for sample data, tests and benchmarks.

Views are ray cast with open3d through pixel centres (OpenCV convention), in front of a flat
background wall, with the depth-sensor faults that calibration must survive: depth noise growing
with distance, missing pixels, outlier pixels, and a segmentation mask a pixel too large.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from pipelines.calibration.inputs import Mesh
from pipelines.geometry.camera import Intrinsics
from pipelines.geometry.raycast import render_depth
from pipelines.geometry.rotations import random_rotations

SHAPES = ("box", "cylinder", "cone", "torus", "capsule", "ellipsoid")


def shape_mesh(name: str, size_m: float = 0.1) -> Mesh:
    """A test solid whose largest dimension is about ``size_m`` metres, centred on its origin."""
    s = size_m
    if name == "box":
        tm = trimesh.creation.box(extents=(s, 0.6 * s, 0.35 * s))
    elif name == "cylinder":
        tm = trimesh.creation.cylinder(radius=0.3 * s, height=s, sections=64)
    elif name == "cone":
        tm = trimesh.creation.cone(radius=0.4 * s, height=0.8 * s, sections=64)
        tm.apply_translation((0, 0, -0.4 * s))
    elif name == "torus":
        tm = trimesh.creation.torus(major_radius=0.35 * s, minor_radius=0.15 * s, major_sections=64,
                                    minor_sections=32)
    elif name == "capsule":
        tm = trimesh.creation.capsule(height=0.6 * s, radius=0.2 * s, count=(32, 32))
    elif name == "ellipsoid":
        tm = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        tm.apply_scale((0.5 * s, 0.35 * s, 0.25 * s))
    else:
        raise ValueError(f"unknown shape '{name}' (one of {', '.join(SHAPES)})")
    return Mesh(vertices=np.asarray(tm.vertices, np.float64), faces=np.asarray(tm.faces, np.int64))


@dataclass(frozen=True)
class SensorModel:
    """Depth faults: noise std = sigma_m + sigma_rel * z; fractions of missing / outlier pixels."""

    sigma_m: float = 0.0005
    sigma_rel: float = 0.001
    missing: float = 0.02
    outliers: float = 0.03
    mask_dilate_px: int = 1


@dataclass(frozen=True)
class SyntheticView:
    depth_m: np.ndarray
    mask: np.ndarray
    rgb: np.ndarray
    intrinsics: Intrinsics


def default_intrinsics(width: int = 640, height: int = 480, f: float = 600.0) -> Intrinsics:
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def random_object_pose(rng: np.random.Generator, distance_m: float = 0.5) -> np.ndarray:
    """4x4 object-in-camera pose: random orientation, about ``distance_m`` in front of the camera."""
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, rng)[0]
    T[:3, 3] = (rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), distance_m)
    return T


def render_view(mesh_m: Mesh, pose_cam_obj: np.ndarray, K: Intrinsics, sensor: SensorModel,
                rng: np.random.Generator, wall_behind_m: float = 0.3) -> SyntheticView:
    """Ray-cast a view of ``mesh_m`` (metres, own frame) posed by ``pose_cam_obj`` in the camera frame."""
    v = mesh_m.vertices @ pose_cam_obj[:3, :3].T + pose_cam_obj[:3, 3]
    t, normals = render_depth(v, mesh_m.faces, K)
    on_object = np.isfinite(t)
    wall = float(v[:, 2].max()) + wall_behind_m
    depth = np.where(on_object, t, wall)
    depth = depth + rng.normal(size=depth.shape) * (sensor.sigma_m + sensor.sigma_rel * depth)
    n = depth.size
    flat = depth.reshape(-1)
    out_idx = rng.choice(n, size=int(sensor.outliers * n), replace=False)
    flat[out_idx] = flat[out_idx] * rng.uniform(0.5, 1.5, size=len(out_idx))
    miss_idx = rng.choice(n, size=int(sensor.missing * n), replace=False)
    flat[miss_idx] = 0.0
    mask = on_object
    if sensor.mask_dilate_px > 0:
        k = np.ones((2 * sensor.mask_dilate_px + 1,) * 2, np.uint8)
        mask = cv2.dilate(mask.astype(np.uint8), k) > 0
    light = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    shade = np.clip(np.abs(normals @ light), 0.15, 1.0)
    rgb = np.where(on_object[..., None], (shade[..., None] * np.array([200, 120, 60])), np.array([90, 90, 100]))
    return SyntheticView(depth_m=depth, mask=mask, rgb=rgb.astype(np.uint8), intrinsics=K)


# --------------------------------------------------------------------------- demonstrations

SAMPLE_JOINT_NAMES = [f"joint_{i}" for i in range(1, 8)] + [
    "thumb_proximal_yaw_joint", "thumb_proximal_pitch_joint", "index_proximal_joint", "middle_proximal_joint",
    "ring_proximal_joint", "pinky_proximal_joint"]
SAMPLE_JOINT_LOWER = np.array([-3.1, -2.2, -3.1, -2.3, -3.1, -2.2, -6.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
SAMPLE_JOINT_UPPER = np.array([3.1, 2.2, 3.1, 2.3, 3.1, 2.2, 6.2, 1.3, 0.5, 1.7, 1.7, 1.7, 1.7])
PHASE_TIMES_S = (0.0, 2.0, 3.0, 4.5, 6.0, 6.5, 7.5)  # start, reached, grasped, lifted, placed, released, home
CAN_HALF_HEIGHT_M = 0.061


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def _blend(t: np.ndarray, times: tuple[float, ...], keys: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend through keyframes ``keys`` (K, D) at ``times`` (K,); held outside."""
    out = np.repeat(keys[:1], len(t), axis=0).astype(np.float64)
    for k in range(1, len(times)):
        s = _min_jerk((t - times[k - 1]) / (times[k] - times[k - 1]))[:, None]
        out = out + s * (keys[k] - keys[k - 1])
    return out


@dataclass(frozen=True)
class Demonstration:
    """A scripted reach-grasp-lift-place demonstration, as analytic functions of time.

    Times are seconds since ``start_s`` (UNIX seconds); a demonstration of several cycles repeats
    the 7.5 s motion, carrying the can back and forth, so every stream stays continuous. Object
    poses are of the sample can in the robot base frame.
    """

    index: int
    start_s: float
    cycles: int = 1

    @property
    def duration_s(self) -> float:
        return PHASE_TIMES_S[-1] * self.cycles

    def _keys(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(1000 + self.index)
        span = SAMPLE_JOINT_UPPER - SAMPLE_JOINT_LOWER
        home = SAMPLE_JOINT_LOWER + span * np.r_[rng.uniform(0.45, 0.55, 7), np.full(6, 0.05)]
        arm = [home[:7] + rng.uniform(-0.4, 0.4, 7) * span[:7] * 0.1 for _ in range(4)]
        open_hand, closed = span[7:] * 0.05, span[7:] * np.r_[0.5, 0.6, 0.7, 0.7, 0.7, 0.7]
        keys = np.array([
            home,
            np.r_[arm[0], open_hand],
            np.r_[arm[0], closed],
            np.r_[arm[1], closed],
            np.r_[arm[2], closed],
            np.r_[arm[2], open_hand],
            home - np.r_[np.zeros(7), SAMPLE_JOINT_LOWER[7:]],
        ]) + np.r_[np.zeros(7), SAMPLE_JOINT_LOWER[7:]]
        p0 = np.array([0.45 + 0.04 * self.index, -0.05 + 0.03 * self.index, CAN_HALF_HEIGHT_M])
        return keys, p0, p0 + np.array([-0.10, 0.15, 0.0])

    def _cycle(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time within the cycle and the cycle's index (the end of the last cycle stays in it)."""
        period = PHASE_TIMES_S[-1]
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration_s)
        index = np.minimum(np.floor(t / period), self.cycles - 1)
        return t - index * period, index.astype(int)

    def joint_pos(self, t: np.ndarray) -> np.ndarray:
        """Joint positions (N, 13): radians for the arm, radians for the hand's actuated joints."""
        keys, _, _ = self._keys()
        return _blend(self._cycle(t)[0], PHASE_TIMES_S, keys)

    def action(self, t: np.ndarray) -> np.ndarray:
        """Commanded joint positions (N, 13): the state 0.1 s ahead (the controller lags the command)."""
        return self.joint_pos(np.minimum(t + 0.1, self.duration_s))

    def object_pose_base(self, t: np.ndarray) -> np.ndarray:
        """Can poses (N, 4, 4) in the base frame: at rest, lifted 15 cm, carried and placed, turned 0.5 rad."""
        _, a, b = self._keys()
        tc, cycle = self._cycle(t)
        forward = (cycle % 2 == 0)[:, None]
        p0, p1 = np.where(forward, a, b), np.where(forward, b, a)
        lift = _min_jerk((tc - PHASE_TIMES_S[2]) / (PHASE_TIMES_S[3] - PHASE_TIMES_S[2]))
        carry = _min_jerk((tc - PHASE_TIMES_S[3]) / (PHASE_TIMES_S[4] - PHASE_TIMES_S[3]))
        pos = p0 + carry[:, None] * (p1 - p0)
        pos[:, 2] += 0.15 * lift * (1 - carry)
        yaw = np.where(forward[:, 0], 0.5 * carry, 0.5 * (1 - carry))
        T = np.zeros((len(t), 4, 4))
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
        T[:, 2, 2] = T[:, 3, 3] = 1.0
        T[:, :3, 3] = pos
        return T


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_base_cam of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down, base z up)."""
    up = np.array([0.0, 0.0, 1.0])
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


@dataclass(frozen=True)
class StreamFaults:
    """Faults written into a recording: a pose dropout [start, end) s, an outlier pose sample at a
    time (moved by ``outlier_offset_m``), one duplicated and one out-of-order state message."""

    dropout_s: tuple[float, float] | None = None
    outlier_s: float | None = None
    outlier_offset_m: float = 0.3
    duplicate_state: bool = False
    out_of_order_state: bool = False


def demo_times(duration_s: float, rate_hz: float, jitter_s: float, rng: np.random.Generator) -> np.ndarray:
    """Sample times (s since start) at ``rate_hz`` with Gaussian jitter, kept increasing."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    t = t + rng.normal(0.0, jitter_s, len(t))
    return np.maximum.accumulate(np.clip(t, 0.0, duration_s))


def write_demo_recording(path, demo: Demonstration, T_base_cam: np.ndarray, rng: np.random.Generator,
                         faults: StreamFaults = StreamFaults(), state_hz: float = 30.0,
                         pose_hz: float = 10.0) -> dict[str, np.ndarray]:
    """Write a demonstration as ROS 2 MCAP: /joint_states and /joint_commands (JointState, 30 Hz),
    /object_pose (PoseStamped, camera frame, 10 Hz). Returns the pose sample times and which were
    written as outliers, relative to ``demo.start_s``."""
    from pipelines.geometry.transforms import matrix_to_quat
    from pipelines.ingest.mcap_io import RecordingWriter

    t_state = demo_times(demo.duration_s, state_hz, 0.002, rng)
    t_pose = demo_times(demo.duration_s, pose_hz, 0.004, rng)
    if faults.dropout_s is not None:
        a, b = faults.dropout_s
        t_pose = t_pose[(t_pose < a) | (t_pose >= b)]
    q = demo.joint_pos(t_state)
    cmd = demo.action(t_state)
    T_cam_base = np.linalg.inv(T_base_cam)
    poses_cam = T_cam_base @ demo.object_pose_base(t_pose)
    outlier = np.zeros(len(t_pose), bool)
    if faults.outlier_s is not None:
        k = int(np.argmin(np.abs(t_pose - faults.outlier_s)))
        outlier[k] = True
        poses_cam[k, :3, 3] += poses_cam[k, :3, :3] @ np.array([faults.outlier_offset_m, 0.0, 0.0])
    quats = matrix_to_quat(poses_cam[:, :3, :3])
    order = list(range(len(t_state)))
    if faults.out_of_order_state and len(order) > 20:
        order[10], order[11] = order[11], order[10]
    if faults.duplicate_state and len(order) > 30:
        order.insert(30, order[30])
    with RecordingWriter(path) as w:
        j = 0
        for i in order:
            t = demo.start_s + t_state[i]
            while j < len(t_pose) and demo.start_s + t_pose[j] <= t:
                w.pose("/object_pose", demo.start_s + t_pose[j], poses_cam[j, :3, 3], quats[j])
                j += 1
            w.joint_state("/joint_states", t, SAMPLE_JOINT_NAMES, q[i])
            w.joint_state("/joint_commands", t, SAMPLE_JOINT_NAMES, cmd[i])
        for k in range(j, len(t_pose)):
            w.pose("/object_pose", demo.start_s + t_pose[k], poses_cam[k, :3, 3], quats[k])
    return {"pose_times": t_pose, "pose_outlier": outlier, "poses_cam": poses_cam}
