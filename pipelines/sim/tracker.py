"""A model of the object-pose tracker a real recording has (FoundationPose on RGB-D, seed Sec. 4.1), over the
simulator's true poses (4x4, metres, robot base frame).

The tracker samples every tracked object (not the goal markers: a task knows its goal) at ``rate_hz`` from a
random phase. Each sample carries a Gaussian position error (``position_error_m`` per axis) and a rotation error
(a rotation vector with ``rotation_error_rad`` per axis), and is lost with probability ``dropout``. The tracker
was running before the episode began, so samples of the resting object exist before frame 0.

- **The loop** (:class:`LoopTracker`): causal. A sample can be used ``latency_s`` after its capture. The newest
  two usable samples are extrapolated at constant velocity to the present (``extrapolate``; off: the newest is
  held until the next one arrives). An object whose newest usable sample was captured more than ``latency_s +
  max_pose_gap_s`` ago is lost (NaN pose). Occlusion windows (``freeze``, ``remove``, ``drift``) act on what it
  reports.
- **Recordings** (:func:`synchronised_poses`): ``recording = "causal"`` (the default) stores what the loop's
  tracker would have reported at each frame, so training sees the observations the loop gives.
  ``"interpolate"``: the samples go through ``pdx ingest``'s synchronisation (:mod:`pipelines.ingest.sync`: the
  outlier check, linear/SLERP interpolation onto the control clock, frames in a gap longer than
  ``max_pose_gap_s`` invalid), stamped at capture, so latency does not enter — what a real recording processed
  offline holds, and 0.05-0.15 s fresher than anything the loop can see (docs/sim.md).

``exact`` is the privileged setting: the true pose at every control step, no tracker. The defaults are argued in
docs/sim.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.errors import PdxError
from pipelines.geometry.transforms import matrix_to_quat, rotvec_to_matrix
from pipelines.ingest.sync import SyncConfig, check_poses, pose_between_quat, resample_poses
from pipelines.step_params import param

OCCLUSION_MODES = ("freeze", "remove", "drift")
TRACKER_RECORDINGS = ("interpolate", "causal")
TRACKER_STREAM = 7  # the tracker's random stream of an episode: default_rng([episode seed, TRACKER_STREAM])


@dataclass(frozen=True)
class TrackerModel:
    """How the object poses of a simulated episode are measured (docs/sim.md, "Tracked object poses")."""

    exact: bool = param(
        False,
        help="Privileged: the simulator's exact object poses at every control step instead of the tracker model.",
        flag="--exact-poses",
    )
    rate_hz: float = param(10.0, help="Tracker rate, Hz.", flag="--tracker-rate")
    position_error_m: float = param(
        0.003, help="Tracker position error, m (standard deviation per axis).", flag="--tracker-position-error"
    )
    rotation_error_rad: float = param(
        0.035, help="Tracker rotation error, rad (standard deviation about each axis).", flag="--tracker-rotation-error"
    )
    dropout: float = param(0.02, help="Chance that a tracker sample is lost.", flag="--tracker-dropout")
    latency_s: float = param(
        0.05,
        help="Seconds from a sample's capture until the policy can use it (the loop, and causal recordings).",
        flag="--tracker-latency",
    )
    recording: str = param(
        "causal",
        help="How a recording's poses reach the control clock: causal (what the loop's tracker reports at each "
        "frame: the training data see the loop's latency) or interpolate (ingest's synchronisation of the samples "
        "stamped at capture, as a real recording's offline processing).",
        flag="--tracker-recording",
    )
    extrapolate: bool = param(
        True,
        help="In the loop: the newest two samples extrapolated at constant velocity to the present (latency "
        "compensation) instead of the newest held.",
        flag="--tracker-extrapolate",
    )

    def check(self, dt: float) -> None:
        """A PdxError naming the option that is out of range (``dt``: the control period, s)."""
        if not 0 < self.rate_hz <= 1 / dt + 1e-9:
            raise PdxError(f"--tracker-rate must be in (0, {1 / dt:g}] Hz (the control rate), got {self.rate_hz:g}")
        if not 0 <= self.position_error_m <= 0.05:
            raise PdxError(f"--tracker-position-error must be in [0, 0.05] m, got {self.position_error_m:g}")
        if not 0 <= self.rotation_error_rad <= 0.5:
            raise PdxError(f"--tracker-rotation-error must be in [0, 0.5] rad, got {self.rotation_error_rad:g}")
        if not 0 <= self.dropout < 1:
            raise PdxError(f"--tracker-dropout must be in [0, 1), got {self.dropout:g}")
        if not 0 <= self.latency_s <= 1:
            raise PdxError(f"--tracker-latency must be in [0, 1] s, got {self.latency_s:g}")
        if self.recording not in TRACKER_RECORDINGS:
            raise PdxError(
                f"--tracker-recording must be one of {', '.join(TRACKER_RECORDINGS)}, got '{self.recording}'"
            )


def captures(model: TrackerModel, steps: int, dt: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Capture times (K,) s and the control frame each sees (K,) of an episode of ``steps`` frames: every 1/rate
    from a random phase, on the control clock (a capture sees the state of the nearest frame and is stamped
    with its time). The tracker runs before and after the robot's recording: the samples of the resting object
    before frame 0 that are usable at frame 0 (at least one), and one of the last frame after the end."""
    period = 1.0 / model.rate_hz
    phase = rng.uniform(0, period)
    before = 1 + int(np.ceil(model.latency_s / period))
    inside = int(np.floor(((steps - 1) * dt - phase) / period + 1e-9)) + 1
    raw = phase + period * np.arange(-before, max(inside, 0) + 1)
    frames = np.clip(np.round(raw / dt).astype(np.int64), 0, steps - 1)
    times = np.where(raw < 0, raw, frames * dt)
    keep = np.r_[True, np.diff(times) > 1e-9]  # rates near the control rate: one sample a frame at most
    return times[keep], frames[keep]


@dataclass(frozen=True)
class SampleErrors:
    """The errors of K samples of O objects: position (K, O, 3) m, rotation (K, O, 3, 3), kept (K, O)."""

    position: np.ndarray
    rotation: np.ndarray
    kept: np.ndarray

    def apply(self, true: np.ndarray) -> np.ndarray:
        """The measured poses (K, O, 4, 4) of the true ones at capture (K, O, 4, 4)."""
        out = true.copy()
        out[..., :3, 3] += self.position
        out[..., :3, :3] = self.rotation @ true[..., :3, :3]
        return out


def sample_errors(model: TrackerModel, samples: int, objects: int, rng: np.random.Generator) -> SampleErrors:
    """The errors of ``samples`` captures of ``objects`` objects, drawn in a fixed order (position, rotation, loss)."""
    position = rng.normal(0.0, model.position_error_m, (samples, objects, 3))
    rotation = rotvec_to_matrix(rng.normal(0.0, model.rotation_error_rad, (samples, objects, 3)))
    kept = rng.random((samples, objects)) >= model.dropout
    return SampleErrors(position, rotation, kept)


def synchronised_poses(
    model: TrackerModel,
    true: np.ndarray,
    tracked: np.ndarray,
    dt: float,
    rng: np.random.Generator,
    sync: SyncConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """What a recording's episode holds for the true poses ``true`` (T, O, 4, 4) on its control clock (step
    ``dt`` s): of the objects ``tracked`` (O,) bool, what the loop's tracker reports at each frame (``causal``) or
    the tracker's samples synchronised as ``pdx ingest`` does (``interpolate``). Returns poses (T, O, 4, 4) (NaN
    where invalid; the untracked ones exact) and validity (T, O)."""
    T = len(true)
    if model.exact:
        return true.copy(), np.ones(true.shape[:2], bool)
    sync = sync or SyncConfig()
    if model.recording == "causal":
        loop = LoopTracker(model, tracked, dt, T, rng, sync.max_pose_gap_s)
        observed = [loop.observe(t, true[t]) for t in range(T)]
        return np.stack([o[0] for o in observed]), np.stack([o[1] for o in observed])
    times, frames = captures(model, T, dt, rng)
    objects = np.flatnonzero(tracked)
    errors = sample_errors(model, len(times), len(objects), rng)
    measured = errors.apply(true[frames][:, objects])
    out, valid = true.copy(), np.ones(true.shape[:2], bool)
    grid = np.arange(T) * dt
    for j, o in enumerate(objects):
        keep = errors.kept[:, j]
        checked = check_poses(times[keep], measured[keep, j], sync)
        out[:, o], valid[:, o] = resample_poses(times[keep], checked.poses, checked.accepted, grid, sync.max_pose_gap_s)
    return out, valid


class LoopTracker:
    """The tracker of one closed-loop episode (module docstring): ``observe(t, true)`` once per control frame t,
    in order from 0, gives the poses the policy may use then. ``occlude`` starts an occlusion window."""

    def __init__(
        self,
        model: TrackerModel,
        tracked: np.ndarray,
        dt: float,
        steps: int,
        rng: np.random.Generator,
        max_gap_s: float = SyncConfig().max_pose_gap_s,
    ) -> None:
        self.model, self.dt, self.max_gap_s = model, dt, max_gap_s
        self.objects = np.flatnonzero(tracked)
        self.times, self.frames = captures(model, steps, dt, rng)
        self.errors = sample_errors(model, len(self.times), len(self.objects), rng)
        direction = rng.normal(size=(len(self.objects), 3))
        self.drift_direction = direction / np.linalg.norm(direction, axis=1, keepdims=True)
        self.captured = np.full((len(self.times), len(self.objects), 4, 4), np.nan)
        self.captured_q = np.full((len(self.times), len(self.objects), 4), np.nan)  # their rotations' quaternions
        self.window: tuple[int, int, str, float] | None = None
        self.held: np.ndarray | None = None
        self.last: np.ndarray | None = None
        self.t = -1

    def occlude(self, start: int, frames: int, mode: str, drift_m_s: float = 0.0) -> None:
        """An occlusion of the tracked objects after frame ``start`` (which is reported as usual) until frame
        ``start + frames`` (excluded): ``freeze`` reports the pose of frame ``start``, ``remove`` reports the objects
        lost, ``drift`` reports that pose moving at ``drift_m_s`` m/s along a direction fixed per episode."""
        if mode not in OCCLUSION_MODES:
            raise PdxError(f"--occlusion-mode must be one of {', '.join(OCCLUSION_MODES)}, got '{mode}'")
        if self.last is None:
            raise PdxError("occlude: no frame observed yet")
        self.window, self.held = (start, frames, mode, drift_m_s), self.last.copy()

    def _select(self, t: int, true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Frame t's reports before extrapolation: the tracked objects' newest usable samples (O_t, 4, 4), NaN
        where lost, and the objects ``j`` to extrapolate from their samples ``a`` to ``b`` (indices) to now."""
        if t <= self.t:
            raise PdxError(f"LoopTracker.observe: frame {t} after frame {self.t}")
        self.t = t
        none = np.zeros(0, np.int64)
        if self.model.exact:
            return true[self.objects].copy(), none, none, none
        new = (self.frames <= t) & np.isnan(self.captured[:, 0, 0, 0])
        if new.any():
            at_capture = np.broadcast_to(true[self.objects], (int(new.sum()), *true[self.objects].shape))
            errors = SampleErrors(self.errors.position[new], self.errors.rotation[new], self.errors.kept[new])
            self.captured[new] = errors.apply(np.array(at_capture))
            self.captured_q[new] = matrix_to_quat(self.captured[new][..., :3, :3])
        now = t * self.dt
        usable = (self.times + self.model.latency_s <= now + 1e-9) & (self.frames <= t)
        out = np.full((len(self.objects), 4, 4), np.nan)
        # per object, the newest usable kept sample and the one before it (-1: none)
        avail = usable[:, None] & self.errors.kept
        index = np.arange(len(self.times))[:, None]
        last = np.where(avail, index, -1).max(axis=0)
        before = np.where(avail & (index < last), index, -1).max(axis=0)
        j = np.flatnonzero((last >= 0) & (now - self.times[last] <= self.model.latency_s + self.max_gap_s + 1e-9))
        out[j] = self.captured[last[j], j]
        if not self.model.extrapolate:
            return out, none, none, none
        j = j[(before[j] >= 0) & (self.times[last[j]] - self.times[before[j]] <= self.max_gap_s)]
        return out, j, before[j], last[j]

    def _report(self, t: int, true: np.ndarray, reported: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`observe`'s result from the tracked objects' reports (O_t, 4, 4) at frame t."""
        if self.window is not None:
            start, frames, mode, speed = self.window
            if start < t < start + frames:
                if mode == "remove":
                    reported = np.full_like(reported, np.nan)
                else:
                    reported = self.held.copy()
                    if mode == "drift":
                        reported[:, :3, 3] += self.drift_direction * speed * (t - start) * self.dt
        self.last = reported
        out = true.copy()
        out[self.objects] = reported
        return out, ~np.isnan(out[:, 0, 0])

    def observe(self, t: int, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The poses (O, 4, 4) and validity (O,) at frame ``t`` of the true poses ``true`` (O, 4, 4): the tracked
        objects as the tracker reports them (occlusion windows applied), the others exact."""
        return observe_all([self], t, true[None])[0]


def observe_all(trackers: list[LoopTracker], t: int, true: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """``trackers[b].observe(t, true[b])`` for each of B episodes stepped in lockstep (``true`` (B, O, 4, 4)),
    the constant-velocity extrapolations of them all in one call: the same poses as one call each (the
    extrapolation is row by row)."""
    selected = [tr._select(t, pose) for tr, pose in zip(trackers, true, strict=True)]
    rows = []  # per episode with objects to extrapolate: (b, j, pose_between_quat's arguments for them)
    for b, (tr, (_, j, a, c)) in enumerate(zip(trackers, selected, strict=True)):
        if len(j):
            sample_a = (tr.times[a], tr.captured_q[a, j], tr.captured[a, j, :3, 3])
            sample_c = (tr.times[c], tr.captured_q[c, j], tr.captured[c, j, :3, 3])
            rows.append((b, j, (*sample_a, *sample_c, np.full(len(j), t * tr.dt))))
    if rows:
        poses = pose_between_quat(*(np.concatenate(arg) for arg in zip(*(r[2] for r in rows), strict=True)))
        at = np.cumsum([0] + [len(j) for _, j, _ in rows])
        for k, (b, j, _) in enumerate(rows):
            selected[b][0][j] = poses[at[k] : at[k + 1]]
    return [tr._report(t, pose, s[0]) for tr, pose, s in zip(trackers, true, selected, strict=True)]
