"""Run the chain of steps described by one pipeline file (TOML).

Input paths in the file are relative to the file's folder; each step's ``output`` is relative
to the run's output folder. Steps run in the chain's order; a step that is up to date is skipped,
a stale one (other inputs, parameters, pdx version or code) is rebuilt and says why.
The format is documented in docs/pipeline.md.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipelines.calibration.method import Progress
from pipelines.dataset.build import run_build_dataset
from pipelines.dataset.request import BuildRequest
from pipelines.errors import PdxError, StaleArtifact, input_error
from pipelines.ingest.step import IngestRequest, run_ingest
from pipelines.parsing import parse_toml
from pipelines.step_params import check_keys, file_keys, request_from_table
from pipelines.workers import Call, run_calls

if TYPE_CHECKING:  # the closed loop imports the simulator: only where a step needs it
    from pipelines.evaluation.closed_loop import SimEvalConfig

STEP_ORDER = (
    "calibrate",
    "ingest",
    "sim-record",
    "build-dataset",
    "viz",
    "train-stage1",
    "train-stage2",
    "eval",
    "compare-sim",
)
# the trainings: may be arrays of tables ([[train-stage2]], one training each); with jobs > 1 trained together
REPEATABLE = ("train-stage1", "train-stage2")
SETTINGS = "run"  # the [run] table: settings of the run (jobs), not a step


@dataclass(frozen=True)
class StepResult:
    """A step's outcome: the artifact it wrote (or found up to date), or for ``viz`` the files it drew."""

    step: str
    path: Path
    up_to_date: bool
    files: tuple[Path, ...] = ()


def _paths(value: Any, base: Path, key: str, file: Path) -> tuple[Path, ...]:
    items = value if isinstance(value, list) else [value]
    if not all(isinstance(v, str) for v in items):
        raise input_error(file, f"'{key}' must be a path or a list of paths")
    return tuple(base / v for v in items)


def _data_step(
    step: str,
    cls: type,
    runner: Callable[..., Any],
    table: dict[str, Any],
    base: Path,
    out_dir: Path,
    file: Path,
    force: bool,
    progress: Progress | None,
    **given: Any,
) -> StepResult:
    """A data step: the request from the table (its keys are the request's declared fields plus ``output``),
    then ``runner(request, out, force, progress)``."""
    check_keys(table, step, file_keys(cls) | {"output"}, ("output",), file)
    req = request_from_table(cls, table, base, out_dir, file, step, **given)
    out = out_dir / table["output"]
    outcome = runner(req, out, force=force, progress=progress)
    return StepResult(step, out, outcome.up_to_date)


def _calibrate(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    from pipelines.calibration.step import CalibrateRequest, run_calibrate

    return _data_step("calibrate", CalibrateRequest, run_calibrate, table, base, out_dir, file, force, progress)


def _ingest(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    return _data_step("ingest", IngestRequest, run_ingest, table, base, out_dir, file, force, progress)


def _sim_record(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """``pdx sim record``: expert demonstrations; the hand and objects go to ``assets`` in the output folder."""
    from pipelines.sim.record import RecordRequest, run_record

    return _data_step("sim-record", RecordRequest, run_record, table, base, out_dir, file, force, progress)


def _build_dataset(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """The keys are BuildRequest's declared fields (pipelines/step_params.py), plus ``output`` and
    ``hand_output`` (the hand model as a file an earlier step wrote)."""
    if ("hand" in table) == ("hand_output" in table):
        raise input_error(
            file,
            "[build-dataset] needs one of 'hand' (a file beside the pipeline file) or "
            "'hand_output' (one an earlier step wrote, e.g. sim-record's assets)",
        )
    rest = {k: v for k, v in table.items() if k != "hand_output"}
    given = {"hand": out_dir / table["hand_output"]} if "hand_output" in table else {}
    return _data_step(
        "build-dataset", BuildRequest, run_build_dataset, rest, base, out_dir, file, force, progress, **given
    )


def _viz(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    from pipelines.viz.pictures import visualise

    check_keys(table, "viz", {"dataset", "episode", "frame", "output"}, ("dataset",), file)
    folder = out_dir / table.get("output", "viz")
    files = visualise(out_dir / table["dataset"], int(table.get("episode", 0)), table.get("frame"), folder)
    return StepResult("viz", folder, False, tuple(files))


def _train(
    step: str, table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """``train-stage1`` and ``train-stage2``: the same keys as the CLI (``stage1`` and ``variant`` for stage 2)."""
    from pipelines.learning.config import resolve_config

    stage2 = step == "train-stage2"
    allowed = {"output", "dataset", "preset", "config", "set", "device"} | ({"stage1", "variant"} if stage2 else set())
    check_keys(table, step, allowed, ("output", "dataset"), file)
    sets = dict(table.get("set", {}))
    if stage2:
        from pipelines.learning.stage2 import stage2_preset
        from pipelines.learning.train_stage2 import train_stage2 as trainer

        preset = functools.partial(stage2_preset, variant=table.get("variant"))
        if "variant" in table:
            sets["policy.variant"] = table["variant"]
    else:
        from pipelines.learning.stage1 import stage1_preset as preset
        from pipelines.learning.train_stage1 import train_stage1 as trainer
    cfg = resolve_config(
        preset,
        str(table.get("preset", "default")),
        base / table["config"] if "config" in table else None,
        sets,
        source=f"{file} [{step}.set]",
        preset_source=f"{file} [{step}] preset",
    )
    out = out_dir / table["output"]
    extra = {"stage1_path": out_dir / table["stage1"] if "stage1" in table else None} if stage2 else {}
    outcome = trainer(
        out_dir / table["dataset"],
        out,
        cfg,
        device_name=str(table.get("device", "auto")),
        force=force,
        progress=progress,
        **extra,
    )
    return StepResult(step, out, outcome.up_to_date)


_EVAL_KEYS = {
    "output",
    "policy",
    "dataset",
    "report",
    "split",
    "occlusion",
    "occlusion_mode",
    "tau_dyn",
    "tau_rule",
    "arm_joints",
    "seed",
    "dream",
}


def _eval(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    from pipelines.evaluation.offline import EvalConfig, evaluate_offline

    check_keys(table, "eval", _EVAL_KEYS, ("output", "policy", "dataset"), file)
    d = EvalConfig()
    cfg = EvalConfig(
        split=str(table.get("split", d.split)),
        occlusion_s=[float(v) for v in table.get("occlusion", d.occlusion_s)],
        occlusion_mode=str(table.get("occlusion_mode", d.occlusion_mode)),
        tau_dyn=float(table["tau_dyn"]) if "tau_dyn" in table else None,
        tau_rule=str(table.get("tau_rule", d.tau_rule)),
        arm_joints=int(table["arm_joints"]) if "arm_joints" in table else None,
        seed=int(table.get("seed", 0)),
        dream=bool(table.get("dream", d.dream)),
    )
    out = out_dir / table["output"]
    report = out_dir / table.get("report", out.name.removesuffix(".zarr") + "_report")
    outcome = evaluate_offline(
        out_dir / table["policy"], out_dir / table["dataset"], out, cfg, force=force, progress=progress, report=report
    )
    return StepResult("eval", out, outcome.up_to_date, (report / "report.md",))


_COMPARE_SIM_KEYS = {
    "output",
    "policies",
    "task",
    "episodes",
    "seeds",
    "success",
    "occlusion",
    "occlusion_episodes",
    "occlusion_mode",
    "drift_speed",
    "dream",
    "tau_dyn",
    "tau_rule",
    "frames",
    "threads",
    "batch",
    "denoise_steps",
    "denoise_spacing",
    "workers",
}


def _compare_sim_plan(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path
) -> tuple[list[Path], Path, SimEvalConfig, int]:
    """A ``[compare-sim]`` table's policies, table folder, evaluation settings and workers."""
    from pipelines.evaluation.closed_loop import SimEvalConfig
    from pipelines.sim.tracker import TrackerModel

    check_keys(table, "compare-sim", _COMPARE_SIM_KEYS | file_keys(TrackerModel), ("output", "policies", "task"), file)
    d = SimEvalConfig(task=str(table["task"]))
    occ_episodes = table.get("occlusion_episodes")
    cfg = SimEvalConfig(
        task=d.task,
        episodes=int(table.get("episodes", d.episodes)),
        seeds=[int(s) for s in table.get("seeds", d.seeds)],
        success=str(table.get("success", d.success)),
        occlusion_s=[float(v) for v in table.get("occlusion", d.occlusion_s)],
        occlusion_episodes=int(occ_episodes) if occ_episodes is not None else None,
        occlusion_mode=str(table.get("occlusion_mode", d.occlusion_mode)),
        drift_m_s=float(table.get("drift_speed", d.drift_m_s)),
        tracker=request_from_table(TrackerModel, table, base, out_dir, file, "compare-sim"),
        dream=bool(table.get("dream", d.dream)),
        tau_dyn=float(table["tau_dyn"]) if "tau_dyn" in table else None,
        tau_rule=str(table.get("tau_rule", d.tau_rule)),
        frames=int(table.get("frames", d.frames)),
        threads=int(table.get("threads", d.threads)),
        batch=int(table.get("batch", d.batch)),
        denoise_steps=int(table["denoise_steps"]) if "denoise_steps" in table else None,
        denoise_spacing=str(table["denoise_spacing"]) if "denoise_spacing" in table else None,
    )
    policies = [out_dir / p for p in _paths(table["policies"], Path(), "policies", file)]
    return policies, out_dir / table["output"], cfg, int(table.get("workers", 1))


def _compare_sim(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """``pdx eval compare POLICIES --task TASK``: closed loop for each policy, one table (``output`` folder)."""
    from pipelines.evaluation.compare import compare_sim

    policies, folder, cfg, workers = _compare_sim_plan(table, base, out_dir, file)
    _, files = compare_sim(policies, folder, cfg, force=force, progress=progress, workers=workers)
    return StepResult("compare-sim", folder, False, tuple(files))


def _evaluate_compared(
    policy: Path, out: Path, cfg: SimEvalConfig, force: bool, strips: Path | None, progress: Progress
) -> dict:
    """A ``[compare-sim]`` evaluation run beside the trainings; a stale one (found before any work) is made again,
    saying why, as :func:`_run_step` does."""
    from pipelines.evaluation.compare import evaluate_compared

    try:
        return evaluate_compared(policy, out, cfg, force, strips, progress)
    except StaleArtifact as stale:
        progress(f"[compare-sim] {stale.path} is stale ({stale.reason}): rebuilding")
        return evaluate_compared(policy, out, cfg, True, strips, progress)


RUNNERS: dict[str, Callable[..., StepResult]] = {
    "calibrate": _calibrate,
    "ingest": _ingest,
    "sim-record": _sim_record,
    "build-dataset": _build_dataset,
    "viz": _viz,
    "train-stage1": partial(_train, "train-stage1"),
    "train-stage2": partial(_train, "train-stage2"),
    "eval": _eval,
    "compare-sim": _compare_sim,
}


def _run_step(
    step: str, table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress
) -> StepResult:
    """One table of ``step``; a stale output (found before any work) is rebuilt, saying why."""
    try:
        return RUNNERS[step](table, base, out_dir, file, force, progress)
    except StaleArtifact as stale:
        progress(f"[{step}] {stale.path} is stale ({stale.reason}): rebuilding")
        return RUNNERS[step](table, base, out_dir, file, True, progress)


def _tables(spec: dict[str, Any], step: str, file: Path) -> list[dict[str, Any]]:
    """The tables of ``step`` in a parsed pipeline file (a repeatable step's array, or one table)."""
    tables = spec[step] if step in REPEATABLE and isinstance(spec[step], list) else [spec[step]]
    for table in tables:
        if not isinstance(table, dict):
            array = f" or an array of tables ([[{step}]])" if step in REPEATABLE else ""
            raise PdxError(f"{file}: [{step}] must be a table{array}")
    return tables


def pipeline_jobs(spec: dict[str, Any], file: Path) -> int:
    """``[run] jobs`` of a parsed pipeline file (1 when absent): the trainings run that many at once."""
    table = spec.get(SETTINGS, {})
    if not isinstance(table, dict):
        raise input_error(file, "[run] must be a table")
    check_keys(table, SETTINGS, {"jobs"}, (), file)
    jobs = table.get("jobs", 1)
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        raise input_error(file, f"[run] jobs must be a whole number, 1 or more, got {jobs!r}")
    return jobs


def run_pipeline(
    file: Path, out_dir: Path, force: bool = False, progress: Progress | None = None, jobs: int | None = None
) -> Iterator[StepResult]:
    """Run each step of the pipeline ``file`` in chain order, yielding each step's result.

    ``jobs`` (default: the file's ``[run] jobs``, else 1): the trainings (``[[train-stage1]]`` and
    ``[[train-stage2]]``) run that many at once, each in its own process with an equal share of the cores
    as torch threads and its progress lines prefixed by its output's name, a stage-2 training once the
    stage-1 model it reads is written. Each training is the one it would be on its own."""
    if not file.is_file():
        raise input_error(file, "no such pipeline file")
    spec = parse_toml(file)
    unknown = set(spec) - set(STEP_ORDER) - {SETTINGS}
    if unknown:
        raise input_error(file, f"unknown steps {', '.join(sorted(unknown))} (known: {', '.join(STEP_ORDER)})")
    if not set(spec) - {SETTINGS}:
        raise input_error(file, "no steps")
    file_jobs = pipeline_jobs(spec, file)
    jobs = file_jobs if jobs is None else jobs
    if jobs < 1:
        raise PdxError(f"--jobs must be 1 or more, got {jobs}")
    if jobs > 1 and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise PdxError("pdx run under torchrun trains one table at a time: drop --jobs (or [run] jobs)")
    steps = {step: _tables(spec, step, file) for step in STEP_ORDER if step in spec}
    trainings = [(step, t) for step in REPEATABLE for t in steps.get(step, [])]
    outputs = [str(t.get("output")) for _, t in trainings]
    shared = sorted({o for o in outputs if outputs.count(o) > 1})
    if shared:
        raise input_error(file, f"two training tables write the same output {', '.join(shared)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    base = file.parent
    say = progress or (lambda _msg: None)
    # with jobs > 1 the comparison's evaluations run beside the trainings, each once its policy is trained, so
    # no core waits for the longest training; the compare step then finds them made and writes the table
    at_once = jobs > 1 and len(trainings) > 1
    compared = (
        _compare_sim_plan(steps["compare-sim"][0], base, out_dir, file) if at_once and "compare-sim" in steps else None
    )
    for step, tables in steps.items():
        if at_once and step in REPEATABLE:
            if step == REPEATABLE[0] or REPEATABLE[0] not in steps:  # all the trainings, once
                yield from _train_at_once(trainings, base, out_dir, file, force, say, jobs, compared)
            continue
        made = step == "compare-sim" and compared is not None  # its evaluations were made beside the trainings
        for table in tables:
            yield _run_step(step, table, base, out_dir, file, force and not made, say)


def _train_at_once(
    trainings: list[tuple[str, dict[str, Any]]],
    base: Path,
    out_dir: Path,
    file: Path,
    force: bool,
    say: Progress,
    jobs: int,
    compared: tuple[list[Path], Path, SimEvalConfig, int] | None = None,
) -> list[StepResult]:
    """Every ``[[train-stage1]]`` and ``[[train-stage2]]`` table, ``jobs`` at once, each in its own process with
    an equal share of the cores; a stage-2 training starts once the stage-1 training it reads has ended.
    The trainings that train their own point encoder (dp3, no-pretrain) start first: they are the longest and
    nothing waits for them. With ``compared`` (a ``[compare-sim]`` plan) each of its evaluations runs in the
    same queue, once the training of its policy has ended (one thread each, its own setting)."""
    from pipelines.learning.stage2 import VARIANTS

    outputs = [str(t.get("output", step)) for step, t in trainings]
    names = [o.removesuffix(".zarr") for o in outputs]
    calls = [
        Call(
            name,
            _run_step,
            (step, table, base, out_dir, file, force),
            after=(str(table["stage1"]).removesuffix(".zarr"),) if table.get("stage1") in outputs else (),
        )
        for name, (step, table) in zip(names, trainings, strict=True)
    ]
    # an unknown variant is not first: its training says what is wrong with it
    first = [
        c.name
        for c, (step, table) in zip(calls, trainings, strict=True)
        if step == "train-stage2"
        and getattr(VARIANTS.get(str(table.get("variant", "proxidex"))), "trains_encoder", False)
    ]
    queue = [c for c in calls if c.name in first] + [c for c in calls if c.name not in first]
    if compared is not None:
        from pipelines.evaluation.compare import compared_evaluations

        policies, folder, cfg, _ = compared
        trained = {out_dir / o: n for o, n in zip(outputs, names, strict=True)}
        queue += [
            Call(
                f"eval {c.name}",
                _evaluate_compared,
                (c.policy, c.output, cfg, force, c.strips),
                after=(trained[c.policy],) if c.policy in trained else (),
            )
            for c in compared_evaluations(policies, folder, cfg)
        ]
    results = dict(
        zip(
            [c.name for c in queue],
            run_calls(queue, jobs, say, threads=max(1, (os.cpu_count() or 1) // jobs)),
            strict=True,
        )
    )
    return [results[n] for n in names]
