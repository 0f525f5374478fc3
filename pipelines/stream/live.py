"""Live featurising: incoming joint states and object poses -> one interaction frame per joint state, through
the same per-frame featuriser as ``pdx build-dataset`` (:func:`pipelines.dataset.interaction.compute_frames`).

A frame is made for each joint state, at its stamp, with each object's pose at that stamp as the stream
knows it then (a live stream cannot look ahead): with ``extrapolate`` (the default), the constant-velocity
path through the object's two latest accepted poses, when they are at most ``max_gap_s`` apart
(:func:`pipelines.ingest.sync.pose_between`, which ``pdx ingest`` interpolates with and the closed loop's
tracker extrapolates with), else the latest accepted pose held. A dataset's poses are interpolated between
captures around each frame, so a held pose is older than any pose its policy was trained on by up to a
capture interval plus the tracker's latency; extrapolating removes that lag for an object moving steadily,
at the price of noisier poses (the difference of two noisy samples; docs/stream.md). An object is tracked
while its latest pose message is accepted and at most ``max_pose_age_s`` older than the frame; otherwise its
pose is unknown and the proximity is NaN, never invented from a stale pose. Poses are checked as ``pdx ingest``
checks them (quaternion norm and rigidity within ``rigid_tol``, repaired by re-orthonormalising), mapped to the
robot base frame by ``T_base_cam`` when given. What cannot be used is counted, never fatal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipelines.dataset.interaction import Scene, compute_frames, phase_label
from pipelines.geometry.transforms import orthonormalise, rigidity_error
from pipelines.ingest.step import poses_from_values
from pipelines.ingest.sync import SyncConfig, pose_between
from pipelines.stream.messages import JointState, Malformed, ObjectPose


@dataclass
class Counters:
    """What the stream could not use, or noticed, so far."""

    frames: int = 0
    malformed: int = 0
    out_of_order: int = 0  # joint states or poses older than the latest of their stream (dropped)
    gaps: int = 0  # joint-state intervals longer than the gap limit
    rejected_poses: int = 0  # bad quaternion or not rigid
    unknown_objects: int = 0  # poses of an object the scene does not have

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


@dataclass
class LiveFrame:
    """One processed frame: metres, robot base frame; ``arrival`` is ``time.perf_counter()`` when its joint
    state arrived, ``received`` the same moment in UNIX seconds."""

    seq: int
    stamp: float
    arrival: float
    received: float
    hand: np.ndarray  # (N_h, 3) float32
    eta: np.ndarray  # (N_h,) float32, NaN while a contact object is not tracked
    prox: np.ndarray | None  # (K,) gamma, None while not tracked
    phase: int | None
    poses: np.ndarray  # (O, 4, 4), NaN where not tracked
    tracked: np.ndarray  # (O,) bool
    pose_age: np.ndarray  # (O,) seconds since the latest pose message (inf: none yet)


@dataclass
class _Track:
    stamp: float = -np.inf  # of the latest pose message
    pose: np.ndarray = field(default_factory=lambda: np.full((4, 4), np.nan))
    ok: bool = False  # the latest pose message was accepted and says tracked
    before: tuple[float, np.ndarray] | None = None  # the accepted pose before it in the same tracked run

    def at(self, stamp: float, max_gap_s: float | None) -> np.ndarray:
        """The pose (4, 4) at ``stamp``: extrapolated (or interpolated) through the two latest accepted poses
        when they are at most ``max_gap_s`` apart (None: never), else the latest held."""
        if max_gap_s is None or self.before is None or self.stamp - self.before[0] > max_gap_s:
            return self.pose
        t_a, T_a = self.before
        return pose_between(np.array([t_a]), T_a[None], np.array([self.stamp]), self.pose[None], np.array([stamp]))[0]


class LiveFeaturiser:
    """The state of a live stream: the scene, each object's latest pose, the counters."""

    def __init__(
        self,
        scene: Scene,
        tau_palm: float,
        max_pose_age_s: float,
        gap_s: float,
        T_base_cam: np.ndarray | None = None,
        rigid_tol: float = 0.01,
        extrapolate: bool = True,
        max_extrapolation_gap_s: float = SyncConfig().max_pose_gap_s,
    ) -> None:
        self.scene, self.tau_palm = scene, tau_palm
        self.max_gap_s = max_extrapolation_gap_s if extrapolate else None
        self.max_pose_age_s, self.gap_s, self.rigid_tol = max_pose_age_s, gap_s, rigid_tol
        self.T_base_cam = T_base_cam
        self.counters = Counters()
        self._tracks = {n: _Track() for n in scene.object_names}
        self._last_stamp = -np.inf
        self._order: dict[tuple[str, ...], np.ndarray] = {}
        self.contact = np.zeros(len(scene.object_names), bool)
        self.contact[scene.contact_objects] = True

    def malformed(self) -> None:
        self.counters.malformed += 1

    def pose(self, msg: ObjectPose) -> None:
        """Take an object pose (position metres, quaternion x, y, z, w)."""
        track = self._tracks.get(msg.name)
        if track is None:
            self.counters.unknown_objects += 1
            return
        if msg.stamp < track.stamp:
            self.counters.out_of_order += 1
            return
        previous = (track.stamp, track.pose) if track.ok and msg.stamp > track.stamp else None
        track.stamp, track.ok, track.before = msg.stamp, False, None
        if not msg.tracked:
            return
        T, norms = poses_from_values(np.concatenate([msg.position, msg.quat_xyzw])[None])
        if self.T_base_cam is not None:
            T = self.T_base_cam @ T
        if abs(norms[0] - 1.0) > self.rigid_tol or rigidity_error(T)[0] > self.rigid_tol:
            self.counters.rejected_poses += 1
            return
        track.pose, track.ok, track.before = orthonormalise(T)[0], True, previous

    def _joint_order(self, names: tuple[str, ...]) -> np.ndarray:
        order = self._order.get(names)
        if order is None:
            index = {n: i for i, n in enumerate(names)}
            lacking = [j for j in self.scene.joint_names if j not in index]
            if lacking:
                raise Malformed(f"the joint state lacks {', '.join(lacking[:4])}{' ...' if len(lacking) > 4 else ''}")
            order = np.array([index[j] for j in self.scene.joint_names])
            self._order[names] = order
        return order

    def joint_state(self, msg: JointState, arrival: float, received: float) -> LiveFrame | None:
        """The frame of a joint state (None when it is dropped: out of order, or malformed)."""
        try:
            q = msg.position[self._joint_order(msg.names)]
        except Malformed:
            self.counters.malformed += 1
            return None
        if msg.stamp <= self._last_stamp:
            self.counters.out_of_order += 1
            return None
        if msg.stamp - self._last_stamp > self.gap_s and np.isfinite(self._last_stamp):
            self.counters.gaps += 1
        self._last_stamp = msg.stamp
        tracks = list(self._tracks.values())
        age = np.array([msg.stamp - t.stamp for t in tracks])
        tracked = np.array([t.ok for t in tracks]) & (age <= self.max_pose_age_s)
        poses = np.full((len(tracks), 4, 4), np.nan)
        for o in np.flatnonzero(tracked):
            poses[o] = tracks[o].at(msg.stamp, self.max_gap_s)
        block = compute_frames(self.scene, q[None], poses[None], tracked[None])
        known = bool(tracked[self.contact].all())
        prox = block.prox[0] if known else None
        phase = None
        if known:
            regions = self.scene.regions
            phase = int(phase_label(block.prox, regions.palm, regions.sizes, self.tau_palm)[0])
        n_h = len(self.scene.samples.points)
        self.counters.frames += 1
        return LiveFrame(
            seq=self.counters.frames - 1,
            stamp=msg.stamp,
            arrival=arrival,
            received=received,
            hand=block.point_cloud[0, :n_h],
            eta=block.hand_eta[0],
            prox=prox,
            phase=phase,
            poses=poses,
            tracked=tracked,
            pose_age=np.maximum(age, 0.0),
        )
