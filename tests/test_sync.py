"""Synchronisation maths: analytic cases and properties (hypothesis) of timestamps and pose streams."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.geometry.rotations import random_rotations, rotvec_to_matrix
from pipelines.geometry.transforms import (
    matrix_to_quat,
    orthonormalise,
    quat_to_matrix,
    rigidity_error,
    rotation_angle,
    slerp,
)
from pipelines.ingest.sync import (
    CLOCK_EDGE_TOL_S,
    SyncConfig,
    check_poses,
    clean_timestamps,
    control_clock,
    median_rate,
    resample_linear,
    resample_poses,
)


def _pose(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def test_quaternion_round_trip() -> None:
    Rs = np.stack(random_rotations(200, np.random.default_rng(0)))
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(Rs)), Rs, atol=1e-12)


def test_slerp_halfway_about_z() -> None:
    q0 = matrix_to_quat(np.eye(3))[None]
    q1 = matrix_to_quat(rotvec_to_matrix(np.array([0, 0, 1.0])))[None]
    mid = quat_to_matrix(slerp(q0, q1, np.array([0.5])))[0]
    np.testing.assert_allclose(mid, rotvec_to_matrix(np.array([0, 0, 0.5])), atol=1e-12)


def test_orthonormalise_repairs_small_errors() -> None:
    T = _pose(rotvec_to_matrix(np.array([0.2, 0.1, -0.3])), [1, 2, 3])
    noisy = T + np.random.default_rng(1).normal(0, 1e-4, (4, 4)) * np.r_[np.ones(3), 0][:, None]
    fixed = orthonormalise(noisy)
    assert rigidity_error(fixed) < 1e-12
    assert rotation_angle(fixed[:3, :3], T[:3, :3]) < 1e-3


def test_clean_timestamps_counts() -> None:
    t = np.array([0.0, 0.1, 0.1, 0.3, 0.2, 0.4])
    c = clean_timestamps(t, np.arange(6.0)[:, None])
    np.testing.assert_array_equal(c.t, [0.0, 0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(c.values[:, 0], [0, 1, 4, 3, 5])  # the first of a duplicate is kept
    assert c.duplicates == 1 and c.non_monotonic == 1


@settings(deadline=None)
@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=200))
def test_clean_timestamps_properties(times: list[float]) -> None:
    t = np.array(times)
    c = clean_timestamps(t, np.arange(len(t), dtype=float)[:, None])
    assert np.all(np.diff(c.t) > 0)
    assert len(c.t) + c.duplicates == len(t)
    assert set(c.t) == set(t)
    np.testing.assert_array_equal(t[c.values[:, 0].astype(int)], c.t)


def test_control_clock_and_linear_resampling_are_exact_on_lines() -> None:
    ts, ta = np.linspace(0, 2, 61), np.linspace(0.05, 2.2, 40)
    grid = control_clock(ts, ta, 30.0)
    assert grid[0] == 0.05 and grid[-1] <= 2.0 and np.allclose(np.diff(grid), 1 / 30)
    vals = np.stack([3 * ts + 1, -ts], axis=1)
    np.testing.assert_allclose(resample_linear(ts, vals, grid), np.stack([3 * grid + 1, -grid], 1), atol=1e-12)


def _trajectory(t: np.ndarray) -> np.ndarray:
    return np.stack([_pose(rotvec_to_matrix(np.array([0.0, 0.0, 0.8 * ti])), [0.3 * ti, 0.1, 0.05 * ti]) for ti in t])


def test_resample_poses_gaps_and_exact_samples() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.3, 1.0, 1.1])  # 0.7 s dropout between 0.3 and 1.0
    T = _trajectory(t)
    grid = np.array([0.0, 0.05, 0.2, 0.5, 1.05, 1.2, -0.1])
    out, valid = resample_poses(t, T, np.ones(len(t), bool), grid, 0.35)
    np.testing.assert_array_equal(valid, [True, True, True, False, True, False, False])
    np.testing.assert_allclose(out[2], T[2], atol=1e-12)
    np.testing.assert_allclose(out[1], _trajectory(np.array([0.05]))[0], atol=1e-12)  # linear + SLERP exact here
    assert np.isnan(out[3]).all()


def test_rejected_samples_are_not_bridged() -> None:
    t = np.arange(0, 1.0, 0.1)
    accepted = np.ones(len(t), bool)
    accepted[4] = False
    grid = np.arange(0, 0.9, 1 / 30)
    _, valid = resample_poses(t, _trajectory(t), accepted, grid, 0.35)
    assert not valid[(grid > 0.3 + 1e-9) & (grid < 0.5 - 1e-9)].any()
    assert valid[(grid <= 0.3) | (grid >= 0.5)].all()


def test_check_poses_finds_a_spike_and_a_non_rigid_matrix() -> None:
    t = np.arange(0, 3.0, 0.1)
    T = _trajectory(t)
    T[12, :3, 3] += [0.4, 0.0, 0.0]  # 4 m/s in and out
    T[20, :3, :3] *= 1.2  # not a rotation
    T[25, :3, :3] += 1e-4  # nearly one: repaired
    check = check_poses(t, T, SyncConfig())
    assert np.flatnonzero(~check.accepted).tolist() == [12, 20]
    assert check.outliers == 1 and check.non_rigid == 1 and check.repaired == 1
    assert rigidity_error(check.poses[25]) < 1e-9


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.02, 0.3), min_size=3, max_size=40), st.integers(0, 2**31 - 1))
def test_slow_streams_have_no_outliers_and_valid_frames_are_rigid(steps: list[float], seed: int) -> None:
    t = np.cumsum(steps)
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.stack([_pose(rotvec_to_matrix(axis * 1.5 * ti), rng.uniform(-1e-3, 1e-3, 3) + 0.5 * ti * axis) for ti in t])
    check = check_poses(t, T, SyncConfig())
    assert check.accepted.all()
    grid = np.linspace(t[0] - 0.1, t[-1] + 0.1, 97)
    out, valid = resample_poses(t, check.poses, check.accepted, grid, 0.35)
    assert not valid[(grid < t[0] - CLOCK_EDGE_TOL_S) | (grid > t[-1] + CLOCK_EDGE_TOL_S)].any()
    if valid.any():
        assert rigidity_error(out[valid]).max() < 1e-9


def test_a_frame_a_rounding_error_past_the_last_pose_sample_is_valid() -> None:
    """The control clock's last frame can land 2e-13 s after the last pose sample (a sum of rounded
    intervals): within CLOCK_EDGE_TOL_S it is valid and holds that sample's pose; past it, it is not."""
    t = np.arange(31) / 30.0
    T = _trajectory(t)
    edge = CLOCK_EDGE_TOL_S
    grid = np.array([t[0] - 2e-13, 0.5, t[-1] + 2e-13, t[-1] + 0.5 * edge, t[-1] + 2 * edge, t[0] - 2 * edge])
    out, valid = resample_poses(t, T, np.ones(len(t), bool), grid, 0.35)
    np.testing.assert_array_equal(valid, [True, True, True, True, False, False])
    np.testing.assert_allclose(out[0], T[0], atol=1e-12)
    np.testing.assert_allclose(out[2], T[-1], atol=1e-12)
    np.testing.assert_allclose(out[3], T[-1], atol=1e-12)
    # the same edge through the real clock: a 30 Hz pose stream over the same span as the control clock
    ts = 0.1 + np.arange(301) * (1 / 30.0)
    grid = control_clock(ts, ts, median_rate(ts))
    tp = np.linspace(ts[0], ts[-1], 151)
    _, valid = resample_poses(tp, _trajectory(tp), np.ones(len(tp), bool), grid, 0.35)
    assert valid.all()
