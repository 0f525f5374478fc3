"""Demonstrations written as MCAP recordings (ROS 2 messages), with the stream faults ingest must handle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.synthetic.demos import SAMPLE_JOINT_NAMES, Demonstration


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


def write_demo_recording(
    path,
    demo: Demonstration,
    T_base_cam: np.ndarray,
    rng: np.random.Generator,
    faults: StreamFaults = StreamFaults(),
    state_hz: float = 30.0,
    pose_hz: float = 10.0,
) -> dict[str, np.ndarray]:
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
