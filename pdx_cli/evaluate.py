"""``pdx eval``: offline evaluation of a policy (Algorithm-1 controller) and comparison of several."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say
from pipelines.errors import PdxError
from pipelines.evaluation.compare import compare
from pipelines.evaluation.offline import EvalConfig, evaluate_offline
from pipelines.sim.tasks import TASKS


@guarded
def eval_command(
    targets: list[Path] = typer.Argument(
        ..., help="POLICY DATASET; with --sim: POLICY; with --compare: POLICY [POLICY ...]."
    ),
    output: Path = typer.Option(
        ..., "-o", "--output", help="Evaluation artifact (.zarr), or the table folder with --compare."
    ),
    compare_: bool = typer.Option(False, "--compare", help="Evaluate several policies and write one table."),
    dataset: Path | None = typer.Option(None, help="With --compare: the dataset (default: the policies' own)."),
    split: str = typer.Option("val", help="Episodes to evaluate on: val or train."),
    occlusion: list[float] | None = typer.Option(
        None,
        help="Occlusion window lengths in seconds, from contact "
        "onset (repeatable; default 2 4 6, with --sim 0.25 0.5 0.75).",
    ),
    occlusion_mode: str = typer.Option("freeze", help="freeze (object points keep their last pose) or remove."),
    tau_dyn: float | None = typer.Option(None, help="Fixed dynamics threshold instead of the calibration."),
    tau_rule: str = typer.Option(
        "ee-1cm",
        help="How tau_dyn is calibrated: ee-1cm (the seed's: the latent change "
        "of a 1 cm end-effector deviation) or percentile-object (docs/evaluation.md).",
    ),
    arm_joints: int | None = typer.Option(None, help="Leading action features of the arm (default: from names)."),
    report: Path | None = typer.Option(None, help="Report folder (default: OUTPUT without .zarr + _report)."),
    seed: int = typer.Option(0, help="Noise seed of the policy's sampler."),
    dream: bool = typer.Option(
        True, "--dream/--no-dream", help="--no-dream: never switch to Dream mode (the seed's w/o closed-loop ablation)."
    ),
    sim: str | None = typer.Option(
        None, "--sim", help=f"Closed loop in this simulated task ({', '.join(TASKS)}) instead of offline on a dataset."
    ),
    episodes: int = typer.Option(20, help="With --sim: rollouts per seed."),
    seeds: list[int] = typer.Option([0, 1, 2], "--seeds", help="With --sim: evaluation seeds (repeatable)."),
    success: str = typer.Option(
        "steps", help="With --sim: steps (goal held > 25 steps, mj_envs) or end (goal at the last step, DP3)."
    ),
    occlusion_episodes: int | None = typer.Option(
        None, help="With --sim: rollouts per occlusion setting (default: --episodes)."
    ),
    frames: int = typer.Option(2, help="With --sim: rollouts drawn as frame strips in the report folder (0: none)."),
    threads: int = typer.Option(1, help="With --sim: torch threads for the batch-1 policy steps."),
    force: bool = typer.Option(False, "--force", help="Replace existing outputs."),
) -> None:
    """Evaluate a policy on held-out episodes with the dynamics-consistency guided controller.

    Examples:

      pdx eval runs/sample/policy.zarr runs/sample/dataset.zarr -o runs/sample/eval.zarr --occlusion 1 --occlusion 2

      pdx eval --compare runs/a/policy.zarr runs/b/policy.zarr -o runs/table --occlusion 1

      pdx eval runs/sim/relocate-policy.zarr --sim relocate -o runs/sim/relocate-eval.zarr

      pdx eval --compare runs/sim/relocate-*policy.zarr --sim relocate -o runs/sim/table

      pdx inspect runs/sample/eval.zarr --json
    """
    if sim is not None:
        _sim(
            targets,
            output,
            compare_,
            dataset,
            sim,
            episodes,
            seeds,
            success,
            occlusion,
            occlusion_episodes,
            dream,
            tau_dyn,
            tau_rule,
            frames,
            threads,
            report,
            force,
        )
        return
    cfg = EvalConfig(
        split=split,
        occlusion_s=list(occlusion or [2.0, 4.0, 6.0]),
        occlusion_mode=occlusion_mode,
        tau_dyn=tau_dyn,
        tau_rule=tau_rule,
        arm_joints=arm_joints,
        seed=seed,
        dream=dream,
    )
    if compare_:
        rows, files = compare(list(targets), dataset, output, cfg, force=force, progress=say)
        say(f"compared {sum(r['artifacts'] for r in rows)} policies in {len(rows)} variants -> {files[0]}")
        return
    if len(targets) != 2:
        raise PdxError(f"pdx eval: expected POLICY DATASET, got {len(targets)} paths (several policies: --compare)")
    folder = report or output.with_name(output.name.removesuffix(".zarr") + "_report")
    outcome = evaluate_offline(targets[0], targets[1], output, cfg, force=force, progress=say, report=folder)
    if outcome.up_to_date:
        say(f"{output}: up to date (same policy, dataset and settings); use --force to re-evaluate")
        return
    h = outcome.headline

    def fmt(key: str) -> str:
        return "n/a" if h.get(key) is None else f"{h[key]:.4g}"

    say(
        f"action MSE {fmt('action_mse')} (repeat-last-action baseline {fmt('action_mse_hold')}; arm "
        f"{fmt('action_mse_arm')}, hand {fmt('action_mse_hand')}), fdm_copy_ratio {fmt('fdm_copy_ratio')}, "
        f"idm_inference_mse {fmt('idm_inference_mse')}, latent probe {fmt('latent_probe_rms_m')} m, "
        f"phase accuracy {fmt('phase_accuracy')}, tau_dyn {fmt('tau_dyn')}, controller {fmt('controller_hz')} Hz "
        f"-> {output}; report {folder / 'report.md'}"
    )


def _sim(
    targets: list[Path],
    output: Path,
    compare_: bool,
    dataset: Path | None,
    task: str,
    episodes: int,
    seeds: list[int],
    success: str,
    occlusion: list[float] | None,
    occlusion_episodes: int | None,
    dream: bool,
    tau_dyn: float | None,
    tau_rule: str,
    frames: int,
    threads: int,
    report: Path | None,
    force: bool,
) -> None:
    from pipelines.evaluation.closed_loop import SimEvalConfig, evaluate_sim

    cfg = SimEvalConfig(
        task=task,
        episodes=episodes,
        seeds=list(seeds),
        success=success,
        dream=dream,
        tau_dyn=tau_dyn,
        tau_rule=tau_rule,
        occlusion_episodes=occlusion_episodes,
        frames=frames,
        threads=threads,
        **({"occlusion_s": list(occlusion)} if occlusion else {}),
    )
    if compare_:
        from pipelines.evaluation.compare import compare_sim

        rows, files = compare_sim(list(targets), output, cfg, force=force, progress=say)
        say(f"compared {sum(r['artifacts'] for r in rows)} policies in {len(rows)} variants -> {files[0]}")
        return
    if len(targets) != 1:
        raise PdxError(f"pdx eval --sim: expected one POLICY, got {len(targets)} paths (several policies: --compare)")
    folder = report or output.with_name(output.name.removesuffix(".zarr") + "_report")
    outcome = evaluate_sim(
        targets[0],
        output,
        cfg,
        dataset_path=dataset,
        force=force,
        progress=say,
        strips_dir=folder if frames > 0 else None,
    )
    if outcome.up_to_date:
        say(f"{output}: up to date (same policy and settings); use --force to re-evaluate")
        return
    h = outcome.headline
    occ = ", ".join(f"{r['duration_s']:g} s {'on' if r['dream'] else 'off'} {r['success']:.0%}" for r in h["occlusion"])
    say(
        f"{h['task']}: success {h['success_mean']:.1%} ± {h['success_std']:.1%} over seeds {h['seeds']} "
        f"({h['episodes']} episodes each, rule '{h['success_rule']}'); occlusion (Dream): {occ}; "
        f"{h['wall_s']:.0f} s -> {output}" + (f"; frames {folder}" if outcome.strips else "")
    )
