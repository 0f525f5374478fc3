"""``pdx eval offline | sim | compare``: a policy on held-out episodes, in the loop of a simulated task,
or several policies side by side in one table.

The spelling of pdx 0.1 (``pdx eval POLICY DATASET``, ``--sim TASK``, ``--compare``) still works for
this release: :func:`legacy_argv` rewrites it and says the new form."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from pdx_cli.common import guarded, say
from pdx_cli.options import with_group
from pipelines.errors import PdxError
from pipelines.evaluation.closed_loop import SimEvalConfig, evaluate_sim
from pipelines.evaluation.offline import DEFAULT_TAU_RULE, EvalConfig, evaluate_offline
from pipelines.sim.tasks import TASKS
from pipelines.sim.tracker import TrackerModel

app = typer.Typer(
    help="Evaluate policies: offline on a dataset, in the loop of a simulated task, or side by side.",
    no_args_is_help=True,
)

SUBCOMMANDS = ("offline", "sim", "compare", "table")

# options shared by the subcommands, declared once
OUTPUT = typer.Option(..., "-o", "--output", help="Evaluation artifact (.zarr); with compare: the table folder.")
OCCLUSION = typer.Option(
    None,
    help="Occlusion windows, seconds from contact onset (repeatable; default offline 2 4 6, sim 0.25 0.5 0.75).",
)
TAU_DYN = typer.Option(None, help="Fixed dynamics threshold instead of the calibration.")
TAU_RULE = typer.Option(
    DEFAULT_TAU_RULE,
    help="How tau_dyn is calibrated: ee-1cm-floor (the seed's ee-1cm, raised to the FDM's 99th-percentile "
    "clean error when that is larger), ee-1cm (the seed's: the latent change of a 1 cm end-effector "
    "deviation) or percentile-object (docs/evaluation.md).",
)
DREAM = typer.Option(
    True, "--dream/--no-dream", help="--no-dream: never switch to Dream mode (the seed's w/o closed-loop ablation)."
)
SEED = typer.Option(0, help="Noise seed of the policy's sampler (offline).")
SPLIT = typer.Option("val", help="Offline: episodes to evaluate on, val or train.")
OCCLUSION_MODE = typer.Option(
    "freeze",
    help="freeze (the object keeps its last pose), remove (the object is lost) or, in the loop, drift (its pose "
    "moves at --drift-speed).",
)
DRIFT_SPEED = typer.Option(SimEvalConfig.drift_m_s, help="Sim: the drift occlusion's speed, m/s.")
ARM_JOINTS = typer.Option(None, help="Offline: leading action features of the arm (default: from names).")
REPORT = typer.Option(None, help="Report folder (default: OUTPUT without .zarr + _report).")
EPISODES = typer.Option(20, help="Sim: rollouts per seed.")
SEEDS = typer.Option([0, 1, 2], "--seeds", help="Sim: evaluation seeds (repeatable).")
SUCCESS = typer.Option("steps", help="Sim: steps (goal held > 25 steps, mj_envs) or end (goal at the last step, DP3).")
OCCLUSION_EPISODES = typer.Option(
    None,
    help="Sim: rollouts per occlusion setting, the first seed's environments (default: --episodes; more go on "
    "to its next environments).",
)
FRAMES = typer.Option(
    2, help="Sim: rollouts kept frame by frame (for pdx viz --rerun) and drawn as strips in the report (0: none)."
)
THREADS = typer.Option(1, help="Sim: torch threads for the policy steps.")
BATCH = typer.Option(
    SimEvalConfig.batch,
    help="Sim: episodes stepped in lockstep, one batched policy call per frame (the results of --batch 1).",
)
DENOISE_STEPS = typer.Option(
    None,
    help="Sim: DDIM steps per planned action chunk (default: the policy's own, policy.inference_steps; docs/sim.md).",
)
DENOISE_SPACING = typer.Option(
    None,
    help="Sim: noise levels the DDIM steps visit: leading (from 100/N - 1 steps below the top) or trailing "
    "(default: the policy's own, policy.inference_spacing).",
)
FORCE = typer.Option(False, "--force", help="Replace existing outputs.")


def offline_config(
    split: str,
    occlusion: list[float] | None,
    occlusion_mode: str,
    tau_dyn: float | None,
    tau_rule: str,
    arm_joints: int | None,
    seed: int,
    dream: bool,
) -> EvalConfig:
    return EvalConfig(
        split=split,
        occlusion_s=list(occlusion or [2.0, 4.0, 6.0]),
        occlusion_mode=occlusion_mode,
        tau_dyn=tau_dyn,
        tau_rule=tau_rule,
        arm_joints=arm_joints,
        seed=seed,
        dream=dream,
    )


def sim_config(task: str, options: dict[str, Any]) -> SimEvalConfig:
    """The closed-loop settings of ``pdx eval sim`` and ``pdx eval compare --task`` from the command's
    parameters by name (``options``: its ``locals()``)."""
    o = options
    return SimEvalConfig(
        task=task,
        episodes=o["episodes"],
        seeds=list(o["seeds"]),
        success=o["success"],
        occlusion_episodes=o["occlusion_episodes"],
        occlusion_mode=o["occlusion_mode"],
        drift_m_s=o["drift_speed"],
        tracker=o["tracker"],
        dream=o["dream"],
        tau_dyn=o["tau_dyn"],
        tau_rule=o["tau_rule"],
        frames=o["frames"],
        threads=o["threads"],
        batch=o["batch"],
        denoise_steps=o["denoise_steps"],
        denoise_spacing=o["denoise_spacing"],
        **({"occlusion_s": list(o["occlusion"])} if o["occlusion"] else {}),
    )


def report_folder(report: Path | None, output: Path) -> Path:
    return report or output.with_name(output.name.removesuffix(".zarr") + "_report")


@app.command("offline", no_args_is_help=True)
@guarded
def offline(
    policy: Path = typer.Argument(..., help="The policy artifact."),
    dataset: Path | None = typer.Argument(None, help="The dataset artifact whose episodes it is evaluated on."),
    output: Path = OUTPUT,
    split: str = SPLIT,
    occlusion: list[float] | None = OCCLUSION,
    occlusion_mode: str = OCCLUSION_MODE,
    tau_dyn: float | None = TAU_DYN,
    tau_rule: str = TAU_RULE,
    arm_joints: int | None = ARM_JOINTS,
    report: Path | None = REPORT,
    seed: int = SEED,
    dream: bool = DREAM,
    force: bool = FORCE,
) -> None:
    """A policy on a dataset's held-out episodes through the dynamics-consistency guided controller.

    Examples:

      pdx eval offline runs/sample/policy.zarr runs/sample/dataset.zarr -o runs/sample/eval.zarr --occlusion 1

      pdx inspect runs/sample/eval.zarr --json
    """
    if dataset is None:
        raise PdxError("pdx eval offline: expected POLICY DATASET (several policies: pdx eval compare)")
    cfg = offline_config(split, occlusion, occlusion_mode, tau_dyn, tau_rule, arm_joints, seed, dream)
    folder = report_folder(report, output)
    outcome = evaluate_offline(policy, dataset, output, cfg, force=force, progress=say, report=folder)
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


@app.command("sim", no_args_is_help=True)
@guarded
@with_group(TrackerModel, "tracker")
def sim(
    policy: Path = typer.Argument(..., help="The policy artifact."),
    task: str = typer.Option(..., "--task", help=f"The simulated task: {', '.join(TASKS)}."),
    output: Path = OUTPUT,
    dataset: Path | None = typer.Option(None, help="The policy's dataset (default: found through its lineage)."),
    episodes: int = EPISODES,
    seeds: list[int] = SEEDS,
    success: str = SUCCESS,
    occlusion: list[float] | None = OCCLUSION,
    occlusion_episodes: int | None = OCCLUSION_EPISODES,
    occlusion_mode: str = OCCLUSION_MODE,
    drift_speed: float = DRIFT_SPEED,
    dream: bool = DREAM,
    tau_dyn: float | None = TAU_DYN,
    tau_rule: str = TAU_RULE,
    frames: int = FRAMES,
    threads: int = THREADS,
    batch: int = BATCH,
    denoise_steps: int | None = DENOISE_STEPS,
    denoise_spacing: str | None = DENOISE_SPACING,
    report: Path | None = REPORT,
    force: bool = FORCE,
    tracker: TrackerModel = TrackerModel(),
) -> None:
    """A policy in the loop of a simulated task: success rates, occlusion with Dream mode on and off.

    Examples:

      pdx eval sim runs/sim/relocate-policy.zarr --task relocate -o runs/sim/relocate-eval.zarr

      pdx eval sim runs/sim/relocate-policy.zarr --task relocate --episodes 5 --seeds 0 -o runs/sim/quick.zarr

      pdx eval sim runs/sim/door-policy.zarr --task door --occlusion 1 --occlusion-mode remove -o runs/sim/lost.zarr

      pdx eval sim runs/sim/door-policy.zarr --task door --exact-poses -o runs/sim/door-exact.zarr
    """
    cfg = sim_config(task, locals())
    folder = report_folder(report, output)
    outcome = evaluate_sim(
        policy, output, cfg, dataset_path=dataset, force=force, progress=say, strips_dir=folder if frames > 0 else None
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


@app.command("compare", no_args_is_help=True)
@guarded
@with_group(TrackerModel, "tracker")
def compare_command(
    policies: list[Path] = typer.Argument(..., help="The policy artifacts (one row per variant)."),
    output: Path = OUTPUT,
    task: str | None = typer.Option(None, "--task", help=f"Compare in the loop of this task ({', '.join(TASKS)})."),
    dataset: Path | None = typer.Option(None, help="Offline: the dataset (default: the policies' own)."),
    split: str = SPLIT,
    occlusion: list[float] | None = OCCLUSION,
    occlusion_mode: str = OCCLUSION_MODE,
    drift_speed: float = DRIFT_SPEED,
    tau_dyn: float | None = TAU_DYN,
    tau_rule: str = TAU_RULE,
    arm_joints: int | None = ARM_JOINTS,
    seed: int = SEED,
    dream: bool = DREAM,
    episodes: int = EPISODES,
    seeds: list[int] = SEEDS,
    success: str = SUCCESS,
    occlusion_episodes: int | None = OCCLUSION_EPISODES,
    frames: int = FRAMES,
    threads: int = THREADS,
    batch: int = BATCH,
    denoise_steps: int | None = DENOISE_STEPS,
    denoise_spacing: str | None = DENOISE_SPACING,
    workers: int = typer.Option(
        1, help="Sim: policies evaluated at once, one process each (--threads torch threads each); same table."
    ),
    force: bool = FORCE,
    tracker: TrackerModel = TrackerModel(),
) -> None:
    """Several policies in one table (table.md, .csv, .png): offline, or with --task in the loop of a task.

    Examples:

      pdx eval compare runs/a/policy.zarr runs/b/policy.zarr -o runs/table --occlusion 1

      pdx eval compare runs/sim/relocate-*.zarr --task relocate --workers 2 -o runs/sim/table
    """
    from pipelines.evaluation.compare import compare, compare_sim  # matplotlib: only the tables draw

    if task is not None:
        cfg = sim_config(task, locals())
        rows, files = compare_sim(list(policies), output, cfg, force=force, progress=say, workers=workers)
    else:
        cfg_offline = offline_config(split, occlusion, occlusion_mode, tau_dyn, tau_rule, arm_joints, seed, dream)
        rows, files = compare(list(policies), dataset, output, cfg_offline, force=force, progress=say)
    say(f"compared {sum(r['artifacts'] for r in rows)} policies in {len(rows)} variants -> {files[0]}")


@app.command("table", no_args_is_help=True)
@guarded
def table_command(
    evaluations: list[Path] = typer.Argument(
        ..., help="Evaluation artifacts of one kind made with the same settings (one row per label)."
    ),
    output: Path = typer.Option(..., "-o", "--output", help="The table folder (table.md, .csv, .png)."),
) -> None:
    """The table of 'pdx eval compare' from evaluations already made: add a training evaluated later to a
    comparison's rows without evaluating the others again.

    Examples:

      pdx eval table runs/sim/table/relocate-*.zarr runs/sim/eval-proxidex-s2.zarr -o runs/sim/table3

      pdx eval table runs/a/eval.zarr runs/b/eval.zarr -o runs/offline-table
    """
    from pipelines.evaluation.compare import table_of_evaluations  # matplotlib: only the tables draw

    rows, files = table_of_evaluations(list(evaluations), output)
    say(f"tabled {sum(r['artifacts'] for r in rows)} evaluations in {len(rows)} variants -> {files[0]}")


def legacy_argv(args: list[str]) -> tuple[list[str], str | None]:
    """Rewrite pdx 0.1's ``eval`` spelling (``eval POLICY DATASET``, ``eval POLICY --sim T``, ``eval --compare
    P... [--sim T]``) to the subcommands. ``args`` are the command line after ``pdx`` (root options such as
    ``--debug`` may come first); returns them rewritten and a note on the new form (None: unchanged)."""
    at = next((k for k, a in enumerate(args) if not a.startswith("-")), None)
    if at is None or args[at] != "eval" or len(args) == at + 1 or args[at + 1] in (*SUBCOMMANDS, "--help", "-h"):
        return args, None
    rest = [a for a in args[at + 1 :] if a != "--compare"]
    is_compare, has_sim = len(rest) < len(args) - at - 1, "--sim" in rest
    if has_sim:
        rest[rest.index("--sim")] = "--task"
    sub = "compare" if is_compare else "sim" if has_sim else "offline"
    old = "pdx eval " + ("--compare " if is_compare else "") + ("... --sim TASK" if has_sim else "...")
    return [
        *args[:at],
        "eval",
        sub,
        *rest,
    ], f"pdx: note: '{old}' is now 'pdx eval {sub} ...' (--sim: --task); the old spelling goes in pdx 0.3"
