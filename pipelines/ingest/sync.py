"""Bringing recorded streams onto one control clock (pure functions; seconds, metres, radians).

Rules (docs/ingest.md):
- timestamps are sorted (stable) and exact duplicates dropped, keeping the first; both counted;
- the control clock runs at the state stream's median rate over the span covered by both the
  state and the action streams; joint values and actions are interpolated linearly;
- a pose frame is valid only when the pose samples on either side of it are both accepted and at
  most ``max_pose_gap_s`` apart; translation is interpolated linearly, rotation by SLERP;
- pose samples are rejected when their matrix is not rigid within ``rigid_tol`` (those within it
  are re-orthonormalised) or when they are a spike: faster than the speed limits both into and
  out of the sample while its neighbours agree with each other. Rejected samples are not bridged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.geometry.transforms import (
    matrix_to_quat,
    orthonormalise,
    quat_to_matrix,
    rigidity_error,
    rotation_angle,
    slerp,
)
from pipelines.step_params import param


@dataclass(frozen=True)
class SyncConfig:
    """Synchronisation settings.

    rate_hz: control-clock rate; None = the state stream's median rate.
    max_pose_gap_s: longest interval between two pose samples that is interpolated. The default,
        0.35 s, bridges up to two missed frames of a 10 Hz tracker (0.3 s), where teleoperated
        motion is smooth enough for linear/SLERP interpolation, and marks longer dropouts.
    max_speed_m_s, max_angular_speed_rad_s: a pose sample reached and left faster than this is an
        outlier (hand-held objects in teleoperation move well below 2 m/s and 2 turns/s).
    rigid_tol: largest deviation from a rigid matrix that is repaired by re-orthonormalising.
    min_frames: an episode with fewer control frames is an error.
    """

    rate_hz: float | None = param(
        None, help="Control-clock rate in Hz. [default: the state topic's median]", flag="--rate"
    )
    max_pose_gap_s: float = param(0.35, help="Longest pose gap (s) to interpolate.", flag="--max-pose-gap")
    max_speed_m_s: float = param(2.0, help="Pose outlier limit, m/s.", flag="--max-speed")
    max_angular_speed_rad_s: float = param(
        4 * np.pi, help="Pose outlier limit, rad/s (2 turns/s).", flag="--max-angular-speed"
    )
    rigid_tol: float = param(0.01, help="Repairable deviation from a rigid matrix.")
    min_frames: int = param(10, help="Shortest episode in frames.")


@dataclass(frozen=True)
class CleanTimes:
    """A stream with sorted, unique timestamps and what it took to get there."""

    t: np.ndarray
    values: np.ndarray
    duplicates: int
    non_monotonic: int


def clean_timestamps(t: np.ndarray, values: np.ndarray) -> CleanTimes:
    """Sort samples by time (stable) and drop exact duplicate timestamps, keeping the first.

    ``non_monotonic`` counts samples that arrived earlier in time than the one before them.
    """
    t = np.asarray(t, dtype=np.float64)
    non_monotonic = int(np.sum(np.diff(t) < 0))
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    return CleanTimes(t=t[keep], values=values[keep], duplicates=int(len(t) - keep.sum()), non_monotonic=non_monotonic)


def median_rate(t: np.ndarray) -> float:
    """Median sample rate (Hz) of sorted unique timestamps."""
    return float(1.0 / np.median(np.diff(t)))


def control_clock(t_state: np.ndarray, t_action: np.ndarray, rate_hz: float) -> np.ndarray:
    """Control-clock times (G,) at ``rate_hz`` over the span both streams cover."""
    start = max(t_state[0], t_action[0])
    end = min(t_state[-1], t_action[-1])
    if end <= start:
        return np.zeros(0)
    n = int(np.floor((end - start) * rate_hz + 1e-9)) + 1
    return start + np.arange(n) / rate_hz


def resample_linear(t: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (N, D) sampled at ``t`` onto ``grid`` (G,) -> (G, D)."""
    return np.stack([np.interp(grid, t, values[:, d]) for d in range(values.shape[1])], axis=1)


@dataclass(frozen=True)
class PoseCheck:
    """Per-sample verdicts for a pose stream (N samples)."""

    poses: np.ndarray  # (N, 4, 4), re-orthonormalised where repaired
    accepted: np.ndarray  # (N,) bool
    non_rigid: int
    repaired: int
    outliers: int


def _spikes(t: np.ndarray, poses: np.ndarray, cfg: SyncConfig) -> np.ndarray:
    """Samples (n >= 3) reached and left faster than the limits while their neighbours agree."""
    p, R = poses[:, :3, 3], poses[:, :3, :3]

    def fast(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        dt = t[b] - t[a]
        v = np.linalg.norm(p[b] - p[a], axis=1) / dt
        w = rotation_angle(R[a], R[b]) / dt
        return (v > cfg.max_speed_m_s) | (w > cfg.max_angular_speed_rad_s)

    n = len(t)
    edge = fast(np.arange(n - 1), np.arange(1, n))
    spike = np.zeros(n, bool)
    inner = np.arange(1, n - 1)
    spike[inner] = edge[inner - 1] & edge[inner] & ~fast(inner - 1, inner + 1)
    spike[0] = edge[0] and not edge[1]
    spike[-1] = edge[-1] and not edge[-2]
    return spike


def check_poses(t: np.ndarray, poses: np.ndarray, cfg: SyncConfig) -> PoseCheck:
    """Repair nearly rigid matrices, reject non-rigid ones and spikes (see module docstring)."""
    err = rigidity_error(poses)
    rigid = err <= cfg.rigid_tol
    repaired = int(np.sum(rigid & (err > 1e-9)))
    fixed = np.where(rigid[:, None, None], orthonormalise(poses), poses)
    accepted = rigid.copy()
    outliers = 0
    while True:
        idx = np.flatnonzero(accepted)
        if len(idx) < 3:
            break
        spike = _spikes(t[idx], fixed[idx], cfg)
        if not spike.any():
            break
        accepted[idx[spike]] = False
        outliers += int(spike.sum())
    return PoseCheck(
        poses=fixed, accepted=accepted, non_rigid=int(np.sum(~rigid)), repaired=repaired, outliers=outliers
    )


CLOCK_EDGE_TOL_S = 1e-6  # a frame this close outside the first or last pose sample is taken at that sample


def resample_poses(
    t: np.ndarray, poses: np.ndarray, accepted: np.ndarray, grid: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Poses on the control clock (G, 4, 4) and validity (G,); invalid frames hold NaN.

    A frame within ``CLOCK_EDGE_TOL_S`` before the first or after the last pose sample is valid (that
    sample's pose): the control clock's times are sums of a rounded interval and can land a few 1e-13 s
    past a stream's end that they meet in truth (1 µs is 1 µm of motion at 1 m/s)."""
    out = np.full((len(grid), 4, 4), np.nan)
    valid = np.zeros(len(grid), bool)
    if len(t) == 0:
        return out, valid
    grid = np.where((grid > t[-1]) & (grid - t[-1] <= CLOCK_EDGE_TOL_S), t[-1], grid)
    grid = np.where((grid < t[0]) & (t[0] - grid <= CLOCK_EDGE_TOL_S), t[0], grid)
    hi = np.searchsorted(t, grid, side="left")  # first sample at or after the frame
    lo = np.searchsorted(t, grid, side="right") - 1  # last sample at or before the frame
    inside = (lo >= 0) & (hi < len(t))
    lo_c, hi_c = np.clip(lo, 0, len(t) - 1), np.clip(hi, 0, len(t) - 1)
    valid = inside & accepted[lo_c] & accepted[hi_c] & ((t[hi_c] - t[lo_c]) <= max_gap_s)
    if not valid.any():
        return out, valid
    a, b, g = lo_c[valid], hi_c[valid], grid[valid]
    out[valid] = pose_between(t[a], poses[a], t[b], poses[b], g)
    return out, valid


def pose_between(t_a: np.ndarray, T_a: np.ndarray, t_b: np.ndarray, T_b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) at times ``t`` (N,) s on the constant-velocity path through ``T_a`` at ``t_a`` and ``T_b`` at
    ``t_b`` (N, 4, 4): translation linear, rotation along the shortest arc (SLERP). Between the two samples it
    interpolates, after ``t_b`` it extrapolates; equal sample times give ``T_a``."""
    a = (matrix_to_quat(T_a[:, :3, :3]), T_a[:, :3, 3])
    return pose_between_quat(t_a, *a, t_b, matrix_to_quat(T_b[:, :3, :3]), T_b[:, :3, 3], t)


def pose_between_quat(
    t_a: np.ndarray, q_a: np.ndarray, p_a: np.ndarray, t_b: np.ndarray, q_b: np.ndarray, p_b: np.ndarray, t: np.ndarray
) -> np.ndarray:
    """:func:`pose_between` of poses given as unit quaternions (N, 4) (x, y, z, w) and positions (N, 3) m, for a
    caller that keeps its samples' quaternions (the closed loop's tracker converts each capture once)."""
    span = t_b - t_a
    u = np.where(span > 0, (t - t_a) / np.where(span > 0, span, 1.0), 0.0)
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = quat_to_matrix(slerp(q_a, q_b, u))
    T[:, :3, 3] = (1 - u)[:, None] * p_a + u[:, None] * p_b
    T[:, 3, 3] = 1.0
    return T
