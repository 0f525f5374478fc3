"""Offline evaluation of a policy artifact on a dataset's held-out episodes (``pdx eval``).

Replays each episode of the split frame by frame through the Algorithm-1 controller
(:mod:`pipelines.evaluation.controller`), with the expert's recorded action reported as the
executed one (the recorded world followed the expert), and measures: action error of the first
planned action and of whole chunks vs the expert (arm and hand joints apart), the IDM's
proximity latent and reconstructed region proximity against the VAE, phase-head accuracy / F1 and
its onset lag, the e^dyn distribution, occlusion robustness with Dream mode on and off, and the
runtime of each component. Units: actions in robot units (radians), times in seconds.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.artifacts import (
    DATASET,
    EVALUATION,
    POLICY,
    Artifact,
    ArtifactWriter,
    artifact_input,
    open_artifact,
    plan_output,
)
from pipelines.dataset.interaction import Scene, end_effector_shift, scene_of_dataset
from pipelines.errors import PdxError, input_error
from pipelines.evaluation.controller import DREAM, DreamController, clean_e_dyn
from pipelines.evaluation.diagnostics import (
    fdm_copy_ratio,
    idm_dream_latents,
    palm_offsets,
    ridge_probe_rms,
    successor_pairs,
)
from pipelines.evaluation.metrics import (
    arm_joint_count,
    binary_scores,
    finite_mean,
    first_exceed,
    onset,
    percentiles,
    split_mse,
)
from pipelines.learning.data import FrameStore, split_episodes
from pipelines.learning.latents import frame_latents
from pipelines.learning.model_io import check_stage1_fits, dataset_names, load_policy
from pipelines.learning.sampler import episode_bounds
from pipelines.learning.stage2 import VARIANTS, Stage2Policy

# how tau_dyn is calibrated (calibrate_tau_dyn; docs/evaluation.md): the end-effector rules need the hand model
EE_TAU_RULES = ("ee-1cm-floor", "ee-1cm")
TAU_RULES = (*EE_TAU_RULES, "percentile-object")
DEFAULT_TAU_RULE = "ee-1cm-floor"

Progress = Callable[[str], None]


@dataclass
class EvalConfig:
    split: str = "val"
    occlusion_s: list[float] = field(default_factory=lambda: [2.0, 4.0, 6.0])
    occlusion_mode: str = "freeze"  # freeze: object points keep their last seen pose; remove: NaN, invalid
    recovery_s: float = 1.0  # window after an occlusion in which recovery is measured
    deviation_threshold: float = 0.05  # action deviation (robot units, L2 over joints) that counts as "off"
    tau_rule: str = DEFAULT_TAU_RULE  # how tau_dyn is calibrated (TAU_RULES; docs/evaluation.md)
    tau_percentile: float = 99.0  # percentile of clean e^dyn (rule "percentile-object")
    tau_shift_m: float = 0.01  # the deviation the 1 cm rules apply, metres
    tau_dyn: float | None = None  # fixed threshold instead of the calibration
    arm_joints: int | None = None  # leading action features of the arm (default: from the action names)
    dream: bool = True  # False: the main runs never dream (the seed's "w/o closed-loop")
    dream_horizon_s: float = 0.25  # the FDM's rolled-forward error is also judged over this horizon
    seed: int = 0


@dataclass
class EpisodeRun:
    """Per-frame record of one controller pass over one episode."""

    actions: np.ndarray  # (L, A)
    e_dyn: np.ndarray  # (L,)
    dream: np.ndarray  # (L,) bool
    p_int: np.ndarray  # (L,)
    gate: np.ndarray  # (L,) g(p^int), the weight of the proximity tokens
    attention_prox: np.ndarray  # (L,) share of cross-attention on proximity tokens (NaN when not planned)
    plans: list[tuple[int, np.ndarray]]  # (frame, chunk (T_a, A))
    timings: dict[str, list[float]]


def _run(controller: DreamController, clouds: np.ndarray, states: np.ndarray, expert: np.ndarray) -> EpisodeRun:
    controller.reset()
    L = len(clouds)
    rec = EpisodeRun(
        np.zeros((L, expert.shape[1]), np.float32),
        np.full(L, np.nan),
        np.zeros(L, bool),
        np.full(L, np.nan),
        np.full(L, np.nan),
        np.full(L, np.nan),
        [],
        {},
    )
    for t in range(L):
        s = controller.step(clouds[t], states[t], executed=expert[t - 1] if t else None)
        rec.actions[t], rec.e_dyn[t], rec.dream[t], rec.p_int[t] = s.action, s.e_dyn, s.mode == DREAM, s.p_int
        rec.gate[t] = s.gate
        if s.plan is not None:
            rec.plans.append((t, s.plan))
            if s.attention_prox is not None:
                rec.attention_prox[t] = s.attention_prox
        for k, v in s.timings.items():
            rec.timings.setdefault(k, []).append(v)
        if s.plan is not None:
            rec.timings.setdefault("planning_step", []).append(s.timings["step"])
    return rec


def occlude(
    clouds: np.ndarray, valid: np.ndarray, point_part: np.ndarray, start: int, stop: int, mode: str
) -> tuple[np.ndarray, np.ndarray]:
    """Clouds and validity with the object points of frames [start, stop) frozen at frame start - 1
    (``freeze``) or removed (``remove``: NaN, frame invalid)."""
    out, ok = clouds.copy(), valid.copy()
    obj = point_part < 0
    if mode == "freeze":
        out[start:stop, obj] = clouds[max(0, start - 1), obj]
    elif mode == "remove":
        out[start:stop, obj] = np.nan
        ok[start:stop] = False
    else:
        raise PdxError(f"occlusion mode must be freeze or remove, got '{mode}'")
    return out, ok


def check_policy_fits(policy_art: Artifact, policy: Stage2Policy, dataset: Artifact, frames: np.ndarray) -> None:
    """The policy must have been trained on data of this dataset's dimensions, regions and names, and its
    action normaliser must nearly cover the dataset's actions: values more than 3 training spans outside its
    range mean other units (degrees for radians: 57×); less is a shift between demonstrations and is evaluated."""
    check_stage1_fits(policy_art, dataset, "policy")
    actions = dataset.array("data/action")[...][frames]
    lo = (policy.normalizer.action_offset - policy.normalizer.action_scale).numpy()
    hi = (policy.normalizer.action_offset + policy.normalizer.action_scale).numpy()
    span = np.maximum(hi - lo, 1e-6)
    outside = np.maximum(lo - actions.min(0), actions.max(0) - hi) / span
    bad = np.flatnonzero(outside > 3.0)
    if len(bad):
        names = dataset_names(dataset).get("action_names", [])
        name = names[bad[0]] if bad[0] < len(names) else f"#{bad[0]}"
        raise PdxError(
            f"{dataset.path}: action '{name}' spans [{actions[:, bad[0]].min():.3g}, "
            f"{actions[:, bad[0]].max():.3g}] but the policy's normaliser was fitted on "
            f"[{lo[bad[0]]:.3g}, {hi[bad[0]]:.3g}] (other units or another robot?)"
        )


def _finite_or_none(value: Any) -> Any:
    """NaN and infinities (a figure that does not apply, e.g. tau_dyn without an FDM) become None (JSON null)."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    return value


def evaluation_label(policy_art: Artifact, cfg: EvalConfig) -> str:
    """The row a policy belongs to in an ablation table: its variant, plus the stage-1 losses it was
    trained without (w/o FDM: ``loss.forward = 0``; w/o IDM: ``loss.inverse = 0``), + state (conditioned
    on the robot state, ``policy.state_condition``), + geometry (``policy.geometry_condition``; + shape with
    ``policy.geometry_shape``), (x0) (the denoiser predicts the clean chunk, ``policy.prediction = "sample"``,
    but for dp3, whose recipe it is), w/o Int. PC (a stage 1 of the depth camera's scene cloud) and w/o closed-loop."""
    label = str(policy_art.attrs["variant"])
    config = policy_art.attrs.get("config") or {}
    if config.get("policy.state_condition", False):
        label += " + state"
    if config.get("policy.geometry_condition", False):
        label += " + geometry"
    if config.get("policy.geometry_shape", False):
        label += " + shape"
    if config.get("policy.prediction", "epsilon") == "sample" and label != "dp3":  # dp3: its own recipe's
        label += " (x0)"
    s1 = policy_art.attrs.get("stage1_config") or {}
    if s1.get("cloud", "point_cloud") != "point_cloud":
        label += " w/o Int. PC"
    if s1.get("loss.forward", 1.0) == 0:
        label += " w/o FDM"
    if s1.get("loss.inverse", 1.0) == 0:
        label += " w/o IDM"
    if not cfg.dream:
        label += " w/o closed-loop"
    return label


@dataclass
class EvalOutcome:
    path: Path
    up_to_date: bool
    headline: dict[str, Any] = dataclasses.field(default_factory=dict)


def _tau_from_shift(
    policy: Stage2Policy,
    clouds: np.ndarray,
    states: np.ndarray,
    valid: np.ndarray,
    point_part: np.ndarray,
    shift: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """||E(P with the object moved by ``shift`` metres) - E(P)|| of valid frames: the latent size of a deviation."""
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return np.zeros(0)
    d = rng.normal(size=(len(idx), 3))
    d *= shift / np.linalg.norm(d, axis=1, keepdims=True)
    moved = clouds[idx].copy()
    moved[:, point_part < 0] += d[:, None, :]
    with torch.inference_mode():
        c = torch.as_tensor(clouds[idx], dtype=torch.float32)
        m = torch.as_tensor(moved, dtype=torch.float32)
        s = torch.as_tensor(states[idx], dtype=torch.float32)
        return torch.linalg.vector_norm(policy.encode(m, s) - policy.encode(c, s), dim=-1).numpy()


EE_FRAMES = 64  # frames per episode the end-effector rule perturbs (evenly spaced)


def _tau_from_ee_shift(
    policy: Stage2Policy,
    scene: Scene,
    clouds: np.ndarray,
    states: np.ndarray,
    valid: np.ndarray,
    shift: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """||E(P', q') - E(P, q)|| for the hand moved ``shift`` metres through the kinematics (q' the joints,
    P' the cloud with the hand samples at q'): the latent size of an end-effector deviation."""
    idx = np.flatnonzero(valid)
    idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), EE_FRAMES)).astype(int)] if len(idx) else idx
    if len(idx) == 0:
        return np.zeros(0)
    q, hand = end_effector_shift(scene, states[idx].astype(np.float64), shift, rng)
    moved = clouds[idx].copy()
    moved[:, : hand.shape[1]] = hand
    with torch.inference_mode():
        before = policy.encode(
            torch.as_tensor(clouds[idx], dtype=torch.float32), torch.as_tensor(states[idx], dtype=torch.float32)
        )
        after = policy.encode(torch.as_tensor(moved, dtype=torch.float32), torch.as_tensor(q, dtype=torch.float32))
        return torch.linalg.vector_norm(after - before, dim=-1).numpy()


@dataclass(frozen=True)
class TauCalibration:
    """tau_dyn and the figures each rule gives (NaN where not computed)."""

    tau: float
    rule: str  # the rule that set tau ("fixed" for --tau-dyn, "none" without an FDM)
    percentile: float  # the tau_percentile percentile of clean e^dyn
    object_1cm: float  # median latent change of a 1 cm object shift
    ee_1cm: float  # median latent change of a 1 cm end-effector deviation (the seed's rule)


def calibrate_tau_dyn(
    policy: Stage2Policy,
    data: dict[int, dict[str, np.ndarray]],
    point_part: np.ndarray,
    cfg: EvalConfig,
    say: Progress,
    scene: Scene | None = None,
) -> TauCalibration:
    """tau_dyn from episodes' frames (``point_cloud``, ``state``, ``action``, ``valid``) by ``cfg.tau_rule``:

    - ``ee-1cm-floor`` (the default): the seed's ``ee-1cm`` threshold, raised to the ``cfg.tau_percentile``
      percentile of clean e^dyn when the FDM's own clean error is larger, so that Dream mode does not
      replace clean observations;
    - ``ee-1cm`` (the seed's): the latent discrepancy of a ``cfg.tau_shift_m`` end-effector deviation,
      the hand moved through the kinematics of ``scene`` (the dataset's hand model), median over frames;
    - ``percentile-object``: max of the ``cfg.tau_percentile`` percentile of clean e^dyn (Dream off) and
      the median latent change of a ``cfg.tau_shift_m`` object shift.

    A policy that observes the scene cloud (``policy.cloud``, frames keyed so) has no object or hand points
    to move: whatever the rule, its tau is the clean e^dyn percentile alone (rule ``percentile``).
    ``cfg.tau_dyn`` when set; infinite for a policy without a trained FDM (Normal mode only; ``has_fdm``)."""
    if cfg.tau_rule not in TAU_RULES:
        raise PdxError(f"tau rule must be one of {', '.join(TAU_RULES)}, got '{cfg.tau_rule}'")
    if not policy.has_fdm:
        return TauCalibration(float("inf"), "none", float("nan"), float("nan"), float("nan"))
    rng = np.random.default_rng(cfg.seed)
    clean_e, shift_e, ee_e = [], [], []
    for e, f in data.items():
        say(f"calibrating tau_dyn on episode {e}")
        ok = f["valid"].astype(bool)
        clean_e.append(clean_e_dyn(policy, f[policy.cloud], f["state"], f["action"]))
        if policy.reads_scene_cloud:
            continue
        shift_e.append(_tau_from_shift(policy, f["point_cloud"], f["state"], ok, point_part, cfg.tau_shift_m, rng))
        if scene is not None:
            ee_e.append(_tau_from_ee_shift(policy, scene, f["point_cloud"], f["state"], ok, cfg.tau_shift_m, rng))
    e_clean = np.concatenate(clean_e)
    finite = e_clean[np.isfinite(e_clean)]
    pct = float(np.percentile(finite, cfg.tau_percentile)) if len(finite) else float("inf")
    shifts = np.concatenate(shift_e) if shift_e else np.zeros(0)
    obj = float(np.median(shifts)) if len(shifts) else float("nan")
    ee_all = np.concatenate(ee_e) if ee_e else np.zeros(0)
    ee = float(np.median(ee_all)) if len(ee_all) else float("nan")
    if cfg.tau_dyn is not None:
        return TauCalibration(float(cfg.tau_dyn), "fixed", pct, obj, ee)
    if policy.reads_scene_cloud:
        return TauCalibration(pct, "percentile", pct, obj, ee)
    if cfg.tau_rule in EE_TAU_RULES:
        if scene is None:
            raise PdxError(
                f"tau rule {cfg.tau_rule} needs the dataset's hand model (or choose --tau-rule percentile-object)"
            )
        floor = cfg.tau_rule == "ee-1cm-floor" and np.isfinite(pct)  # no finite clean e^dyn: no floor
        tau = float(max(ee, pct)) if floor else ee
        return TauCalibration(tau, cfg.tau_rule, pct, obj, ee)
    return TauCalibration(float(np.nanmax([pct, obj])), "percentile-object", pct, obj, ee)


def _stage1_diagnostics(
    policy: Stage2Policy,
    art: Artifact,
    lat: dict[str, torch.Tensor],
    frames: np.ndarray,
    bounds: list[tuple[int, int]],
    valid: np.ndarray,
    rate: float,
    cfg: EvalConfig,
) -> dict[str, float]:
    """fdm_copy_ratio (one step and over ``cfg.dream_horizon_s``), idm_dream_mse and the latent probe
    (pipelines.evaluation.diagnostics) on the evaluated frames."""
    stage1, z = policy.stage1, lat["z_obs"]
    actions = art.array("data/action")[...]
    out: dict[str, float] = {}
    one = successor_pairs(frames, bounds, valid, 1)
    fdm_e, copy_e = fdm_copy_ratio(stage1, z, actions, one, 1)
    out.update(fdm_error=fdm_e, copy_error=copy_e, fdm_copy_ratio=fdm_e / copy_e if copy_e > 0 else float("nan"))
    k = max(1, round(cfg.dream_horizon_s * rate))
    fdm_k, copy_k = fdm_copy_ratio(stage1, z, actions, successor_pairs(frames, bounds, valid, k)[:: max(1, k // 4)], k)
    out["fdm_copy_ratio_horizon"] = fdm_k / copy_k if copy_k > 0 else float("nan")
    if len(one):
        dream = idm_dream_latents(stage1, z, actions, one)
        out["idm_dream_mse"] = float(((dream - lat["z_vae"][torch.as_tensor(one + 1)]) ** 2).sum(-1).mean())
    names = list(art.root["meta"].attrs["region_names"])
    palm = np.array([i for i, n in enumerate(names) if n == "palm" or n.startswith("palm.")])
    point_part, region = art.array("meta/point_part")[...], art.array("meta/hand_region")[...]
    train = np.concatenate([np.arange(*bounds[int(e)]) for e in split_episodes(art, "train")] or [np.zeros(0, int)])
    train = train[valid[train]]
    train = train[np.linspace(0, len(train) - 1, min(len(train), 4000)).astype(int)] if len(train) else train
    test = frames[valid[frames]]
    if len(palm) and len(train) and len(test) and (point_part == -1).any():
        clouds = art.array("data/point_cloud")
        y_tr = palm_offsets(clouds.get_orthogonal_selection((train,)), point_part, region, palm)
        y_te = palm_offsets(clouds.get_orthogonal_selection((test,)), point_part, region, palm)
        rms, base = ridge_probe_rms(z[train].numpy(), y_tr, z[test].numpy(), y_te)
        out.update(latent_probe_rms_m=rms, latent_probe_baseline_m=base)
    return out


def evaluate_offline(
    policy_path: Path,
    dataset_path: Path,
    out: Path,
    cfg: EvalConfig,
    force: bool = False,
    progress: Progress | None = None,
    report: Path | None = None,
) -> EvalOutcome:
    """Evaluate ``policy_path`` on ``dataset_path``'s ``cfg.split`` episodes; writes an ``evaluation`` artifact
    (and, with ``report``, report.md and figures in that folder)."""
    say = progress or (lambda _m: None)
    pol_art = open_artifact(policy_path, POLICY)
    name = str(pol_art.attrs.get("variant"))
    s1_cloud = (pol_art.attrs.get("stage1_config") or {}).get("cloud", "point_cloud")
    if (name in VARIANTS and VARIANTS[name].reads_scene_cloud) or s1_cloud != "point_cloud":
        who = f"variant {name}" if s1_cloud == "point_cloud" else f"this {name} policy (its stage 1's encoder)"
        raise input_error(
            pol_art.path,
            f"{who} reads a depth camera's scene cloud; pdx eval replays and occludes the interaction "
            "cloud: evaluate it in the loop (pdx eval sim)",
        )
    art = open_artifact(dataset_path, DATASET)
    check_stage1_fits(pol_art, art, "policy")
    episodes = split_episodes(art, cfg.split)
    params = {"config": dataclasses.asdict(cfg)}
    plan = plan_output(
        out, EVALUATION, params, [artifact_input("policy", pol_art), artifact_input("dataset", art)], force
    )
    if plan.up_to_date:
        if report is not None and not (report / "report.md").is_file():
            from pipelines.evaluation.report import write_evaluation_report

            write_evaluation_report(out, dataset_path, report)
        return EvalOutcome(out, True, dict(open_artifact(out).attrs))
    policy = load_policy(policy_path)
    store = FrameStore(art)
    ends = art.array("meta/episode_ends")[...]
    bounds = episode_bounds(ends)
    check_policy_fits(pol_art, policy, art, np.concatenate([np.arange(*bounds[int(e)]) for e in episodes]))
    ts = art.array("data/timestamp")[...]
    rate = 1.0 / float(np.median(np.diff(ts))) if len(ts) > 1 else 30.0
    point_part = art.array("meta/point_part")[...]
    names = dataset_names(art)
    arm = cfg.arm_joints if cfg.arm_joints is not None else arm_joint_count(names.get("action_names", []))
    data = {}
    for e in episodes:
        s, t = bounds[int(e)]
        f = store.frames(np.arange(s, t))
        data[int(e)] = f
    scene = scene_of_dataset(art) if cfg.tau_rule in EE_TAU_RULES and cfg.tau_dyn is None and policy.has_fdm else None
    cal = calibrate_tau_dyn(policy, data, point_part, cfg, say, scene)
    tau = cal.tau
    # --- clean runs (Dream on), action errors, phase, e_dyn
    ctrl = DreamController(
        policy, tau, dream=cfg.dream, seed=cfg.seed, attention=policy.variant.backbone == "transformer"
    )
    clean: dict[int, EpisodeRun] = {}
    first_pred, first_true, chunk_pred, chunk_true, chunk_hold = [], [], [], [], []
    for e, f in data.items():
        say(f"evaluating episode {e}")
        run = _run(ctrl, f["point_cloud"], f["state"], f["action"])
        clean[e] = run
        L = len(f["action"])
        for t, chunk in run.plans:
            n = min(len(chunk), L - t)
            first_pred.append(chunk[0])
            first_true.append(f["action"][t])
            chunk_pred.append(chunk[:n])
            chunk_true.append(f["action"][t : t + n])
            chunk_hold.append(np.repeat(f["action"][max(0, t - 1)][None], n, axis=0))  # repeat the last action
    # constant action features (commanded at their training value) are left out of the errors
    moving = ~policy.action_fixed.numpy()
    arm_moving = int(moving[:arm].sum())
    first = split_mse(np.array(first_pred)[:, moving], np.array(first_true)[:, moving], arm_moving)
    whole = split_mse(np.concatenate(chunk_pred)[:, moving], np.concatenate(chunk_true)[:, moving], arm_moving)
    hold = split_mse(np.concatenate(chunk_hold)[:, moving], np.concatenate(chunk_true)[:, moving], arm_moving)
    # --- IDM and phase on the latent table of the split's frames
    frames = np.concatenate([np.arange(*bounds[e]) for e in data])
    idm = {"latent_mse": float("nan"), "prox_mae": float("nan")}
    phase = {"accuracy": float("nan"), "f1": float("nan")}
    lags = []
    diag = dict.fromkeys(
        (
            "fdm_copy_ratio",
            "fdm_copy_ratio_horizon",
            "fdm_error",
            "copy_error",
            "idm_dream_mse",
            "latent_probe_rms_m",
            "latent_probe_baseline_m",
        ),
        float("nan"),
    )
    if policy.stage1 is not None:
        say("diagnostics: FDM against 'nothing changes', IDM on the inference path, latent probe")
        lat = frame_latents(policy.stage1, store, ends, torch.device("cpu"))
        valid_all = art.array("data/valid")[...].astype(bool)
        ok = torch.as_tensor(valid_all)[frames]
        z_idm, z_vae = lat["z_idm"][frames][ok], lat["z_vae"][frames][ok]
        diag.update(_stage1_diagnostics(policy, art, lat, frames, bounds, valid_all, rate, cfg))
        with torch.inference_mode():
            recon = policy.stage1.vae.decoder(z_idm).numpy()
            prox = np.nan_to_num(art.array("data/prox")[...][frames][ok.numpy()])
            idm = {
                "latent_mse": float(((z_idm - z_vae) ** 2).sum(-1).mean()),
                "prox_mae": float(np.abs(recon - prox).mean()),
            }
            # the phase head's own decision (logit > 0), whatever the gate schedule's temperature
            p_all = torch.sigmoid(policy.phase(lat["z_obs"][frames])).numpy()
            traj = art.array("data/traj")[...][frames].astype(bool)
            phase = binary_scores(p_all > 0.5, traj)
            offset = 0
            for e in data:
                s, t = bounds[e]
                n = t - s
                a, b = onset(traj[offset : offset + n]), onset(p_all[offset : offset + n] > 0.5)
                if a is not None and b is not None:
                    lags.append((b - a) / rate)
                offset += n
    # --- occlusion robustness
    durations = list(cfg.occlusion_s)
    L_max = max(len(f["action"]) for f in data.values())
    deviation = np.full((len(durations), 2, len(data), L_max), np.nan, np.float32)
    occ_rows = []
    e_dyn_occ, dream_occ = np.zeros(0, np.float32), np.zeros(0, np.int8)  # stays empty when no episode has an onset
    references = {cfg.dream: clean}  # the clean run of each Dream setting, computed once
    other = DreamController(policy, tau, dream=not cfg.dream, seed=cfg.seed)
    references[not cfg.dream] = {e: _run(other, f["point_cloud"], f["state"], f["action"]) for e, f in data.items()}
    for di, d in enumerate(durations):
        n = round(d * rate)
        for mi, dream in enumerate((False, True)):
            c = DreamController(policy, tau, dream=dream, seed=cfg.seed)
            inside, after, horizon, dream_in, dream_after = [], [], [], [], []
            for ei, (e, f) in enumerate(data.items()):
                traj = f["traj"].astype(bool)
                start = onset(traj)
                if start is None:
                    continue
                stop = min(len(traj), start + n)
                cl, _ = occlude(f["point_cloud"], f["valid"].astype(bool), point_part, start, stop, cfg.occlusion_mode)
                ref = references[dream][e]
                occ = _run(c, cl, f["state"], f["action"])
                dev = np.linalg.norm(occ.actions - ref.actions, axis=1)
                deviation[di, mi, ei, : len(dev)] = dev
                inside.append(dev[start:stop].mean())
                rec = dev[stop : stop + round(cfg.recovery_s * rate)]
                after.append(rec.mean() if len(rec) else np.nan)
                h = first_exceed(dev[start:stop], cfg.deviation_threshold)
                horizon.append(h / rate if h is not None else np.nan)
                dream_in.append(occ.dream[start:stop].mean())
                tail = occ.dream[stop : stop + round(cfg.recovery_s * rate)]
                dream_after.append(tail.mean() if len(tail) else np.nan)
                if dream and di == 0 and not len(e_dyn_occ):
                    e_dyn_occ, dream_occ = occ.e_dyn, occ.dream
            occ_rows.append(
                {
                    "duration_s": d,
                    "dream": dream,
                    "episodes": len(inside),
                    "deviation_during": finite_mean(inside),
                    "deviation_after": finite_mean(after),
                    "exceed_horizon_s": finite_mean(horizon),
                    "dream_fraction_during": finite_mean(dream_in),
                    "dream_fraction_after": finite_mean(dream_after),
                }
            )
    # --- runtime
    timing = {
        k: np.concatenate([np.asarray(r.timings.get(k, []), np.float64) for r in clean.values()])
        for k in ("encoder", "idm", "phase", "policy", "fdm", "step", "planning_step")
    }
    med = {k: float(np.median(v)) if len(v) else float("nan") for k, v in timing.items()}
    all_e = np.concatenate([r.e_dyn for r in clean.values()])
    all_dream = np.concatenate([r.dream for r in clean.values()])
    headline = {
        "variant": pol_art.attrs["variant"],
        "label": evaluation_label(pol_art, cfg),
        "split": cfg.split,
        "episodes": len(data),
        "frames": int(len(frames)),
        "rate_hz": rate,
        "arm_joints": arm,
        "action_mse": whole["all"],
        "action_mse_arm": whole["arm"],
        "action_mse_hand": whole["hand"],
        "action_mse_first": first["all"],
        "action_mse_first_arm": first["arm"],
        "action_mse_first_hand": first["hand"],
        "action_mse_hold": hold["all"],
        "action_mse_hold_arm": hold["arm"],
        "action_mse_hold_hand": hold["hand"],
        "action_features_scored": int(moving.sum()),
        "idm_latent_mse": idm["latent_mse"],
        "idm_inference_mse": idm["latent_mse"],
        "prox_mae": idm["prox_mae"],
        **diag,
        "phase_accuracy": phase["accuracy"],
        "phase_f1": phase["f1"],
        "phase_onset_lag_s": float(np.mean(lags)) if lags else None,
        "tau_dyn": tau,
        "tau_dyn_rule": cal.rule,
        "tau_dyn_percentile": cal.percentile,
        "tau_dyn_object_1cm": cal.object_1cm,
        "tau_dyn_ee_1cm": cal.ee_1cm,
        **{f"e_dyn_{k}": v for k, v in percentiles(all_e).items()},
        "dream_fraction_clean": float(all_dream.mean()),
        "occlusion": occ_rows,
        "controller_hz": 1.0 / med["planning_step"],
        "controller_frame_hz": 1.0 / med["step"],
        "runtime_ms": {k: v * 1e3 for k, v in med.items()},
    }
    headline = _finite_or_none(headline)
    figures = None
    if report is not None:  # the report's dataset pictures first: a dataset that fails to read writes nothing
        from pipelines.evaluation.report import dataset_figures

        figures = dataset_figures(dataset_path, int(next(iter(data))), report)
    with ArtifactWriter(plan) as w:
        w.array("frames/e_dyn", all_e.astype(np.float32))
        w.array("frames/mode", all_dream.astype(np.int8))
        w.array("frames/p_int", np.concatenate([r.p_int for r in clean.values()]).astype(np.float32))
        w.array("frames/gate", np.concatenate([r.gate for r in clean.values()]).astype(np.float32))
        w.array("frames/attention_prox", np.concatenate([r.attention_prox for r in clean.values()]).astype(np.float32))
        w.array("frames/index", frames.astype(np.int64))
        owner = np.concatenate([np.full(bounds[e][1] - bounds[e][0], e) for e in data])
        w.array("frames/episode", owner.astype(np.int32))
        first_err = (np.array(first_pred) - np.array(first_true))[:, moving] ** 2
        w.array("chunks/error_first", first_err.mean(-1).astype(np.float32))
        w.array(
            "chunks/error_chunk",
            np.array(
                [((p - t)[:, moving] ** 2).mean() for p, t in zip(chunk_pred, chunk_true, strict=True)], np.float32
            ),
        )
        w.array("occlusion/deviation", deviation)
        w.array("occlusion/durations_s", np.array(durations, np.float64))
        w.array("occlusion/e_dyn_example", np.asarray(e_dyn_occ, np.float32))
        w.array("occlusion/dream_example", np.asarray(dream_occ, np.int8))
        for k, v in timing.items():
            w.array(f"timing/{k}", v)
        w.attrs(**headline)
    if report is not None:
        from pipelines.evaluation.report import write_evaluation_report

        write_evaluation_report(out, dataset_path, report, figures)
    return EvalOutcome(out, False, headline)
