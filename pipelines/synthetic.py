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

from pipelines.geometry.camera import Intrinsics
from pipelines.geometry.mesh import Mesh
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
        offset = np.where(tc[:, None] < PHASE_TIMES_S[1], home + approach * (pre - home),
                          np.where(tc[:, None] < PHASE_TIMES_S[2], pre + close * (grasp_offset - pre),
                                   grasp_offset + retreat * (home - grasp_offset)))
        palm = pos + np.einsum("nij,nj->ni", _rot_z(yaw), offset)
        opening = _min_jerk((tc - PHASE_TIMES_S[4]) / (PHASE_TIMES_S[5] - PHASE_TIMES_S[4]))[:, None]
        grip = np.clip(close - opening, 0.0, 1.0)
        fingers = HAND_OPEN + grip * (HAND_CLOSED - HAND_OPEN)
        n = len(tc)
        return np.column_stack([palm, yaw, np.full(n, np.pi / 2), np.zeros(n), np.zeros(n), fingers])

    def action(self, t: np.ndarray) -> np.ndarray:
        """Commanded joint positions (N, 13): the state 0.1 s ahead (the controller lags the command)."""
        return self.joint_pos(np.minimum(np.asarray(t) + 0.1, self.duration_s))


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


# --------------------------------------------------------------------------- sample hand model

_FINGERS = (("index", 0.03), ("middle", 0.01), ("ring", -0.01), ("pinky", -0.03))


def _link(name: str, geometry: str = "", origin: str = "0 0 0") -> str:
    if not geometry:
        return f'  <link name="{name}"/>\n'
    return (f'  <link name="{name}">\n    <collision>\n      <origin xyz="{origin}" rpy="0 0 0"/>\n'
            f'      <geometry>{geometry}</geometry>\n    </collision>\n  </link>\n')


def _joint(name: str, kind: str, parent: str, child: str, xyz: str = "0 0 0", rpy: str = "0 0 0",
           axis: str = "0 0 1", limits: tuple[float, float] | None = None, mimic: str | None = None) -> str:
    out = (f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
           f'    <origin xyz="{xyz}" rpy="{rpy}"/>\n')
    if kind != "fixed":
        out += f'    <axis xyz="{axis}"/>\n'
        lo, hi = limits or (-3.1416, 3.1416)
        out += f'    <limit lower="{lo}" upper="{hi}" effort="10" velocity="3"/>\n'
    if mimic:
        out += f'    <mimic joint="{mimic}" multiplier="1.0" offset="0.0"/>\n'
    return out + "  </joint>\n"


def sample_hand_urdf(palm_mesh: str) -> str:
    """URDF of the sample robot: a 7-joint gantry (no geometry) carrying a five-finger hand.

    Hand frame: palm centred at the origin, palm normal +y (the grasp side), fingers along +z,
    spread along x; fingers flex towards +y. The palm is a mesh (``palm_mesh``, stored at 10x
    scale with scale="0.1 0.1 0.1"), the fingers are cylinders, the thumb base a sphere;
    the intermediate finger joints mimic the proximal ones.
    """
    lo, hi = SAMPLE_JOINT_LOWER, SAMPLE_JOINT_UPPER
    parts = ['<?xml version="1.0"?>\n<robot name="pdx_sample_hand">\n', _link("base_link")]
    axes = ("1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0", "0 0 1")
    parent = "base_link"
    for i, axis in enumerate(axes):
        child = f"link_{i + 1}" if i < 6 else "hand_base_link"
        kind = "prismatic" if i < 3 else "revolute"
        if child == "hand_base_link":
            parts.append(_link(child, f'<mesh filename="{palm_mesh}" scale="0.1 0.1 0.1"/>'))
        else:
            parts.append(_link(child))
        parts.append(_joint(f"joint_{i + 1}", kind, parent, child, axis=axis, limits=(lo[i], hi[i])))
        parent = child
    for k, (finger, x) in enumerate(_FINGERS):
        prox, inter = f"{finger}_proximal", f"{finger}_intermediate"
        parts.append(_link(prox, '<cylinder radius="0.008" length="0.045"/>', "0 0 0.0225"))
        parts.append(_link(inter, '<cylinder radius="0.007" length="0.035"/>', "0 0 0.0175"))
        parts.append(_joint(f"{prox}_joint", "revolute", "hand_base_link", prox, f"{x} 0 0.045", axis="-1 0 0",
                            limits=(lo[9 + k], hi[9 + k])))
        parts.append(_joint(f"{inter}_joint", "revolute", prox, inter, "0 0 0.045", axis="-1 0 0",
                            limits=(lo[9 + k], hi[9 + k]), mimic=f"{prox}_joint"))
    parts.append(_link("thumb_proximal_base", '<sphere radius="0.01"/>'))
    parts.append(_link("thumb_proximal", '<cylinder radius="0.009" length="0.04"/>', "0 0 0.02"))
    parts.append(_link("thumb_intermediate", '<cylinder radius="0.008" length="0.03"/>', "0 0 0.015"))
    parts.append(_joint("thumb_proximal_yaw_joint", "revolute", "hand_base_link", "thumb_proximal_base",
                        "0.045 0 -0.02", limits=(lo[7], hi[7])))
    parts.append(_joint("thumb_proximal_pitch_joint", "revolute", "thumb_proximal_base", "thumb_proximal",
                        rpy="-1.5707963 0 0", axis="-1 0 0", limits=(lo[8], hi[8])))
    parts.append(_joint("thumb_intermediate_joint", "revolute", "thumb_proximal", "thumb_intermediate",
                        "0 0 0.04", axis="-1 0 0", limits=(lo[8], hi[8]), mimic="thumb_proximal_pitch_joint"))
    parts.append("</robot>\n")
    return "".join(parts)


def palm_mesh_obj() -> str:
    """The palm, a 8 x 2 x 9 cm box centred on the hand origin, written at 10x scale (OBJ text)."""
    tm = trimesh.creation.box(extents=(0.8, 0.2, 0.9))
    return trimesh.exchange.obj.export_obj(tm, include_normals=False, include_texture=False, header=None)


def sample_hand_mjcf(palm_mesh: str) -> str:
    """The sample robot of :func:`sample_hand_urdf` as MJCF: the same bodies, joints and geometry, the
    intermediate finger joints coupled to the proximal ones by joint equalities."""
    inertial = '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
    lo, hi = SAMPLE_JOINT_LOWER, SAMPLE_JOINT_UPPER

    def joint(name: str, kind: str, axis: str, k: int) -> str:
        return f'<joint name="{name}" type="{kind}" axis="{axis}" range="{lo[k]} {hi[k]}" limited="true"/>'

    axes = ("1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0", "0 0 1")
    body_open = []
    for i, axis in enumerate(axes):
        name = f"link_{i + 1}" if i < 6 else "hand_base_link"
        kind = "slide" if i < 3 else "hinge"
        geom = '<geom type="mesh" mesh="palm"/>' if name == "hand_base_link" else ""
        body_open.append(f'<body name="{name}">{inertial}{joint(f"joint_{i + 1}", kind, axis, i)}{geom}')
    hand = []
    for k, (finger, x) in enumerate(_FINGERS):
        prox, inter = f"{finger}_proximal", f"{finger}_intermediate"
        hand.append(
            f'<body name="{prox}" pos="{x} 0 0.045">{inertial}{joint(prox + "_joint", "hinge", "-1 0 0", 9 + k)}'
            f'<geom type="cylinder" size="0.008 0.0225" pos="0 0 0.0225"/>'
            f'<body name="{inter}" pos="0 0 0.045">{inertial}{joint(inter + "_joint", "hinge", "-1 0 0", 9 + k)}'
            f'<geom type="cylinder" size="0.007 0.0175" pos="0 0 0.0175"/></body></body>')
    hand.append(
        f'<body name="thumb_proximal_base" pos="0.045 0 -0.02">{inertial}'
        f'{joint("thumb_proximal_yaw_joint", "hinge", "0 0 1", 7)}<geom type="sphere" size="0.01"/>'
        f'<body name="thumb_proximal" euler="-1.5707963 0 0">{inertial}'
        f'{joint("thumb_proximal_pitch_joint", "hinge", "-1 0 0", 8)}'
        f'<geom type="cylinder" size="0.009 0.02" pos="0 0 0.02"/>'
        f'<body name="thumb_intermediate" pos="0 0 0.04">{inertial}'
        f'{joint("thumb_intermediate_joint", "hinge", "-1 0 0", 8)}'
        f'<geom type="cylinder" size="0.008 0.015" pos="0 0 0.015"/></body></body></body>')
    couplings = [(f"{f}_intermediate_joint", f"{f}_proximal_joint") for f, _ in _FINGERS]
    couplings.append(("thumb_intermediate_joint", "thumb_proximal_pitch_joint"))
    equality = "".join(f'<joint joint1="{a}" joint2="{b}" polycoef="0 1 0 0 0"/>' for a, b in couplings)
    return (f'<mujoco model="pdx_sample_hand">\n  <compiler angle="radian"/>\n'
            f'  <asset><mesh name="palm" file="{palm_mesh}" scale="0.1 0.1 0.1"/></asset>\n'
            f'  <worldbody>\n    {"".join(body_open)}{"".join(hand)}{"</body>" * len(body_open)}\n  </worldbody>\n'
            f'  <equality>{equality}</equality>\n</mujoco>\n')
