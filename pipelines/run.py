"""Run the chain of steps described by one pipeline file (TOML).

Input paths in the file are relative to the file's folder; each step's ``output`` is relative
to the run's output folder. Steps run in the chain's order; a step that is up to date is skipped,
a stale one (other inputs, parameters, pdx version or code) is rebuilt and says why.
The format is documented in docs/pipeline.md.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

from pipelines.calibration import CalibrationConfig, Progress
from pipelines.calibration.step import CalibrateRequest, config_from_options, run_calibrate
from pipelines.dataset.build import run_build_dataset
from pipelines.dataset.request import BuildRequest
from pipelines.errors import PdxError, StaleArtifact, input_error
from pipelines.ingest.step import IngestRequest, run_ingest
from pipelines.ingest.sync import SyncConfig
from pipelines.parsing import parse_toml
from pipelines.step_params import file_keys, request_from_table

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
REPEATABLE = ("train-stage1", "train-stage2")  # may be arrays of tables ([[train-stage2]]): one run each
_CALIBRATE_KEYS = {
    "output",
    "mesh",
    "depth",
    "mask",
    "intrinsics",
    "rgb",
    "depth_scale",
    "depth_quantisation",
    "method",
    "trim",
    "cleaning",
    "fit",
    "export_mesh",
    "report",
}


_INGEST_KEYS = {
    "output",
    "recordings",
    "state_topic",
    "action_topic",
    "object_topics",
    "poses",
    "extrinsics",
    "rate",
    "max_pose_gap",
    "max_speed",
    "max_angular_speed",
    "rigid_tol",
    "min_frames",
    "val_fraction",
    "split_seed",
}


@dataclass(frozen=True)
class StepResult:
    """A step's outcome: the artifact it wrote (or found up to date), or for ``viz`` the files it drew."""

    step: str
    path: Path
    up_to_date: bool
    files: tuple[Path, ...] = ()


def _check_keys(table: dict[str, Any], step: str, allowed: set[str], required: tuple[str, ...], file: Path) -> None:
    """One line naming the file and the step for an unknown or a missing key."""
    unknown = set(table) - allowed
    if unknown:
        raise input_error(file, f"[{step}] has unknown keys: {', '.join(sorted(unknown))}")
    for key in required:
        if key not in table:
            raise input_error(file, f"[{step}] lacks '{key}'")


def _paths(value: Any, base: Path, key: str, file: Path) -> tuple[Path, ...]:
    items = value if isinstance(value, list) else [value]
    if not all(isinstance(v, str) for v in items):
        raise input_error(file, f"'{key}' must be a path or a list of paths")
    return tuple(base / v for v in items)


def _calibrate(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    _check_keys(table, "calibrate", _CALIBRATE_KEYS, ("output", "mesh", "depth", "mask", "intrinsics"), file)
    defaults = CalibrationConfig()
    config = config_from_options(
        table.get("method", defaults.method),
        float(table.get("trim", defaults.trim)),
        table.get("cleaning", {}),
        table.get("fit", {}),
    )
    req = CalibrateRequest(
        mesh=_paths(table["mesh"], base, "mesh", file)[0],
        depth=_paths(table["depth"], base, "depth", file),
        mask=_paths(table["mask"], base, "mask", file),
        intrinsics=_paths(table["intrinsics"], base, "intrinsics", file),
        rgb=_paths(table["rgb"], base, "rgb", file) if "rgb" in table else (),
        depth_scale=float(table.get("depth_scale", 0.001)),
        depth_quantisation=str(table.get("depth_quantisation", "nearest")),
        config=config,
    )
    out = out_dir / table["output"]
    export = out_dir / table["export_mesh"] if "export_mesh" in table else None
    report = out_dir / table["report"] if "report" in table else None
    outcome = run_calibrate(req, out, force=force, export_mesh=export, report=report, progress=progress)
    return StepResult("calibrate", out, outcome.up_to_date)


def _ingest(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    _check_keys(table, "ingest", _INGEST_KEYS, ("output", "recordings"), file)
    d = SyncConfig()
    sync = SyncConfig(
        rate_hz=table.get("rate"),
        max_pose_gap_s=float(table.get("max_pose_gap", d.max_pose_gap_s)),
        max_speed_m_s=float(table.get("max_speed", d.max_speed_m_s)),
        max_angular_speed_rad_s=float(table.get("max_angular_speed", d.max_angular_speed_rad_s)),
        rigid_tol=float(table.get("rigid_tol", d.rigid_tol)),
        min_frames=int(table.get("min_frames", d.min_frames)),
    )
    poses = table.get("poses", {})
    req = IngestRequest(
        recordings=_paths(table["recordings"], base, "recordings", file),
        state_topic=str(table.get("state_topic", "/joint_states")),
        action_topic=str(table.get("action_topic", "/joint_commands")),
        object_topics=dict(table.get("object_topics", {"object": "/object_pose"})),
        pose_folders={n: base / p for n, p in poses.items()},
        extrinsics=base / table["extrinsics"] if "extrinsics" in table else None,
        sync=sync,
        val_fraction=float(table.get("val_fraction", 0.2)),
        split_seed=int(table.get("split_seed", 0)),
    )
    out = out_dir / table["output"]
    outcome = run_ingest(req, out, force=force, progress=progress)
    return StepResult("ingest", out, outcome.up_to_date)


def _build_dataset(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """The keys are BuildRequest's declared fields (pipelines/step_params.py), plus ``output`` and
    ``hand_output`` (the hand model as a file an earlier step wrote)."""
    _check_keys(table, "build-dataset", file_keys(BuildRequest) | {"output", "hand_output"}, ("output",), file)
    if ("hand" in table) == ("hand_output" in table):
        raise input_error(
            file,
            "[build-dataset] needs one of 'hand' (a file beside the pipeline file) or "
            "'hand_output' (one an earlier step wrote, e.g. sim-record's assets)",
        )
    given = {"hand": out_dir / table["hand_output"]} if "hand_output" in table else {}
    req = request_from_table(BuildRequest, table, base, out_dir, file, "build-dataset", **given)
    out = out_dir / table["output"]
    outcome = run_build_dataset(req, out, force=force, progress=progress)
    return StepResult("build-dataset", out, outcome.up_to_date)


def _viz(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    from pipelines.viz import visualise

    _check_keys(table, "viz", {"dataset", "episode", "frame", "output"}, ("dataset",), file)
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
    _check_keys(table, step, allowed, ("output", "dataset"), file)
    sets = dict(table.get("set", {}))
    if stage2:
        from pipelines.learning.stage2 import stage2_preset as preset
        from pipelines.learning.train_stage2 import train_stage2 as trainer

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
}


def _eval(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    from pipelines.evaluation.offline import EvalConfig, evaluate_offline

    _check_keys(table, "eval", _EVAL_KEYS, ("output", "policy", "dataset"), file)
    d = EvalConfig()
    cfg = EvalConfig(
        split=str(table.get("split", d.split)),
        occlusion_s=[float(v) for v in table.get("occlusion", d.occlusion_s)],
        occlusion_mode=str(table.get("occlusion_mode", d.occlusion_mode)),
        tau_dyn=float(table["tau_dyn"]) if "tau_dyn" in table else None,
        tau_rule=str(table.get("tau_rule", d.tau_rule)),
        arm_joints=int(table["arm_joints"]) if "arm_joints" in table else None,
        seed=int(table.get("seed", 0)),
    )
    out = out_dir / table["output"]
    report = out_dir / table.get("report", out.name.removesuffix(".zarr") + "_report")
    outcome = evaluate_offline(
        out_dir / table["policy"], out_dir / table["dataset"], out, cfg, force=force, progress=progress, report=report
    )
    return StepResult("eval", out, outcome.up_to_date, (report / "report.md",))


_SIM_RECORD_KEYS = {"output", "task", "episodes", "seed", "val_fraction", "split_seed", "assets", "noise"}


def _sim_record(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """``pdx sim record``: expert demonstrations; the hand and objects go to ``assets`` in the output folder."""
    from pipelines.sim.record import RecordRequest, run_record

    _check_keys(table, "sim-record", _SIM_RECORD_KEYS, ("output", "task"), file)
    d = RecordRequest(task=str(table["task"]))
    req = RecordRequest(
        task=d.task,
        episodes=int(table.get("episodes", d.episodes)),
        seed=int(table.get("seed", d.seed)),
        val_fraction=float(table.get("val_fraction", d.val_fraction)),
        split_seed=int(table.get("split_seed", d.split_seed)),
        noise=float(table.get("noise", d.noise)),
    )
    out = out_dir / table["output"]
    assets = out_dir / table.get("assets", f"{req.task}-assets")
    outcome = run_record(req, out, assets, force=force, progress=progress)
    return StepResult("sim-record", out, outcome.up_to_date)


_COMPARE_SIM_KEYS = {
    "output",
    "policies",
    "task",
    "episodes",
    "seeds",
    "success",
    "occlusion",
    "occlusion_episodes",
    "dream",
    "tau_rule",
    "frames",
    "threads",
}


def _compare_sim(
    table: dict[str, Any], base: Path, out_dir: Path, file: Path, force: bool, progress: Progress | None
) -> StepResult:
    """``pdx eval compare POLICIES --task TASK``: closed loop for each policy, one table (``output`` folder)."""
    from pipelines.evaluation.closed_loop import SimEvalConfig
    from pipelines.evaluation.compare import compare_sim

    _check_keys(table, "compare-sim", _COMPARE_SIM_KEYS, ("output", "policies", "task"), file)
    d = SimEvalConfig(task=str(table["task"]))
    occ_episodes = table.get("occlusion_episodes")
    cfg = SimEvalConfig(
        task=d.task,
        episodes=int(table.get("episodes", d.episodes)),
        seeds=[int(s) for s in table.get("seeds", d.seeds)],
        success=str(table.get("success", d.success)),
        occlusion_s=[float(v) for v in table.get("occlusion", d.occlusion_s)],
        occlusion_episodes=int(occ_episodes) if occ_episodes is not None else None,
        dream=bool(table.get("dream", d.dream)),
        tau_rule=str(table.get("tau_rule", d.tau_rule)),
        frames=int(table.get("frames", d.frames)),
        threads=int(table.get("threads", d.threads)),
    )
    folder = out_dir / table["output"]
    _, files = compare_sim(
        [out_dir / p for p in _paths(table["policies"], Path(), "policies", file)],
        folder,
        cfg,
        force=force,
        progress=progress,
    )
    return StepResult("compare-sim", folder, False, tuple(files))


def run_pipeline(
    file: Path, out_dir: Path, force: bool = False, progress: Progress | None = None
) -> Iterator[StepResult]:
    """Run each step of the pipeline ``file`` in chain order, yielding each step's result."""
    if not file.is_file():
        raise input_error(file, "no such pipeline file")
    spec = parse_toml(file)
    unknown = set(spec) - set(STEP_ORDER)
    if unknown:
        raise input_error(file, f"unknown steps {', '.join(sorted(unknown))} (known: {', '.join(STEP_ORDER)})")
    if not spec:
        raise input_error(file, "no steps")
    out_dir.mkdir(parents=True, exist_ok=True)
    base = file.parent
    say = progress or (lambda _msg: None)
    runners = {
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
    for step in STEP_ORDER:
        if step not in spec:
            continue
        tables = spec[step] if step in REPEATABLE and isinstance(spec[step], list) else [spec[step]]
        for table in tables:
            if not isinstance(table, dict):
                raise PdxError(
                    f"{file}: [{step}] must be a table"
                    + (" or an array of tables ([[{step}]])" if step in REPEATABLE else "")
                )
            try:
                result = runners[step](table, base, out_dir, file, force, progress)
            except StaleArtifact as stale:  # raised before the step did any work
                say(f"[{step}] {stale.path} is stale ({stale.reason}): rebuilding")
                result = runners[step](table, base, out_dir, file, True, progress)
            yield result
