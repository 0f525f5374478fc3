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
from pipelines.errors import PdxError
from pipelines.evaluation.controller import DREAM, DreamController
from pipelines.evaluation.metrics import arm_joint_count, binary_scores, first_exceed, onset, percentiles, split_mse
from pipelines.learning.data import FrameStore, split_episodes
from pipelines.learning.latents import frame_latents
from pipelines.learning.sampler import episode_bounds
from pipelines.learning.stage2 import Stage2Policy
from pipelines.learning.train_stage1 import dataset_names
from pipelines.learning.train_stage2 import check_stage1_fits, load_policy

Progress = Callable[[str], None]


@dataclass
class EvalConfig:
    split: str = "val"
    occlusion_s: list[float] = field(default_factory=lambda: [2.0, 4.0, 6.0])
    occlusion_mode: str = "freeze"      # freeze: object points keep their last seen pose; remove: NaN, invalid
    recovery_s: float = 1.0             # window after an occlusion in which recovery is measured
    deviation_threshold: float = 0.05   # action deviation (robot units, L2 over joints) that counts as "off"
    tau_percentile: float = 99.0        # tau_dyn from clean e^dyn ...
    tau_shift_m: float = 0.01           # ... and from the latent change of a 1 cm object shift (the seed's rule)
    tau_dyn: float | None = None        # fixed threshold instead of the calibration
    arm_joints: int | None = None       # leading action features of the arm (default: from the action names)
    dream: bool = True                  # False: the main runs never dream (the seed's "w/o closed-loop")
    seed: int = 0


@dataclass
class EpisodeRun:
    """Per-frame record of one controller pass over one episode."""

    actions: np.ndarray                 # (L, A)
    e_dyn: np.ndarray                   # (L,)
    dream: np.ndarray                   # (L,) bool
    p_int: np.ndarray                   # (L,)
    attention_prox: np.ndarray          # (L,) share of cross-attention on proximity tokens (NaN when not planned)
    plans: list[tuple[int, np.ndarray]]  # (frame, chunk (T_a, A))
    timings: dict[str, list[float]]


def _run(controller: DreamController, clouds: np.ndarray, states: np.ndarray, expert: np.ndarray) -> EpisodeRun:
    controller.reset()
    L = len(clouds)
    rec = EpisodeRun(np.zeros((L, expert.shape[1]), np.float32), np.full(L, np.nan), np.zeros(L, bool),
                     np.full(L, np.nan), np.full(L, np.nan), [], {})
    for t in range(L):
        s = controller.step(clouds[t], states[t], executed=expert[t - 1] if t else None)
        rec.actions[t], rec.e_dyn[t], rec.dream[t], rec.p_int[t] = s.action, s.e_dyn, s.mode == DREAM, s.p_int
        if s.plan is not None:
            rec.plans.append((t, s.plan))
            if s.attention_prox is not None:
                rec.attention_prox[t] = s.attention_prox
        for k, v in s.timings.items():
            rec.timings.setdefault(k, []).append(v)
        if s.plan is not None:
            rec.timings.setdefault("planning_step", []).append(s.timings["step"])
    return rec


def occlude(clouds: np.ndarray, valid: np.ndarray, point_part: np.ndarray, start: int, stop: int,
            mode: str) -> tuple[np.ndarray, np.ndarray]:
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
    action normaliser must cover the dataset's actions (a range more than 50 % wider means other units)."""
    check_stage1_fits(policy_art, dataset, "policy")
    actions = dataset.array("data/action")[...][frames]
    lo = (policy.normalizer.action_offset - policy.normalizer.action_scale).numpy()
    hi = (policy.normalizer.action_offset + policy.normalizer.action_scale).numpy()
    span = np.maximum(hi - lo, 1e-6)
    outside = np.maximum(lo - actions.min(0), actions.max(0) - hi) / span
    bad = np.flatnonzero(outside > 0.5)
    if len(bad):
        names = dataset_names(dataset).get("action_names", [])
        name = names[bad[0]] if bad[0] < len(names) else f"#{bad[0]}"
        raise PdxError(f"{dataset.path}: action '{name}' spans [{actions[:, bad[0]].min():.3g}, "
                       f"{actions[:, bad[0]].max():.3g}] but the policy's normaliser was fitted on "
                       f"[{lo[bad[0]]:.3g}, {hi[bad[0]]:.3g}] (other units or another robot?)")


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
    on the robot state, ``policy.state_condition``) and w/o closed-loop."""
    label = str(policy_art.attrs["variant"])
    if (policy_art.attrs.get("config") or {}).get("policy.state_condition", False):
        label += " + state"
    s1 = policy_art.attrs.get("stage1_config") or {}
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


def _tau_from_shift(policy: Stage2Policy, clouds: np.ndarray, states: np.ndarray, valid: np.ndarray,
                    point_part: np.ndarray, shift: float, rng: np.random.Generator) -> np.ndarray:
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


def calibrate_tau_dyn(policy: Stage2Policy, data: dict[int, dict[str, np.ndarray]], point_part: np.ndarray,
                      cfg: EvalConfig, say: Progress) -> tuple[float, float, float]:
    """(tau_dyn, its percentile rule, its 1 cm rule) from episodes' frames (``point_cloud``, ``state``,
    ``action``, ``valid``): max of the ``cfg.tau_percentile`` percentile of clean e^dyn (Dream off)
    and the median latent change of a ``cfg.tau_shift_m`` object shift; ``cfg.tau_dyn`` when set;
    infinite for a policy without FDM (Normal mode only)."""
    rng = np.random.default_rng(cfg.seed)
    probe = DreamController(policy, float("inf"), dream=False, seed=cfg.seed)
    clean_e, shift_e = [], []
    for e, f in data.items():
        say(f"calibrating tau_dyn on episode {e}")
        clean_e.append(_run(probe, f["point_cloud"], f["state"], f["action"]).e_dyn)
        shift_e.append(_tau_from_shift(policy, f["point_cloud"], f["state"], f["valid"].astype(bool), point_part,
                                       cfg.tau_shift_m, rng))
    e_clean = np.concatenate(clean_e)
    finite = e_clean[np.isfinite(e_clean)]
    tau_pct = float(np.percentile(finite, cfg.tau_percentile)) if len(finite) else float("inf")
    shifts = np.concatenate(shift_e)
    tau_1cm = float(np.median(shifts)) if len(shifts) else float("nan")
    tau = cfg.tau_dyn if cfg.tau_dyn is not None else float(np.nanmax([tau_pct, tau_1cm]))
    if not policy.variant.pretrained:
        tau = float("inf")
    return tau, tau_pct, tau_1cm


def evaluate(policy_path: Path, dataset_path: Path, out: Path, cfg: EvalConfig, force: bool = False,
             progress: Progress | None = None, report: Path | None = None) -> EvalOutcome:
    """Evaluate ``policy_path`` on ``dataset_path``'s ``cfg.split`` episodes; writes an ``evaluation`` artifact
    (and, with ``report``, report.md and figures in that folder)."""
    say = progress or (lambda _m: None)
    pol_art = open_artifact(policy_path, POLICY)
    art = open_artifact(dataset_path, DATASET)
    check_stage1_fits(pol_art, art, "policy")
    episodes = split_episodes(art, cfg.split)
    params = {"config": dataclasses.asdict(cfg)}
    plan = plan_output(out, EVALUATION, params, [artifact_input("policy", pol_art), artifact_input("dataset", art)],
                       force)
    if plan.up_to_date:
        if report is not None and not (report / "report.md").is_file():
            from pipelines.evaluation.report import write_report

            write_report(out, dataset_path, report)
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
        too_long = [d for d in cfg.occlusion_s if round(d * rate) > t - s]
        if too_long:
            raise PdxError(f"{dataset_path}: occlusion window of {too_long[0]:g} s ({round(too_long[0] * rate)} "
                           f"frames) is longer than episode {int(e)} ({t - s} frames at {rate:.1f} Hz)")
    tau, tau_pct, tau_1cm = calibrate_tau_dyn(policy, data, point_part, cfg, say)
    # --- clean runs (Dream on), action errors, phase, e_dyn
    ctrl = DreamController(policy, tau, dream=cfg.dream, seed=cfg.seed,
                           attention=policy.variant.backbone == "transformer")
    clean: dict[int, EpisodeRun] = {}
    first_pred, first_true, chunk_pred, chunk_true = [], [], [], []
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
            chunk_true.append(f["action"][t:t + n])
    first = split_mse(np.array(first_pred), np.array(first_true), arm)
    whole = split_mse(np.concatenate(chunk_pred), np.concatenate(chunk_true), arm)
    # --- IDM and phase on the latent table of the split's frames
    frames = np.concatenate([np.arange(*bounds[e]) for e in data])
    idm = {"latent_mse": float("nan"), "prox_mae": float("nan")}
    phase = {"accuracy": float("nan"), "f1": float("nan")}
    lags = []
    if policy.stage1 is not None:
        lat = frame_latents(policy.stage1, store, ends, torch.device("cpu"))
        ok = torch.as_tensor(art.array("data/valid")[...].astype(bool))[frames]
        z_idm, z_vae = lat["z_idm"][frames][ok], lat["z_vae"][frames][ok]
        with torch.inference_mode():
            recon = policy.stage1.vae.decoder(z_idm).numpy()
            prox = np.nan_to_num(art.array("data/prox")[...][frames][ok.numpy()])
            idm = {"latent_mse": float(((z_idm - z_vae) ** 2).sum(-1).mean()),
                   "prox_mae": float(np.abs(recon - prox).mean())}
            # the phase head's own decision (logit > 0), whatever the gate schedule's temperature
            p_all = torch.sigmoid(policy.phase(lat["z_obs"][frames])).numpy()
            traj = art.array("data/traj")[...][frames].astype(bool)
            phase = binary_scores(p_all > 0.5, traj)
            offset = 0
            for e in data:
                s, t = bounds[e]
                n = t - s
                a, b = onset(traj[offset:offset + n]), onset(p_all[offset:offset + n] > 0.5)
                if a is not None and b is not None:
                    lags.append((b - a) / rate)
                offset += n
    # --- occlusion robustness
    durations = list(cfg.occlusion_s)
    L_max = max(len(f["action"]) for f in data.values())
    deviation = np.full((len(durations), 2, len(data), L_max), np.nan, np.float32)
    occ_rows = []
    e_dyn_occ, dream_occ = {}, {}
    references = {cfg.dream: clean}     # the clean run of each Dream setting, computed once
    other = DreamController(policy, tau, dream=not cfg.dream, seed=cfg.seed)
    references[not cfg.dream] = {e: _run(other, f["point_cloud"], f["state"], f["action"]) for e, f in data.items()}
    for di, d in enumerate(durations):
        n = round(d * rate)
        for mi, dream in enumerate((False, True)):
            c = DreamController(policy, tau, dream=dream, seed=cfg.seed)
            inside, after, horizon = [], [], []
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
                deviation[di, mi, ei, :len(dev)] = dev
                inside.append(dev[start:stop].mean())
                rec = dev[stop:stop + round(cfg.recovery_s * rate)]
                after.append(rec.mean() if len(rec) else np.nan)
                h = first_exceed(dev[start:stop], cfg.deviation_threshold)
                horizon.append(h / rate if h is not None else np.nan)
                if dream and di == 0 and ei == 0:
                    e_dyn_occ, dream_occ = occ.e_dyn, occ.dream
            occ_rows.append({"duration_s": d, "dream": dream, "deviation_during": float(np.nanmean(inside)),
                             "deviation_after": float(np.nanmean(after)),
                             "exceed_horizon_s": float(np.nanmean(horizon)) if np.isfinite(horizon).any() else None})
    # --- runtime
    timing = {k: np.concatenate([np.asarray(r.timings.get(k, []), np.float64) for r in clean.values()])
              for k in ("encoder", "idm", "phase", "policy", "fdm", "step", "planning_step")}
    med = {k: float(np.median(v)) if len(v) else float("nan") for k, v in timing.items()}
    all_e = np.concatenate([r.e_dyn for r in clean.values()])
    all_dream = np.concatenate([r.dream for r in clean.values()])
    headline = {
        "variant": pol_art.attrs["variant"], "label": evaluation_label(pol_art, cfg), "split": cfg.split,
        "episodes": len(data), "frames": int(len(frames)),
        "rate_hz": rate, "arm_joints": arm,
        "action_mse": whole["all"], "action_mse_arm": whole["arm"], "action_mse_hand": whole["hand"],
        "action_mse_first": first["all"], "action_mse_first_arm": first["arm"], "action_mse_first_hand": first["hand"],
        "idm_latent_mse": idm["latent_mse"], "prox_mae": idm["prox_mae"],
        "phase_accuracy": phase["accuracy"], "phase_f1": phase["f1"],
        "phase_onset_lag_s": float(np.mean(lags)) if lags else None,
        "tau_dyn": tau, "tau_dyn_percentile": tau_pct, "tau_dyn_1cm": tau_1cm,
        **{f"e_dyn_{k}": v for k, v in percentiles(all_e).items()},
        "dream_fraction_clean": float(all_dream.mean()),
        "occlusion": occ_rows,
        "controller_hz": 1.0 / med["planning_step"], "controller_frame_hz": 1.0 / med["step"],
        "runtime_ms": {k: v * 1e3 for k, v in med.items()},
    }
    headline = _finite_or_none(headline)
    with ArtifactWriter(plan) as w:
        w.array("frames/e_dyn", all_e.astype(np.float32))
        w.array("frames/mode", all_dream.astype(np.int8))
        w.array("frames/p_int", np.concatenate([r.p_int for r in clean.values()]).astype(np.float32))
        w.array("frames/attention_prox", np.concatenate([r.attention_prox for r in clean.values()]).astype(np.float32))
        w.array("frames/index", frames.astype(np.int64))
        owner = np.concatenate([np.full(bounds[e][1] - bounds[e][0], e) for e in data])
        w.array("frames/episode", owner.astype(np.int32))
        w.array("chunks/error_first", ((np.array(first_pred) - np.array(first_true)) ** 2).mean(-1).astype(np.float32))
        w.array("chunks/error_chunk", np.array([((p - t) ** 2).mean() for p, t in zip(chunk_pred, chunk_true,
                                                                                          strict=True)], np.float32))
        w.array("occlusion/deviation", deviation)
        w.array("occlusion/durations_s", np.array(durations, np.float64))
        w.array("occlusion/e_dyn_example", np.asarray(e_dyn_occ, np.float32))
        w.array("occlusion/dream_example", np.asarray(dream_occ, np.int8))
        for k, v in timing.items():
            w.array(f"timing/{k}", v)
        w.attrs(**headline)
    if report is not None:
        from pipelines.evaluation.report import write_report

        write_report(out, dataset_path, report)
    return EvalOutcome(out, False, headline)
