"""``pdx eval``: offline evaluation of a policy (Algorithm-1 controller) and comparison of several."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say
from pipelines.errors import PdxError
from pipelines.evaluation.compare import compare
from pipelines.evaluation.offline import EvalConfig, evaluate


@guarded
def eval_command(
    targets: list[Path] = typer.Argument(..., help="POLICY DATASET, or with --compare: POLICY [POLICY ...]."),
    output: Path = typer.Option(..., "-o", "--output", help="Evaluation artifact (.zarr), or the table folder "
                                "with --compare."),
    compare_: bool = typer.Option(False, "--compare", help="Evaluate several policies and write one table."),
    dataset: Path | None = typer.Option(None, help="With --compare: the dataset (default: the policies' own)."),
    split: str = typer.Option("val", help="Episodes to evaluate on: val or train."),
    occlusion: list[float] = typer.Option([2.0, 4.0, 6.0], help="Occlusion window lengths in seconds, from "
                                          "contact onset (repeatable)."),
    occlusion_mode: str = typer.Option("freeze", help="freeze (object points keep their last pose) or remove."),
    tau_dyn: float | None = typer.Option(None, help="Fixed dynamics threshold instead of the calibration."),
    arm_joints: int | None = typer.Option(None, help="Leading action features of the arm (default: from names)."),
    report: Path | None = typer.Option(None, help="Report folder (default: OUTPUT without .zarr + _report)."),
    seed: int = typer.Option(0, help="Noise seed of the policy's sampler."),
    dream: bool = typer.Option(True, "--dream/--no-dream", help="--no-dream: never switch to Dream mode "
                               "(the seed's w/o closed-loop ablation)."),
    force: bool = typer.Option(False, "--force", help="Replace existing outputs."),
) -> None:
    """Evaluate a policy on held-out episodes with the dynamics-consistency guided controller.

    Examples:

      pdx eval runs/sample/policy.zarr runs/sample/dataset.zarr -o runs/sample/eval.zarr --occlusion 1 --occlusion 2

      pdx eval --compare runs/a/policy.zarr runs/b/policy.zarr -o runs/table --occlusion 1

      pdx inspect runs/sample/eval.zarr --json
    """
    cfg = EvalConfig(split=split, occlusion_s=list(occlusion), occlusion_mode=occlusion_mode, tau_dyn=tau_dyn,
                     arm_joints=arm_joints, seed=seed, dream=dream)
    if compare_:
        rows, files = compare(list(targets), dataset, output, cfg, force=force, progress=say)
        say(f"compared {sum(r['artifacts'] for r in rows)} policies in {len(rows)} variants -> {files[0]}")
        return
    if len(targets) != 2:
        raise PdxError(f"pdx eval: expected POLICY DATASET, got {len(targets)} paths (several policies: --compare)")
    folder = report or output.with_name(output.name.removesuffix(".zarr") + "_report")
    outcome = evaluate(targets[0], targets[1], output, cfg, force=force, progress=say, report=folder)
    if outcome.up_to_date:
        say(f"{output}: up to date (same policy, dataset and settings); use --force to re-evaluate")
        return
    h = outcome.headline
    def fmt(key: str) -> str:
        return "n/a" if h.get(key) is None else f"{h[key]:.4g}"

    say(f"action MSE {fmt('action_mse')} (arm {fmt('action_mse_arm')}, hand {fmt('action_mse_hand')}), "
        f"phase accuracy {fmt('phase_accuracy')}, tau_dyn {fmt('tau_dyn')}, controller {fmt('controller_hz')} Hz "
        f"-> {output}; report {folder / 'report.md'}")
