"""``pdx sim record``: expert demonstrations in the simulator -> an ``episodes`` artifact + exported assets.

Each episode runs the task's expert from ``env.reset(seed)`` for the task's full length and
records, per control step (100 Hz), the joint positions before the step, the joint targets sent
(the action) and the tracked bodies' poses — what ``pdx ingest`` makes of a real recording: the objects' poses
as a tracker measures them, synchronised as ingest does (``sim.tracker``; ``--exact-poses``: the true ones). Only
episodes the expert solves are kept (a failed demonstration is not a demonstration); seeds are
tried in order from ``seed`` until ``episodes`` succeed, and a task whose expert succeeds on fewer
than half of its tries is refused as soon as its tries show it (:func:`solves_under_half`).

``noise`` > 0 records DART-style recoveries: the arm joint targets (Pen, which has no arm: every target)
that are *executed* carry smooth Gaussian noise (standard deviation ``noise`` rad or m, correlation
``NOISE_CORRELATION`` per step), while the recorded action stays the expert's own target for the state
it saw, so the data show how the expert brings a perturbed arm back (docs/sim.md).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.artifacts import (
    EPISODES,
    EXPERT_POLICY,
    SCENE_CLOUD,
    ArtifactWriter,
    InputRecord,
    artifact_input,
    file_input,
    open_artifact,
    plan_output,
)
from pipelines.errors import PdxError
from pipelines.ingest.step import Episode, generated_episode, split_flags, write_episodes
from pipelines.sim.expert_policy import TRAINABLE
from pipelines.sim.experts import EXPERTS, SHIPPED_PEN_POLICY, make_expert
from pipelines.sim.export import SAMPLE_ROOT, export_assets
from pipelines.sim.robot import SimRobot
from pipelines.sim.scene_camera import SceneCamera, scene_setup
from pipelines.sim.tasks import SUCCESS_RULES, TaskSpec, simulator, task_spec
from pipelines.sim.tracker import TRACKER_STREAM, TrackerModel, synchronised_poses
from pipelines.step_params import INPUT, OUTPUT, param, recipe_params
from pipelines.workers import Call, stream_calls

Progress = Callable[[str], None]
POSES_FRAME = "base (simulator world)"
NOISE_CORRELATION = 0.9  # AR(1) coefficient of the executed-action noise per control step (~0.1 s)


REFUSAL_LEVEL = 0.05  # the one-sided binomial test's level at which an expert is taken to solve under half


def solves_under_half(solved: int, tries: int, level: float = REFUSAL_LEVEL) -> bool:
    """Whether ``solved`` of ``tries`` show that the expert solves under half of its tries: an expert that
    solved half would solve this few or fewer with probability under ``level`` (one-sided binomial test). 0 of
    5 is refused, 2 of 5 is not (an expert at 55 % solves 2 or fewer of 5 four times in ten), 14 of 40 is."""
    return sum(math.comb(tries, k) for k in range(solved + 1)) / 2**tries < level


@dataclass(frozen=True)
class RecordRequest:
    """What to record, declared once (:mod:`pipelines.step_params`: the CLI options, the pipeline-file keys
    and the recipe come from here)."""

    task: str = param(help=f"Task with an expert ({', '.join(sorted(EXPERTS))}).", flag="")
    episodes: int = param(30, help="Successful expert episodes to record.", flag="-n --episodes")
    seed: int = param(0, help="First environment seed; seeds are tried in order.")
    val_fraction: float = param(0.2, help="Share of episodes held out for validation.")
    split_seed: int = param(0, help="Seed of the train/validation split.")
    noise: float = param(
        0.0,
        help="DART-style recoveries: std (rad or m) of smooth noise on the executed arm targets; the recorded "
        "action stays the expert's.",
        recipe=False,
    )
    workers: int = param(
        1,
        help="Expert episodes run at once, each in a process of its own (the recording is the same).",
        recipe=False,
    )
    scene_cloud: bool = param(
        False,
        help="Also record each frame's scene cloud from the task's depth camera (the dp3 variant's observation; "
        "docs/sim.md).",
    )
    tracker: TrackerModel = param(
        default_factory=TrackerModel, help="How the object poses are measured (docs/sim.md).", key=""
    )
    expert_policy: Path | None = param(
        None,
        help="Pen: the expert-policy artifact to record with (pdx sim train-expert; default: the one pdx ships).",
        relative_to=INPUT,
        recipe=False,  # its digest is an input of the recording
    )
    assets: Path | None = param(
        None,
        help="Folder for the exported hand model and object artifacts (default: TASK-assets beside the output).",
        relative_to=OUTPUT,
        recipe=False,
    )

    def assets_folder(self, out: Path) -> Path:
        """Where the assets go for output ``out``."""
        return self.assets if self.assets is not None else out.parent / f"{self.task}-assets"

    def check(self) -> TaskSpec:
        spec = task_spec(self.task)
        if self.task not in EXPERTS:
            raise PdxError(f"task '{self.task}' has no expert (experts: {', '.join(sorted(EXPERTS))})")
        if self.expert_policy is not None and self.task not in TRAINABLE:
            trained = ", ".join(TRAINABLE)
            raise PdxError(f"--expert-policy: task '{self.task}' has a scripted expert (trained: {trained})")
        if self.episodes < 1:
            raise PdxError(f"-n must be 1 or more, got {self.episodes}")
        if not 0 <= self.val_fraction < 1:
            raise PdxError(f"--val-fraction must be in [0, 1), got {self.val_fraction}")
        if self.workers < 1:
            raise PdxError(f"--workers must be 1 or more, got {self.workers}")
        if not 0 <= self.noise <= 0.2:
            raise PdxError(f"--noise must be in [0, 0.2] rad, got {self.noise}")
        self.tracker.check(spec.control_dt)
        return spec

    def policy_input(self) -> list[InputRecord]:
        """The expert policy the recording runs (a task whose expert is trained), checked, as an input record."""
        if self.task not in TRAINABLE:
            return []
        path = self.expert_policy if self.expert_policy is not None else SHIPPED_PEN_POLICY
        return [artifact_input("expert-policy", open_artifact(path, EXPERT_POLICY))]

    def params(self) -> dict[str, Any]:
        mujoco, _ = simulator()
        import gymnasium_robotics

        return {
            **recipe_params(self),
            "mujoco": mujoco.__version__,
            **({"noise": self.noise, "noise_correlation": NOISE_CORRELATION} if self.noise else {}),
            **({"scene_camera": scene_setup(task_spec(self.task)).to_json()} if self.scene_cloud else {}),
            "gymnasium_robotics": gymnasium_robotics.__version__,
        }


@dataclass
class Rollout:
    """One simulated episode: per-step arrays and how often the goal was achieved."""

    joint_pos: np.ndarray  # (T, J)
    action: np.ndarray  # (T, A)
    object_pose: np.ndarray  # (T, O, 4, 4)
    achieved: np.ndarray  # (T,) bool, goal achieved after that step
    scene_cloud: np.ndarray | None = None  # (T, points, 3) float32 the depth camera's, when recorded

    def success(self, rule: str, spec: TaskSpec) -> bool:
        """``steps``: goal achieved on more than ``spec.success_steps`` steps (mj_envs / VRL3);
        ``end``: achieved after the last step (the DP3 runner)."""
        if rule not in SUCCESS_RULES:
            raise PdxError(f"--success must be one of {', '.join(SUCCESS_RULES)}, got '{rule}'")
        return bool(self.achieved[-1]) if rule == "end" else int(self.achieved.sum()) > spec.success_steps


def expert_rollout(
    robot: SimRobot, expert: Any, seed: int, noise: float = 0.0, camera: SceneCamera | None = None
) -> Rollout:
    """Run the expert for one full episode from ``reset(seed)``; with ``noise`` the executed arm targets
    are perturbed (AR(1) Gaussian, seeded by ``seed``) and the recorded action is the expert's; with ``camera``
    each frame's scene cloud is kept (seen when the joints are read)."""
    obs = robot.reset(seed)
    expert.reset(robot)
    rng = np.random.default_rng(seed)
    drift = np.zeros(len(robot.perturbed))
    q, a, poses, ok, scene = [], [], [], [], []
    for _ in range(robot.spec.episode_steps):
        if camera is not None:
            scene.append(camera.cloud())
        target = expert.act(robot)
        q.append(obs.joint_pos)
        poses.append(obs.object_pose)
        a.append(target)
        executed = target
        if noise:
            drift = NOISE_CORRELATION * drift + np.sqrt(1 - NOISE_CORRELATION**2) * noise * rng.standard_normal(
                len(drift)
            )
            executed = target.copy()
            executed[robot.perturbed] += drift
        ok.append(robot.step(executed))
        obs = robot.observe()
    clouds = np.stack(scene) if camera is not None else None
    return Rollout(np.array(q), np.array(a), np.array(poses), np.array(ok), clouds)


_worker_sims: dict[tuple[str, Path | None, bool], tuple[SimRobot, Any, SceneCamera | None]] = {}  # a worker's, per task


def _worker_rollout(
    task: str, policy: Path | None, seed: int, noise: float, scene: bool, progress: Progress
) -> Rollout:
    """One expert episode in a ``--workers`` process; its robot, expert (and camera) are made once per process."""
    key = (task, policy, scene)
    if key not in _worker_sims:
        robot = SimRobot(task_spec(task))
        _worker_sims[key] = (robot, make_expert(task, policy), robot.scene_camera() if scene else None)
    robot, expert, camera = _worker_sims[key]
    return expert_rollout(robot, expert, seed, noise, camera)


def _rollouts(robot: SimRobot, req: RecordRequest, say: Progress) -> Iterator[tuple[int, Rollout]]:
    """(seed, expert episode) for the seeds from ``req.seed`` on, in order, for as long as it is asked; with
    ``req.workers`` > 1 that many episodes are computed at once, at most that many ahead of the reader (each
    episode depends only on its seed, so the results are what one process would give)."""
    seeds = itertools.count(req.seed)
    if req.workers == 1:
        expert = make_expert(req.task, req.expert_policy)
        camera = robot.scene_camera() if req.scene_cloud else None
        for seed in seeds:
            yield seed, expert_rollout(robot, expert, seed, req.noise, camera)
    args = (req.task, req.expert_policy)
    calls = (Call(f"seed {s}", _worker_rollout, (*args, s, req.noise, req.scene_cloud)) for s in seeds)
    yield from zip(itertools.count(req.seed), stream_calls(calls, req.workers, say))


def _episode(
    spec: TaskSpec, r: Rollout, seed: int, dt: float, joint_names: list[str], tracker: TrackerModel
) -> Episode:
    """The recorded episode of a rollout: its object poses as the tracker measured them (the goals exact)."""
    rng = np.random.default_rng([seed, TRACKER_STREAM])
    poses, valid = synchronised_poses(tracker, r.object_pose, np.array(spec.measured), dt, rng)
    return generated_episode(
        f"sim:{spec.name}:seed={seed}",
        dt,
        r.joint_pos,
        r.action,
        poses,
        valid,
        joint_names,
        list(spec.tracked),
        seed=seed,
        goal_steps=int(r.achieved.sum()),
    )


@dataclass(frozen=True)
class RecordOutcome:
    path: Path
    up_to_date: bool
    assets: dict[str, Path] = field(default_factory=dict)
    tries: int = 0
    kept: int = 0


def run_record(req: RecordRequest, out: Path, force: bool = False, progress: Progress | None = None) -> RecordOutcome:
    """Record ``req.episodes`` successful expert episodes into ``out``; export hand and objects into
    ``req.assets_folder(out)``."""
    spec = req.check()
    assets = req.assets_folder(out)
    say = progress or (lambda _m: None)
    robot = SimRobot(spec)
    try:
        inputs = [file_input("task-model", Path(robot.sim.fullpath)), *req.policy_input()]
        plan = plan_output(out, EPISODES, req.params(), inputs, force)
        paths = export_assets(robot, assets, force)
        if plan.up_to_date:
            return RecordOutcome(out, True, paths)
        kept: list[Episode] = []
        scene: list[np.ndarray] = []  # the kept episodes' scene clouds, with --scene-cloud
        seed = req.seed
        with closing(_rollouts(robot, req, say)) as episodes:  # a --workers pool ends before the write
            for seed, r in episodes:
                if r.success("steps", spec):
                    kept.append(_episode(spec, r, seed, robot.dt, robot.joint_names, req.tracker))
                    if r.scene_cloud is not None:
                        scene.append(r.scene_cloud)
                    say(f"seed {seed}: solved ({int(r.achieved.sum())} goal steps) — {len(kept)}/{req.episodes}")
                else:
                    say(f"seed {seed}: the expert failed; not recorded")
                tries = seed + 1 - req.seed
                if solves_under_half(len(kept), tries):
                    raise PdxError(
                        f"task {spec.name}: the expert solved only {len(kept)} of {tries} episodes, under half of its "
                        "tries; not recording (see docs/sim.md)"
                    )
                if len(kept) == req.episodes:
                    break
        tries = seed + 1 - req.seed
        flags = split_flags([], len(kept), req.val_fraction, req.split_seed)
        with ArtifactWriter(plan) as w:
            write_episodes(w, kept, flags, list(spec.tracked), POSES_FRAME)
            if scene:
                clouds = np.concatenate(scene)
                setup = scene_setup(spec).to_json()
                w.array(
                    SCENE_CLOUD, clouds, (min(len(clouds), 256), *clouds.shape[1:]), units="m", frame="base", **setup
                )
            w.attrs(task=spec.name, expert_tries=tries, expert_success=len(kept) / tries, goals=list(spec.goals))
        return RecordOutcome(out, False, paths, tries, len(kept))
    finally:
        robot.close()


def build_dataset_hint(out: Path, paths: dict[str, Path], tau: float, goals: tuple[str, ...] = ()) -> str:
    """The ``pdx build-dataset`` command that turns the recording into a dataset."""
    objects = " ".join(f"--object {name}={p}" for name, p in paths.items() if name != "hand")
    goal = "".join(f" --goal {g}" for g in goals)
    return (
        f"pdx build-dataset {out} {objects}{goal} --hand {paths['hand']} --hand-root {SAMPLE_ROOT} "
        f"--tau {tau:g} -o {out.with_name(out.stem + '-dataset.zarr')}"
    )
