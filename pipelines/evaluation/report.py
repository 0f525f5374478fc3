"""The evaluation report: ``report.md`` with the headline tables and PNG figures, from an evaluation artifact."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipelines.artifacts import EVALUATION, open_artifact, replace_atomic  # noqa: E402
from pipelines.evaluation.metrics import finite_mean  # noqa: E402
from pipelines.viz.pictures import visualise  # noqa: E402


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _shade(ax, t: np.ndarray, flags: np.ndarray, colour: str, label: str) -> None:
    dt = (t[1] - t[0]) if len(t) > 1 else 1.0
    first = True
    for i in np.flatnonzero(flags):
        ax.axvspan(t[i] - dt / 2, t[i] + dt / 2, color=colour, alpha=0.25, lw=0, label=label if first else None)
        first = False


def dataset_figures(dataset: Path, episode: int, folder: Path) -> list[Path]:
    """The report's pictures of the dataset (a frame's cloud, the episode's proximity), into ``folder``
    (made once the dataset is read)."""
    return [f for f in visualise(dataset, episode, None, folder) if f.suffix == ".png"]


def write_evaluation_report(
    evaluation: Path, dataset: Path, folder: Path, figures: list[Path] | None = None
) -> list[Path]:
    """Write report.md and the figures into ``folder``; returns the files written. ``figures``: the
    dataset's, drawn already (:func:`dataset_figures`, before the evaluation was written, so that a dataset
    that fails to read fails the evaluation, not its report)."""
    art = open_artifact(evaluation, EVALUATION)
    a = art.attrs
    folder.mkdir(parents=True, exist_ok=True)
    rate = float(a["rate_hz"])
    episode = art.array("frames/episode")[...]
    first_ep = int(episode[0])
    sel = episode == first_ep
    e_dyn = art.array("frames/e_dyn")[...][sel]
    dream = art.array("frames/mode")[...][sel].astype(bool)
    p_int = art.array("frames/p_int")[...][sel]
    att = art.array("frames/attention_prox")[...][sel]
    t = np.arange(len(e_dyn)) / rate
    tau = float(a["tau_dyn"]) if a["tau_dyn"] is not None else float("inf")
    files = []

    def edyn_png(path: Path) -> None:
        occ_e = art.array("occlusion/e_dyn_example")[...]
        occ_d = art.array("occlusion/dream_example")[...].astype(bool)
        fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True, layout="constrained")
        for ax, e, d, title in (
            (axes[0], e_dyn, dream, "clean"),
            (
                axes[1],
                occ_e,
                occ_d,
                f"occluded {art.array('occlusion/durations_s')[0]:g} s from contact onset, Dream on",
            ),
        ):
            tt = np.arange(len(e)) / rate
            if len(e):
                ax.plot(tt, e, lw=0.9, label="e_dyn")
                _shade(ax, tt, d, "tab:purple", "Dream mode")
            if np.isfinite(tau):
                ax.axhline(tau, color="tab:red", lw=0.8, ls="--", label=f"tau_dyn {tau:.3g}")
            ax.set(ylabel="e_dyn (latent units)", title=f"episode {first_ep}, {title}")
            if ax.get_legend_handles_labels()[0]:  # an empty panel (no occlusion example, no tau) has none
                ax.legend(fontsize=7, loc="upper right")
        axes[1].set_xlabel("time (s)")
        fig.savefig(path, dpi=110, format="png")
        plt.close(fig)

    def occlusion_png(path: Path) -> None:
        dev = art.array("occlusion/deviation")[...]  # (durations, dream off/on, episodes, frames)
        durations = art.array("occlusion/durations_s")[...]
        fig, axes = plt.subplots(
            1, len(durations), figsize=(4 * len(durations), 3.2), squeeze=False, layout="constrained", sharey=True
        )
        for i, d in enumerate(durations):
            ax = axes[0, i]
            for m, label in ((0, "Dream off"), (1, "Dream on")):
                curve = finite_mean(dev[i, m], axis=0) if np.isfinite(dev[i, m]).any() else np.zeros(0)
                ax.plot(np.arange(len(curve)) / rate, curve, lw=0.9, label=label)
            ax.axhline(float(a.get("deviation_threshold", 0.05) or 0.05), color="0.5", lw=0.7, ls=":")
            ax.set(title=f"occlusion {d:g} s", xlabel="time in episode (s)")
            ax.legend(fontsize=7)
        axes[0, 0].set_ylabel("action deviation from clean run")
        fig.savefig(path, dpi=110, format="png")
        plt.close(fig)

    def pint_png(path: Path) -> None:
        fig, ax = plt.subplots(figsize=(9, 3), layout="constrained")
        ax.plot(t, p_int, lw=0.9, label="p_int")
        ok = np.isfinite(att)
        if ok.any():
            ax.step(t[ok], att[ok], where="post", lw=0.9, label="attention on proximity tokens")
            ax.step(t[ok], 1 - att[ok], where="post", lw=0.9, label="attention on observation tokens")
        ax.set(ylim=(-0.05, 1.05), xlabel="time (s)", title=f"episode {first_ep}: p_int and cross-attention shares")
        ax.legend(fontsize=7, loc="upper left")
        fig.savefig(path, dpi=110, format="png")
        plt.close(fig)

    files.append(replace_atomic(folder / "e_dyn.png", edyn_png))
    files.append(replace_atomic(folder / "occlusion.png", occlusion_png))
    files.append(replace_atomic(folder / "p_int_attention.png", pint_png))
    files += figures if figures is not None else dataset_figures(dataset, first_ep, folder)

    rt = a.get("runtime_ms") or {}
    lines = [
        f"# Evaluation of `{a['variant']}` on {a['episodes']} {a['split']} episodes ({a['frames']} frames)",
        "",
        f"Evaluation artifact: `{evaluation}`; dataset `{dataset}`.",
        "",
        "## Actions (robot units², expert = recorded actions)",
        "",
        "| | all | arm | hand |",
        "| --- | --- | --- | --- |",
        f"| first action of each chunk | {_fmt(a['action_mse_first'])} | {_fmt(a['action_mse_first_arm'])} | "
        f"{_fmt(a['action_mse_first_hand'])} |",
        f"| whole chunk (T_a) | {_fmt(a['action_mse'])} | {_fmt(a['action_mse_arm'])} | {_fmt(a['action_mse_hand'])} |",
        f"| baseline: repeat the last action | {_fmt(a.get('action_mse_hold'))} | "
        f"{_fmt(a.get('action_mse_hold_arm'))} | {_fmt(a.get('action_mse_hold_hand'))} |",
        "",
        f"Arm: the first {a['arm_joints']} action features. Every planned chunk of every evaluated episode is "
        f"scored, over the {a.get('action_features_scored')} action features that move in the training data "
        "(the constant ones are commanded at their training value). The policy helps only where its error is "
        "below the baseline's.",
        "",
        "## Stage 1 on the inference path",
        "",
        "| figure | value | baseline |",
        "| --- | --- | --- |",
        f"| FDM one-step latent error / 'nothing changes' (`fdm_copy_ratio`, < 1: the FDM helps) | "
        f"{_fmt(a.get('fdm_copy_ratio'))} | 1 |",
        f"| the same over the Dream horizon (`fdm_copy_ratio_horizon`) | {_fmt(a.get('fdm_copy_ratio_horizon'))} | 1 |",
        f"| IDM latent vs VAE target, real encoder latents (`idm_inference_mse`) | {_fmt(a.get('idm_inference_mse'))} "
        "| – |",
        f"| IDM latent vs VAE target, from an FDM prediction (`idm_dream_mse`) | {_fmt(a.get('idm_dream_mse'))} | – |",
        f"| ridge probe z_obs -> object relative to the palm, RMS m (`latent_probe_rms_m`) | "
        f"{_fmt(a.get('latent_probe_rms_m'))} | {_fmt(a.get('latent_probe_baseline_m'))} (the mean offset) |",
        "",
        "## Proximity and phase",
        "",
        f"- IDM proximity latent vs VAE target (squared error): {_fmt(a['idm_latent_mse'])}",
        f"- reconstructed region proximity, mean absolute error: {_fmt(a['prox_mae'])}",
        f"- phase head: accuracy {_fmt(a['phase_accuracy'])}, F1 {_fmt(a['phase_f1'])}, onset lag "
        f"{_fmt(a['phase_onset_lag_s'])} s (positive: after the labelled contact onset)",
        "",
        "## Dynamics consistency",
        "",
        f"- tau_dyn {_fmt(a['tau_dyn'])}, set by the rule `{a.get('tau_dyn_rule')}` (1 cm end-effector deviation "
        f"{_fmt(a.get('tau_dyn_ee_1cm'))}, 1 cm object shift {_fmt(a.get('tau_dyn_object_1cm'))}, clean e_dyn "
        f"percentile {_fmt(a.get('tau_dyn_percentile'))})",
        f"- e_dyn on clean data: p50 {_fmt(a['e_dyn_p50'])}, p90 {_fmt(a['e_dyn_p90'])}, p99 {_fmt(a['e_dyn_p99'])}, "
        f"max {_fmt(a['e_dyn_max'])}; Dream mode on {100 * (a['dream_fraction_clean'] or 0):.1f} % of clean frames",
        "",
        "![e_dyn](e_dyn.png)",
        "",
        "## Occlusion robustness (from contact onset)",
        "",
        "| occlusion (s) | Dream | episodes | deviation during | deviation after | exceeds threshold after (s) | "
        "Dream share during | Dream share after |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *[
            f"| {r['duration_s']:g} | {'on' if r['dream'] else 'off'} | {r.get('episodes', '–')} | "
            f"{_fmt(r['deviation_during'])} | {_fmt(r['deviation_after'])} | {_fmt(r['exceed_horizon_s'])} | "
            f"{_fmt(r.get('dream_fraction_during'))} | {_fmt(r.get('dream_fraction_after'))} |"
            for r in a["occlusion"]
        ],
        "",
        "Episodes without a contact onset have no occlusion window and are not counted here."
        if any(r.get("episodes") == 0 for r in a["occlusion"])
        else "",
        "",
        "![occlusion](occlusion.png)",
        "",
        "## Runtime (batch 1, this machine)",
        "",
        "| component | ms |",
        "| --- | --- |",
        *[f"| {k} | {_fmt(v)} |" for k, v in rt.items()],
        "",
        f"Whole Algorithm-1 step (planning frame): **{_fmt(a['controller_hz'])} Hz**; average control frame "
        f"{_fmt(a['controller_frame_hz'])} Hz.",
        "",
        "## Figures",
        "",
        "![p_int](p_int_attention.png)",
        "",
        *[f"![{f.stem}]({f.name})" for f in files[3:]],
        "",
    ]
    files.append(replace_atomic(folder / "report.md", lambda p: p.write_text("\n".join(lines))))
    return files
