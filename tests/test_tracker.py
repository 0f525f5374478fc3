"""The tracker model of simulated object poses (pipelines/sim/tracker.py): rate, error, dropouts, latency,
ingest's synchronisation or the loop's causal stream for recordings, the causal hold or extrapolation and the
occlusion windows in the loop."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipelines.errors import PdxError
from pipelines.geometry.transforms import rotation_angle, rotvec_to_matrix
from pipelines.ingest.sync import pose_between
from pipelines.sim.tracker import LoopTracker, TrackerModel, captures, observe_all, synchronised_poses

DT = 0.01


def _moving(T: int, speed: float = 0.1) -> np.ndarray:
    """Two objects (T, 2, 4, 4): the first moving along x at ``speed`` m/s, the second (a goal) still."""
    poses = np.tile(np.eye(4), (T, 2, 1, 1))
    poses[:, 0, 0, 3] = speed * DT * np.arange(T)
    poses[:, 1, :3, 3] = [0.3, 0.2, 0.1]
    return poses


TRACKED = np.array([True, False])


def test_capture_times_run_at_the_rate_and_start_before_the_episode() -> None:
    model = TrackerModel(rate_hz=10.0, latency_s=0.05)
    t, frames = captures(model, 200, DT, np.random.default_rng(0))
    inside = t >= 0
    np.testing.assert_allclose(t[inside], frames[inside] * DT)  # on the control clock
    np.testing.assert_allclose(np.diff(t[inside][:-1]), 0.1, atol=DT)
    assert t[0] + model.latency_s <= 0 and (frames[~inside] == 0).all()  # usable at frame 0
    assert frames[-1] == 199 and t[-2] < 1.99  # one sample after the last frame


def test_an_interpolated_recording_holds_the_tracked_poses_synchronised_as_ingest_does() -> None:
    T = 400
    true = _moving(T)
    exact, valid = synchronised_poses(TrackerModel(exact=True), true, TRACKED, DT, np.random.default_rng(0))
    assert valid.all() and np.array_equal(exact, true)
    quiet = TrackerModel(position_error_m=0, rotation_error_rad=0, dropout=0, recording="interpolate")
    poses, valid = synchronised_poses(quiet, true, TRACKED, DT, np.random.default_rng(1))
    # linear motion sampled at 10 Hz and interpolated linearly: exact from the first sample in the episode to
    # the last frame (before it, a sample of the object at rest before the episode; this one moves at frame 0)
    assert valid.all()
    np.testing.assert_allclose(poses[10:], true[10:], atol=1e-9)
    model = TrackerModel(position_error_m=0.003, rotation_error_rad=0.035, dropout=0, recording="interpolate")
    poses, valid = synchronised_poses(model, true, TRACKED, DT, np.random.default_rng(2))
    err = poses[:, 0, :3, 3] - true[:, 0, :3, 3]
    # the error is piecewise linear between samples: it bends at the captures only, about 10 per second
    bends = np.abs(np.diff(err[:, 1], 2)) > 1e-9
    assert 0.9 * T * DT * 10 <= bends.sum() <= 1.1 * T * DT * 10 + 1
    # between samples it is an interpolation of sample errors of 3 mm: smaller than 3 mm, of that order
    assert 0.0015 < err.std() < 0.003
    angle = rotation_angle(poses[:, 0, :3, :3], true[:, 0, :3, :3])
    assert 0.02 < np.median(angle) < 0.08  # |error| of 3 axes at 0.035 rad each (about 0.05), interpolated
    np.testing.assert_array_equal(poses[:, 1], true[:, 1])  # the goal is known, not tracked
    # dropouts: most gaps are bridged (two missed samples at most), longer ones are invalid frames
    lossy = dataclasses.replace(model, dropout=0.5)
    poses, valid = synchronised_poses(lossy, true, TRACKED, DT, np.random.default_rng(3))
    assert 0 < (~valid[:, 0]).sum() < T / 2 and valid[:, 1].all()
    assert np.isnan(poses[~valid[:, 0], 0]).all() and np.isfinite(poses[valid[:, 0], 0]).all()


def test_the_loop_tracker_holds_the_newest_usable_sample() -> None:
    T = 300
    true = _moving(T)
    model = TrackerModel(position_error_m=0, rotation_error_rad=0, dropout=0, latency_s=0.05, extrapolate=False)
    tracker = LoopTracker(model, TRACKED, DT, T, np.random.default_rng(0))
    seen = np.array([tracker.observe(t, true[t])[0][0, 0, 3] for t in range(T)])
    # a new pose every 0.1 s; it is the object's position 0.05-0.15 s ago (latency plus the hold)
    changes = np.flatnonzero(np.diff(seen) != 0)
    np.testing.assert_allclose(np.diff(changes), 10)
    lag = (true[:, 0, 0, 3] - seen) / 0.1
    assert np.all(lag[20:] >= 0.05 - 1e-6) and np.all(lag[20:] <= 0.15 + 1e-6)
    assert np.isfinite(seen).all()  # the samples before the episode cover its first frames
    # errors: the reported positions differ from the truth at capture by the configured 3 mm per axis
    noisy = TrackerModel(position_error_m=0.003, rotation_error_rad=0.0, dropout=0, extrapolate=False)
    still = np.tile(np.eye(4), (T, 2, 1, 1))
    errors = []
    for seed in range(20):
        tracker = LoopTracker(noisy, TRACKED, DT, T, np.random.default_rng(seed))
        errors += [tracker.observe(t, still[t])[0][0, :3, 3] for t in range(0, T, 10)]
    assert np.std(errors) == pytest.approx(0.003, rel=0.15)


def _turning(T: int, speed: float = 0.1, spin: float = 1.0) -> np.ndarray:
    """``_moving``'s first object also turning about z at ``spin`` rad/s."""
    poses = _moving(T, speed)
    poses[:, 0, :3, :3] = rotvec_to_matrix(np.outer(spin * DT * np.arange(T), [0.0, 0.0, 1.0]))
    return poses


def test_pose_between_interpolates_and_extrapolates_at_constant_velocity() -> None:
    true = _turning(31)
    t = DT * np.arange(31)
    at = np.array([5, 15, 30])  # between the samples of frames 0 and 10, and 0.05 / 0.2 s past the second
    got = pose_between(t[[0, 0, 0]], true[[0, 0, 0], 0], t[[10, 10, 10]], true[[10, 10, 10], 0], t[at])
    np.testing.assert_allclose(got, true[at, 0], atol=1e-12)
    same = pose_between(t[[3]], true[[3], 0], t[[3]], true[[3], 0], t[[9]])
    np.testing.assert_allclose(same[0], true[3, 0], atol=1e-12)  # one sample: held


def test_the_loop_tracker_extrapolates_its_newest_samples_to_the_present() -> None:
    T = 300
    true = _turning(T)
    model = TrackerModel(position_error_m=0, rotation_error_rad=0, dropout=0, latency_s=0.05)
    assert model.extrapolate  # the default
    tracker = LoopTracker(model, TRACKED, DT, T, np.random.default_rng(0))
    seen = np.stack([tracker.observe(t, true[t])[0][0] for t in range(T)])
    # constant velocity from the second sample in the episode on (about 0.3 s): the present pose, though the
    # newest sample is 0.05-0.15 s old
    np.testing.assert_allclose(seen[30:], true[30:, 0], atol=1e-9)
    held = LoopTracker(dataclasses.replace(model, extrapolate=False), TRACKED, DT, T, np.random.default_rng(0))
    lagging = np.stack([held.observe(t, true[t])[0][0] for t in range(T)])
    assert np.all(true[30:, 0, 0, 3] - lagging[30:, 0, 3] > 0.1 * 0.05 - 1e-9)


def test_a_causal_recording_holds_what_the_loop_tracker_reports() -> None:
    T = 200
    true = _moving(T)
    model = TrackerModel(latency_s=0.05, dropout=0.1)
    assert model.recording == "causal"  # the default
    poses, valid = synchronised_poses(model, true, TRACKED, DT, np.random.default_rng(5))
    tracker = LoopTracker(model, TRACKED, DT, T, np.random.default_rng(5))
    loop = [tracker.observe(t, true[t]) for t in range(T)]
    np.testing.assert_array_equal(poses, np.stack([p for p, _ in loop]))
    np.testing.assert_array_equal(valid, np.stack([v for _, v in loop]))
    interpolated, _ = synchronised_poses(
        dataclasses.replace(model, recording="interpolate"), true, TRACKED, DT, np.random.default_rng(5)
    )
    assert not np.allclose(poses[valid], interpolated[valid], equal_nan=True)


def test_the_loop_tracker_loses_an_object_after_a_long_dropout() -> None:
    T = 400
    model = TrackerModel(position_error_m=0, rotation_error_rad=0, dropout=0.6)
    tracker = LoopTracker(model, TRACKED, DT, T, np.random.default_rng(4))
    valid = np.array([tracker.observe(t, _moving(1)[0])[1] for t in range(T)])
    assert valid[:, 1].all() and 0 < (~valid[:, 0]).sum() < T  # lost at times; the goal never


@pytest.mark.parametrize("mode", ["freeze", "remove", "drift"])
def test_occlusion_windows_act_on_what_the_tracker_reports(mode: str) -> None:
    T = 100
    true = _moving(T)
    tracker = LoopTracker(TrackerModel(exact=True), TRACKED, DT, T, np.random.default_rng(0))
    out = [tracker.observe(t, true[t]) for t in range(11)]
    tracker.occlude(10, 20, mode, drift_m_s=0.2)
    out += [tracker.observe(t, true[t]) for t in range(11, T)]
    poses, valid = np.stack([p for p, _ in out]), np.stack([v for _, v in out])
    inside = np.arange(11, 30)
    np.testing.assert_array_equal(poses[:11], true[:11])
    np.testing.assert_array_equal(poses[30:], true[30:])  # the window ends
    np.testing.assert_array_equal(poses[inside, 1], true[inside, 1])  # goal markers are not occluded
    if mode == "remove":
        assert not valid[inside, 0].any() and np.isnan(poses[inside, 0]).all()
    elif mode == "freeze":
        assert valid[inside].all() and np.allclose(poses[inside, 0], true[10, 0])
    else:
        moved = np.linalg.norm(poses[inside, 0, :3, 3] - true[10, 0, :3, 3], axis=1)
        np.testing.assert_allclose(moved, 0.2 * DT * (inside - 10))
    with pytest.raises(PdxError, match="occlusion-mode"):
        tracker.occlude(50, 5, "blink")


def test_trackers_in_lockstep_report_what_each_reports_alone() -> None:
    T, seeds = 150, [3, 4, 5, 6]
    model = TrackerModel(dropout=0.3)  # noisy, lossy, extrapolating: some frames extrapolate, some hold or lose
    true = np.stack([_turning(T, speed=0.05 * (k + 1), spin=0.5 * k) for k in range(len(seeds))], axis=1)
    alone = [LoopTracker(model, TRACKED, DT, T, np.random.default_rng(s)) for s in seeds]
    together = [LoopTracker(model, TRACKED, DT, T, np.random.default_rng(s)) for s in seeds]
    seen = []
    for t in range(T):
        if t == 40:  # occlusion windows of different kinds and lengths, some episodes none
            for trackers in (alone, together):
                trackers[0].occlude(t, 30, "drift", drift_m_s=0.1)
                trackers[2].occlude(t, 10, "remove")
        one = [tr.observe(t, true[t, b]) for b, tr in enumerate(alone)]
        seen.append(observe_all(together, t, true[t]))
        for (p, v), (q, w) in zip(one, seen[-1], strict=True):
            np.testing.assert_allclose(q, p, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(w, v)
    assert not seen[45][2][1][0] and seen[60][2][1][0]  # episode 2's object lost inside its window only
    drifted = np.linalg.norm(seen[69][0][0][0, :3, 3] - seen[39][0][0][0, :3, 3])
    assert drifted == pytest.approx(0.1 * 29 * DT)  # episode 0: the last report before its window, drifting


@pytest.mark.parametrize(
    "field, value, flag",
    [
        ("rate_hz", 0.0, "--tracker-rate"),
        ("rate_hz", 200.0, "--tracker-rate"),
        ("position_error_m", -0.1, "--tracker-position-error"),
        ("rotation_error_rad", 1.0, "--tracker-rotation-error"),
        ("dropout", 1.0, "--tracker-dropout"),
        ("latency_s", -1.0, "--tracker-latency"),
        ("recording", "offline", "--tracker-recording"),
    ],
)
def test_tracker_options_out_of_range_name_the_option(field: str, value: object, flag: str) -> None:
    with pytest.raises(PdxError, match=flag):
        dataclasses.replace(TrackerModel(), **{field: value}).check(DT)
