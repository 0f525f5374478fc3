"""``pdx eval sim POLICY --task TASK``: the policy in the loop of an environment (the simulator), success rates.

Per control step (100 Hz) the interaction cloud is rebuilt from simulator state with the same
code and the same samples as ``pdx build-dataset`` (``dataset.interaction.compute_frames`` on a scene rebuilt
from the policy's dataset: its hand model, object artifacts and parameters, checked against the
dataset's stored hand samples), passed to the Algorithm-1 controller, and its action (joint
targets) is executed through the robot's servo.

Protocol (docs/sim.md): ``episodes`` rollouts per seed, each seed its own block of environment
seeds (``EVAL_SEED_BASE + 1000·seed + k``, disjoint from recorded seeds) and its own sampler noise
seed; success by the ``steps`` rule (goal achieved on more than ``TaskSpec.success_steps`` steps,
mj_envs / VRL3) or the ``end`` rule (achieved after the last step, the DP3 runner) — both stored,
the chosen one is the headline. The objects' poses come from a tracker model (``sim.tracker``: rate, error,
dropouts, latency; ``exact`` for the true ones). Occlusion in the loop (first seed's episodes): from the first
frame the rollout's own phase label says contact, the tracker's poses freeze, are lost or drift for the
window (``occlusion_mode``), Dream mode on and off.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from pipelines.artifacts import (
    DATASET,
    POLICY,
    SCENE_CLOUD,
    SIM_EVALUATION,
    Artifact,
    ArtifactWriter,
    artifact_input,
    open_artifact,
    plan_output,
    replace_atomic,
)
from pipelines.dataset.interaction import Scene, compute_frames, phase_label, scene_of_dataset
from pipelines.errors import PdxError, input_error
from pipelines.evaluation.controller import DREAM, DreamController
from pipelines.evaluation.offline import (
    DEFAULT_TAU_RULE,
    EvalConfig,
    TauCalibration,
    calibrate_tau_dyn,
    evaluation_label,
)
from pipelines.learning.data import FrameStore, frame_keys, split_episodes
from pipelines.learning.model_io import check_stage1_fits, load_policy
from pipelines.learning.sampler import episode_bounds
from pipelines.learning.stage2 import Stage2Policy
from pipelines.sim.record import Rollout
from pipelines.sim.robot import Observation, SimRobot
from pipelines.sim.scene_camera import SceneCamera, SceneCameraSetup
from pipelines.sim.tasks import SUCCESS_RULES, TaskSpec, task_spec
from pipelines.sim.tracker import OCCLUSION_MODES, TRACKER_STREAM, LoopTracker, TrackerModel, observe_all

Progress = Callable[[str], None]
EVAL_SEED_BASE = 100_000


@dataclass
class SimEvalConfig:
    task: str
    episodes: int = 20
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    success: str = "steps"
    occlusion_s: list[float] = field(default_factory=lambda: [0.25, 0.5, 0.75])
    occlusion_episodes: int | None = None  # default: all of the first seed's episodes
    occlusion_mode: str = "freeze"  # what the tracker reports during a window (sim/tracker.py)
    drift_m_s: float = 0.05  # the drift mode's speed, m/s
    tracker: TrackerModel = field(default_factory=TrackerModel)  # how object poses are measured in the loop
    dream: bool = True
    tau_dyn: float | None = None
    tau_rule: str = DEFAULT_TAU_RULE  # as pdx eval's (docs/evaluation.md)
    frames: int = 2  # rollouts kept frame by frame (rollouts/*, for pdx viz --rerun) and drawn as strips; 0: none
    threads: int = 1  # torch threads during the rollouts (see docs/sim.md)
    batch: int = 10  # episodes stepped in lockstep, one batched policy call per frame (the same results)
    denoise_steps: int | None = None  # DDIM steps per planned chunk; None: the policy's own (policy.inference_steps)
    denoise_spacing: str | None = None  # which noise levels they visit (learning/diffusion.py); None: the policy's

    def check(self) -> TaskSpec:
        spec = task_spec(self.task)
        if self.threads < 1:
            raise PdxError(f"--threads must be 1 or more, got {self.threads}")
        if self.batch < 1:
            raise PdxError(f"--batch must be 1 or more, got {self.batch}")
        if self.occlusion_episodes is not None and not 0 <= self.occlusion_episodes <= SEED_BLOCK:
            raise PdxError(f"--occlusion-episodes must be in 0..{SEED_BLOCK}, got {self.occlusion_episodes}")
        if not 1 <= self.episodes <= SEED_BLOCK or not self.seeds:
            raise PdxError(f"--episodes must be in 1..{SEED_BLOCK} and --seeds must name at least one seed")
        if self.occlusion_mode not in OCCLUSION_MODES:
            raise PdxError(f"--occlusion-mode must be one of {', '.join(OCCLUSION_MODES)}, got '{self.occlusion_mode}'")
        if not 0 <= self.drift_m_s <= 1:
            raise PdxError(f"--drift-speed must be in [0, 1] m/s, got {self.drift_m_s:g}")
        self.tracker.check(spec.control_dt)
        if self.success not in SUCCESS_RULES:
            raise PdxError(f"--success must be one of {', '.join(SUCCESS_RULES)}, got '{self.success}'")
        long = [d for d in self.occlusion_s if not 0 < d < spec.episode_steps * spec.control_dt]
        if long:
            raise PdxError(
                f"--occlusion {long[0]:g} s: must be positive and shorter than the {spec.name} episode "
                f"({spec.episode_steps * spec.control_dt:g} s)"
            )
        return spec


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


SEED_BLOCK = 1000  # episodes of one evaluation seed: its environment seeds never meet the next seed's


def env_seed(seed: int, k: int) -> int:
    """Environment seed of evaluation episode ``k`` (< ``SEED_BLOCK``) of seed block ``seed``."""
    return EVAL_SEED_BASE + SEED_BLOCK * seed + k


def dataset_path_of(policy_art: Artifact) -> Path:
    paths = [Path(i.path) for i in policy_art.meta.inputs if i.role == "dataset"]
    if not paths:
        raise input_error(policy_art.path, "policy has no dataset in its lineage")
    return paths[0]


def scene_from_dataset(dataset: Artifact, task: str) -> Scene:
    """The build-dataset scene of ``dataset`` (:func:`pipelines.dataset.interaction.scene_of_dataset`); the dataset must
    have been recorded in ``task``."""
    sources = [str(e.get("source", "")) for e in dataset.root["meta"].attrs["episodes"]]
    if not all(s.startswith(f"sim:{task}:") for s in sources):
        other = next(s for s in sources if not s.startswith(f"sim:{task}:"))
        raise input_error(
            dataset.path, f"the policy's dataset was not recorded in task {task} (episode source '{other}')"
        )
    return scene_of_dataset(dataset)


def scene_camera_of(dataset: Artifact, policy_art: Artifact) -> SceneCameraSetup:
    """The depth camera a scene-cloud policy's dataset was recorded with (its ``SCENE_CLOUD`` array's
    attributes); a one-line error when the dataset has no scene cloud."""
    if SCENE_CLOUD not in dataset.root:
        raise input_error(
            dataset.path,
            f"policy {policy_art.path} (variant {policy_art.attrs.get('variant')}) reads a scene cloud, but this "
            f"dataset has none ({SCENE_CLOUD}); evaluate it with the dataset it was trained on",
        )
    return SceneCameraSetup.from_json(dataset.array(SCENE_CLOUD).attrs.asdict())


class Environment(Protocol):
    """What the closed-loop runner needs of an environment (``pipelines.sim.robot.SimRobot`` is one; a
    real robot's bridge can be another). It knows nothing of policies: joint targets in, observations out."""

    joint_names: list[str]

    @property
    def dt(self) -> float: ...  # control period, seconds

    @property
    def episode_steps(self) -> int: ...

    def reset(self, seed: int) -> Observation: ...  # a new episode; joint positions and object poses

    def observe(self) -> Observation: ...

    def step(self, targets: np.ndarray) -> bool: ...  # one control period towards joint targets; goal achieved?

    def render(self) -> np.ndarray: ...  # RGB frame (H, W, 3)

    def close(self) -> None: ...


@dataclass
class SimEpisode:
    rollout: Rollout
    dream: np.ndarray  # (T,) bool
    e_dyn: np.ndarray  # (T,)
    onset: int | None  # first frame labelled contact
    step_s: np.ndarray  # (T,) controller time per step (of the batch the episode ran in)
    images: list[np.ndarray] = field(default_factory=list)


@dataclass(frozen=True)
class Occlusion:
    """An occlusion window in the loop: from an episode's contact onset, ``frames`` control frames in which the
    tracker's object poses are frozen, removed or drifting (``drift_m_s``; :meth:`LoopTracker.occlude`)."""

    frames: int
    mode: str = "freeze"
    drift_m_s: float = 0.0


def sim_rollouts(
    robots: list[Environment],
    scene: Scene,
    controller: DreamController,
    seeds: list[int],
    tau_palm: float,
    tracker: TrackerModel,
    tracked: np.ndarray,
    occlusion: Occlusion | None = None,
    render_every: list[int] | None = None,
    cameras: list[SceneCamera] | None = None,
) -> list[SimEpisode]:
    """Closed-loop episodes from ``robots[b].reset(seeds[b])``, stepped in lockstep: each frame, every
    environment's object poses go through its tracker (``tracker``, for the objects ``tracked`` (O,) bool; its
    own random stream per seed), every cloud is rebuilt (one featuriser call for all), and one batched
    controller step plans for all (:meth:`DreamController.step_batch`); each episode keeps its own sampling noise
    (that of ``reset(episode=seed)``), so it gets the actions it would get alone. With ``occlusion`` each
    episode's tracker is occluded from its contact onset; ``render_every[b]``: every how many frames robot b
    renders (0: never). With ``cameras`` (one per robot) the controller sees each robot's scene cloud instead of
    its interaction cloud (the ``dp3`` variant); an occlusion window then holds the camera's cloud of the
    window's first frame, whatever ``occlusion.mode`` (a stalled camera: remove and drift are tracker failures)."""
    robots = robots[: len(seeds)]
    obs = [r.reset(seed) for r, seed in zip(robots, seeds, strict=True)]
    controller.reset(episodes=list(seeds))  # each episode its own sampling noise, the same in its occlusion runs
    B, T = len(robots), robots[0].episode_steps
    trackers = [
        LoopTracker(tracker, tracked, robots[0].dt, T, np.random.default_rng([seed, TRACKER_STREAM])) for seed in seeds
    ]
    every = render_every or [0] * B
    q, a, poses = np.zeros((B, T, len(obs[0].joint_pos))), [], np.zeros((B, T, *obs[0].object_pose.shape))
    ok, dream, e_dyn, step_s = np.zeros((B, T), bool), np.zeros((B, T), bool), np.full((B, T), np.nan), np.zeros(T)
    onset: list[int | None] = [None] * B
    held: list[np.ndarray | None] = [None] * B  # a scene cloud held over an occlusion window
    images: list[list[np.ndarray]] = [[] for _ in range(B)]
    for t in range(T):
        states, at = np.stack([o.joint_pos for o in obs]), np.stack([o.object_pose for o in obs])
        seen = observe_all(trackers, t, at)
        # the B environments' frames in one featuriser call: the same values as one call each (its per-frame
        # results do not depend on the other frames of a block; measured equal), 3-4x faster at B = 10
        block = compute_frames(scene, states, np.stack([p for p, _ in seen]), np.stack([v for _, v in seen]))
        contact = phase_label(block.prox, scene.regions.palm, scene.regions.sizes, tau_palm)
        for b in range(B):
            if onset[b] is None and contact[b]:
                onset[b] = t
                if occlusion is not None:
                    trackers[b].occlude(t, occlusion.frames, occlusion.mode, occlusion.drift_m_s)
        clouds = block.point_cloud
        if cameras is not None:
            clouds = np.stack([camera.cloud() for camera in cameras[:B]])
            for b in range(B):
                if occlusion is not None and onset[b] is not None and t < onset[b] + occlusion.frames:
                    held[b] = clouds[b] if held[b] is None else held[b]
                    clouds[b] = held[b]
        steps = controller.step_batch(clouds, states)
        q[:, t], poses[:, t] = states, at
        a.append(np.stack([st.action for st in steps]))
        for b, (robot, st) in enumerate(zip(robots, steps, strict=True)):
            ok[b, t] = robot.step(st.action)
            dream[b, t], e_dyn[b, t] = st.mode == DREAM, st.e_dyn
            if every[b] and t % every[b] == 0:
                images[b].append(robot.render())
        step_s[t] = steps[0].timings["step"]
        obs = [r.observe() for r in robots]
    actions = np.stack(a, axis=1)
    return [
        SimEpisode(Rollout(q[b], actions[b], poses[b], ok[b]), dream[b], e_dyn[b], onset[b], step_s, images[b])
        for b in range(B)
    ]


ROLLOUTS = "rollouts"  # group of the kept rollouts' per-frame arrays (docs/artifacts.md)


@dataclass(frozen=True)
class KeptRollout:
    """One closed-loop rollout frame by frame, as a ``sim-evaluation`` keeps it: T control steps of
    ``dt_s`` seconds, joint values (rad or m), object poses (base frame, m), commanded joint targets."""

    env_seed: int
    success: bool
    dt_s: float
    joint_pos: np.ndarray  # (T, J)
    action: np.ndarray  # (T, A)
    object_pose: np.ndarray  # (T, O, 4, 4)
    achieved: np.ndarray  # (T,) bool, goal achieved after that step
    dream: np.ndarray  # (T,) bool
    e_dyn: np.ndarray  # (T,), NaN where not computed


PER_FRAME = ("joint_pos", "action", "object_pose", "achieved", "dream", "e_dyn")  # KeptRollout's (T, ...) fields


def _write_rollouts(w: ArtifactWriter, kept: list[KeptRollout]) -> None:
    """The kept rollouts, concatenated along time, with ``episode_ends`` (R,) and their seeds and outcomes."""
    g = ROLLOUTS
    for name in PER_FRAME:
        values = np.concatenate([getattr(r, name) for r in kept])
        units = {"units": "m"} if name == "object_pose" else {}
        w.array(f"{g}/{name}", values.astype(np.float32) if values.dtype.kind == "f" else values, **units)
    w.array(f"{g}/episode_ends", np.cumsum([len(r.dream) for r in kept]).astype(np.int64))
    w.array(f"{g}/env_seed", np.array([r.env_seed for r in kept], np.int64))
    w.array(f"{g}/success", np.array([r.success for r in kept], bool))
    w.group_attrs(g, dt_s=kept[0].dt_s)


def read_rollouts(art: Artifact) -> list[KeptRollout]:
    """The rollouts a ``sim-evaluation`` kept (``--frames``); a one-line error when it kept none."""
    if ROLLOUTS not in art.root:
        raise input_error(
            art.path, f"keeps no rollout frame by frame ('{ROLLOUTS}/'): evaluate with --frames 1 or more"
        )
    g = ROLLOUTS
    ends = art.read(f"{g}/episode_ends")
    dt_s = float(art.root[g].attrs["dt_s"])
    arrays = {k: art.read(f"{g}/{k}") for k in PER_FRAME}
    seeds, success = art.read(f"{g}/env_seed"), art.read(f"{g}/success")
    out = []
    for r, (a, b) in enumerate(zip(np.r_[0, ends[:-1]], ends, strict=True)):
        part = {k: v[a:b] for k, v in arrays.items()}
        out.append(KeptRollout(int(seeds[r]), bool(success[r]), dt_s, **part))
    return out


def _check_robot(policy_art: Artifact, dataset: Artifact, robot: SimRobot) -> None:
    meta = dataset.root["meta"].attrs
    for what, names in (("joint", list(meta["joint_names"])), ("action", list(meta["action_names"]))):
        if names != robot.joint_names:
            extra = sorted(set(names) - set(robot.joint_names))
            missing = sorted(set(robot.joint_names) - set(names))
            raise input_error(
                policy_art.path,
                f"policy was trained on other {what}s than task {robot.spec.name} "
                f"has (policy only: {extra or 'none'}; task only: {missing or 'none'}"
                f"{'; same names, other order' if not extra and not missing else ''})",
            )


@dataclass
class SimEvalOutcome:
    path: Path
    up_to_date: bool
    headline: dict[str, Any] = dataclasses.field(default_factory=dict)
    strips: list[Path] = dataclasses.field(default_factory=list)


def _tau(policy: Stage2Policy, dataset: Artifact, scene: Scene, cfg: SimEvalConfig, say: Progress) -> TauCalibration:
    """tau_dyn calibrated on the dataset's validation episodes, as ``pdx eval`` does offline."""
    store = FrameStore(dataset, keys=frame_keys(policy.cloud))
    bounds = episode_bounds(dataset.array("meta/episode_ends")[...])
    data = {int(e): store.frames(np.arange(*bounds[int(e)])) for e in split_episodes(dataset, "val")}
    ecfg = EvalConfig(tau_dyn=cfg.tau_dyn, tau_rule=cfg.tau_rule, dream=cfg.dream)
    return calibrate_tau_dyn(policy, data, dataset.array("meta/point_part")[...], ecfg, say, scene)


def evaluate_sim(
    policy_path: Path,
    out: Path,
    cfg: SimEvalConfig,
    dataset_path: Path | None = None,
    force: bool = False,
    progress: Progress | None = None,
    strips_dir: Path | None = None,
) -> SimEvalOutcome:
    """Closed-loop evaluation of ``policy_path`` in ``cfg.task``; writes a ``sim-evaluation`` artifact."""
    say = progress or (lambda _m: None)
    spec = cfg.check()
    pol_art = open_artifact(policy_path, POLICY)
    dpath = dataset_path or dataset_path_of(pol_art)
    if not dpath.exists():
        raise input_error(dpath, "the policy's dataset is not there; pass --dataset PATH")
    dataset = open_artifact(dpath, DATASET)
    check_stage1_fits(pol_art, dataset, "policy")
    params = {"config": dataclasses.asdict(cfg)}
    plan = plan_output(
        out, SIM_EVALUATION, params, [artifact_input("policy", pol_art), artifact_input("dataset", dataset)], force
    )
    if plan.up_to_date:
        return SimEvalOutcome(out, True, dict(open_artifact(out).attrs))
    scene = scene_from_dataset(dataset, spec.name)
    B = min(cfg.batch, cfg.episodes)
    # the kept rollouts are the first seed's first episodes: the first robots of the first batch render them
    robots = [SimRobot(spec, render=b < cfg.frames and strips_dir is not None) for b in range(B)]
    dt_s = robots[0].dt
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        _check_robot(pol_art, dataset, robots[0])
        policy = load_policy(policy_path)
        cameras = None
        if policy.reads_scene_cloud:  # dp3, w/o Int. PC: the scene cloud of the camera its dataset was recorded with
            setup = scene_camera_of(dataset, pol_art)
            cameras = [robot.scene_camera(setup) for robot in robots]
        if cfg.denoise_steps is not None or cfg.denoise_spacing is not None:
            policy.set_denoise_steps(
                cfg.denoise_steps if cfg.denoise_steps is not None else policy.noise.inference_steps,
                cfg.denoise_spacing if cfg.denoise_spacing is not None else policy.noise.spacing,
            )
        cal = _tau(policy, dataset, scene, cfg, say)
        tau = cal.tau
        tau_palm = float(dataset.meta.params["tau_palm"])
        tracked = np.array(spec.measured)
        start = time.perf_counter()
        S, E = len(cfg.seeds), cfg.episodes
        success = np.zeros((S, E), bool)
        success_other = np.zeros((S, E), bool)
        goal_steps = np.zeros((S, E), np.int32)
        seeds = np.zeros((S, E), np.int64)
        dream_frac = np.zeros((S, E), np.float32)
        step_times, strips_imgs, kept = [], [], []
        other_rule = next(r for r in SUCCESS_RULES if r != cfg.success)
        for si, s in enumerate(cfg.seeds):
            ctrl = DreamController(policy, tau, dream=cfg.dream, seed=s)
            seeds[si] = [env_seed(s, k) for k in range(E)]
            episodes: list[SimEpisode] = []
            for first in range(0, E, B):
                batch = [int(x) for x in seeds[si, first : first + B]]
                draws = [25 if si == 0 and first + b < cfg.frames and strips_dir is not None else 0 for b in range(B)]
                episodes += sim_rollouts(
                    robots, scene, ctrl, batch, tau_palm, cfg.tracker, tracked, render_every=draws, cameras=cameras
                )
            for k, ep in enumerate(episodes):
                keep = si == 0 and k < cfg.frames
                draw = keep and strips_dir is not None
                success[si, k] = ep.rollout.success(cfg.success, spec)
                success_other[si, k] = ep.rollout.success(other_rule, spec)
                goal_steps[si, k] = int(ep.rollout.achieved.sum())
                dream_frac[si, k] = float(ep.dream.mean())
                step_times.append(ep.step_s)
                if keep:
                    r = ep.rollout
                    kept.append(
                        KeptRollout(
                            int(seeds[si, k]),
                            bool(success[si, k]),
                            dt_s,
                            r.joint_pos,
                            r.action,
                            r.object_pose,
                            r.achieved,
                            ep.dream,
                            ep.e_dyn,
                        )
                    )
                if draw:
                    strips_imgs.append((int(seeds[si, k]), bool(success[si, k]), ep.images))
            say(f"seed {s}: {success[si].mean():.0%} success over {E} episodes")
        wall = time.perf_counter() - start
        # --- occlusion in the loop: the first seed's episodes (past --episodes, more of its environments)
        n_occ = E if cfg.occlusion_episodes is None else cfg.occlusion_episodes
        windows = cfg.occlusion_s if n_occ else []  # --occlusion-episodes 0: no occlusion rows
        occ = np.zeros((len(windows), 2, n_occ), bool)
        occ_rows = []
        for di, d in enumerate(windows):
            frames = round(d / dt_s)
            window = Occlusion(frames, cfg.occlusion_mode, cfg.drift_m_s)
            for mi, dream in enumerate((False, True)):
                if dream and not np.isfinite(tau):
                    # no FDM (tau infinite): Dream mode never starts, so the Dream-on pass would be the
                    # Dream-off pass again, rollout for rollout (same seeds): its result is reused
                    occ[di, 1] = occ[di, 0]
                    occ_rows.append({**occ_rows[-1], "dream": True})
                    continue
                ctrl = DreamController(policy, tau, dream=dream, seed=cfg.seeds[0])
                inside = []
                occluded: list[SimEpisode] = []
                for first in range(0, n_occ, B):
                    batch = [env_seed(cfg.seeds[0], k) for k in range(first, min(n_occ, first + B))]
                    occluded += sim_rollouts(
                        robots, scene, ctrl, batch, tau_palm, cfg.tracker, tracked, window, cameras=cameras
                    )
                for k, ep in enumerate(occluded):
                    occ[di, mi, k] = ep.rollout.success(cfg.success, spec)
                    if ep.onset is not None:
                        inside.append(float(ep.dream[ep.onset : ep.onset + frames].mean()))
                occ_rows.append(
                    {
                        "duration_s": d,
                        "mode": cfg.occlusion_mode,
                        "dream": dream,
                        "success": float(occ[di, mi].mean()),
                        "occluded_episodes": len(inside),
                        "dream_fraction_during": float(np.mean(inside)) if inside else None,
                    }
                )
            say(f"occlusion {d:g} s: success {occ[di, 0].mean():.0%} (Dream off) / {occ[di, 1].mean():.0%} (on)")
    finally:
        for robot in robots:
            robot.close()
        torch.set_num_threads(threads)
    per_seed = success.mean(axis=1)
    steps = np.concatenate(step_times)
    headline = {
        "task": spec.name,
        "variant": pol_art.attrs["variant"],
        "label": evaluation_label(pol_art, EvalConfig(dream=cfg.dream)),
        "success_rule": cfg.success,
        "episodes": E,
        "seeds": list(cfg.seeds),
        "success_mean": float(per_seed.mean()),
        "success_std": float(per_seed.std()),
        "success_per_seed": [float(x) for x in per_seed],
        f"success_mean_{other_rule}": float(success_other.mean(axis=1).mean()),
        "goal_steps_mean": float(goal_steps.mean()),
        "dream_fraction": float(dream_frac.mean()),
        "tau_dyn": _finite(tau),
        "tau_dyn_rule": cal.rule,
        "tau_dyn_percentile": _finite(cal.percentile),
        "tau_dyn_object_1cm": _finite(cal.object_1cm),
        "tau_dyn_ee_1cm": _finite(cal.ee_1cm),
        "occlusion": occ_rows,
        "object_poses": "exact" if cfg.tracker.exact else "tracker",
        "wall_s": wall,
        "wall_s_per_episode": wall / (S * E),
        "controller_step_ms_median": float(np.median(steps) * 1e3),  # one step of a batch of episodes
        "batch": B,
    }
    with ArtifactWriter(plan) as w:
        w.array("episodes/success", success)
        w.array(f"episodes/success_{other_rule}", success_other)
        w.array("episodes/goal_steps", goal_steps)
        w.array("episodes/env_seed", seeds)
        w.array("episodes/dream_fraction", dream_frac)
        w.array("occlusion/success", occ)
        w.array("occlusion/durations_s", np.asarray(cfg.occlusion_s, np.float64), units="s")
        if kept:
            _write_rollouts(w, kept)
        w.attrs(**headline)
    strips = _write_strips(strips_imgs, strips_dir, spec.name) if strips_dir is not None and strips_imgs else []
    return SimEvalOutcome(out, False, headline, strips)


def _write_strips(rollouts: list[tuple[int, bool, list[np.ndarray]]], folder: Path, task: str) -> list[Path]:
    """One PNG per rollout: its rendered frames side by side (every 0.25 s)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed, ok, images in rollouts:

        def draw(p: Path, images: list[np.ndarray] = images, seed: int = seed, ok: bool = ok) -> None:
            fig, axes = plt.subplots(1, len(images), figsize=(1.3 * len(images), 1.6), layout="constrained")
            for i, (ax, img) in enumerate(zip(np.atleast_1d(axes), images, strict=True)):
                ax.imshow(img)
                ax.set_axis_off()
                ax.set_title(f"{i * 0.25:.2f} s", fontsize=6)
            fig.suptitle(f"{task}, env seed {seed}: {'success' if ok else 'failure'}", fontsize=7)
            fig.savefig(p, dpi=120, format="png")
            plt.close(fig)

        paths.append(replace_atomic(folder / f"rollout_{seed}.png", draw))
    return paths
