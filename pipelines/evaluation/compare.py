"""``pdx eval compare``: several policy artifacts evaluated on the same episodes, one seed-style table.

Offline (``compare``) or closed loop in a simulated task (``compare_sim``: success rates).

Each policy is evaluated into ``TABLE_DIR/<name>.zarr`` (reused when up to date); rows group the
artifacts by label — the variant plus the ablations it was trained or evaluated with
(``evaluation_label``) — with mean ± std where several share one (trainings with other seeds); written as
``table.md``, ``table.csv`` and ``table.png`` (bar chart of the chunk action error). In the loop, a label's
spread is the std over its trainings (over the evaluation seeds for a single training; both are kept), and
every row's gap to the first row is marked when it is smaller than the spread of that gap.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipelines.artifacts import EVALUATION, POLICY, SIM_EVALUATION, Artifact, open_artifact, replace_atomic  # noqa: E402
from pipelines.errors import PdxError, input_error  # noqa: E402
from pipelines.evaluation.closed_loop import SimEvalConfig, evaluate_sim  # noqa: E402
from pipelines.evaluation.metrics import finite_mean  # noqa: E402
from pipelines.evaluation.offline import EvalConfig, Progress, evaluate_offline  # noqa: E402
from pipelines.workers import Call, run_calls  # noqa: E402

COLUMNS = (
    "action_mse",
    "action_mse_hold",
    "action_mse_first",
    "action_mse_arm",
    "action_mse_hand",
    "phase_accuracy",
    "idm_latent_mse",
    "fdm_copy_ratio",
    "latent_probe_rms_m",
    "occlusion_deviation_dream",
    "occlusion_deviation_no_dream",
    "controller_hz",
)


def row_values(attrs: dict[str, Any]) -> dict[str, float]:
    """The table's figures of one evaluation (occlusion: mean deviation during the windows)."""
    occ = attrs.get("occlusion") or []

    def occ_mean(dream: bool) -> float:
        v = [r["deviation_during"] for r in occ if r["dream"] == dream and r["deviation_during"] is not None]
        return float(np.mean(v)) if v else float("nan")

    out = {k: float(attrs[k]) if attrs.get(k) is not None else float("nan") for k in COLUMNS[:9]}
    out["occlusion_deviation_dream"] = occ_mean(True)
    out["occlusion_deviation_no_dream"] = occ_mean(False)
    out["controller_hz"] = float(attrs["controller_hz"]) if attrs.get("controller_hz") is not None else float("nan")
    return out


def dataset_of(policies: list[Path]) -> Path:
    """The dataset all ``policies`` were trained on (their lineage must agree)."""
    paths = set()
    for p in policies:
        inputs = open_artifact(p, POLICY).meta.inputs
        paths |= {i.path for i in inputs if i.role == "dataset"}
    if len(paths) != 1:
        raise PdxError(f"--compare: the policies were trained on {len(paths)} datasets; name one with --dataset")
    return Path(paths.pop())


def compare(
    policies: list[Path],
    dataset: Path | None,
    out_dir: Path,
    cfg: EvalConfig,
    force: bool = False,
    progress: Progress | None = None,
) -> tuple[list[dict[str, Any]], list[Path]]:
    """Evaluate every policy and write the table; returns the rows and the files written."""
    if not policies:
        raise PdxError("--compare: name at least one policy artifact")
    dataset = dataset or dataset_of(policies)
    out_dir.mkdir(parents=True, exist_ok=True)
    values, labels = [], []
    names = [p.name.removesuffix(".zarr") for p in policies]
    if len(set(names)) != len(names):
        raise PdxError("--compare: two policy artifacts share a name; their evaluations would overwrite each other")
    for policy, name in zip(policies, names, strict=True):
        if progress:
            progress(f"evaluating {policy}")
        outcome = evaluate_offline(policy, dataset, out_dir / f"{name}.zarr", cfg, force=force, progress=progress)
        values.append(row_values(outcome.headline))
        labels.append(str(outcome.headline["label"]))
    return _offline_table(values, labels, out_dir)


def _offline_table(
    values: list[dict[str, float]], labels: list[str], out_dir: Path
) -> tuple[list[dict[str, Any]], list[Path]]:
    """The offline table of evaluations (``row_values`` and label of each, in row order)."""
    rows = _rows(_by_label(values, labels), COLUMNS)
    files = [
        _write_tables(rows, out_dir, COLUMNS),
        _bar_chart(
            rows,
            out_dir / "table.png",
            "action_mse",
            "action MSE (chunk, robot units²)",
            "policy variants on the same episodes",
        ),
    ]
    return rows, files


def _by_label(values: list[dict[str, float]], labels: list[str]) -> dict[str, list[dict[str, float]]]:
    """The evaluations' figures grouped by label, labels in order of first appearance."""
    out: dict[str, list[dict[str, float]]] = {}
    for label, v in zip(labels, values, strict=True):
        out.setdefault(label, []).append(v)
    return out


def _rows(per_variant: dict[str, list[dict[str, float]]], columns: tuple[str, ...]) -> list[dict[str, Any]]:
    """Mean and std of each column over the artifacts of each label."""
    rows = []
    for variant, values in per_variant.items():
        row: dict[str, Any] = {"variant": variant, "artifacts": len(values)}
        for k in columns:
            v = np.array([x[k] for x in values], np.float64)
            row[k] = finite_mean(v)
            row[f"{k}_std"] = float(np.nanstd(v)) if np.isfinite(v).sum() > 1 else 0.0
        rows.append(row)
    return rows


SIM_COLUMNS = (
    "success",
    "success_other_rule",
    "occlusion_success_dream",
    "occlusion_success_no_dream",
    "dream_fraction",
    "e_dyn_clean_p99",
    "latent_change_1cm",
    "controller_step_ms",
)


def _number(v: Any) -> float:
    return float(v) if v is not None else float("nan")


def sim_row_values(attrs: dict[str, Any]) -> dict[str, float]:
    """The closed-loop table's figures of one sim evaluation (success in %, std over its seeds)."""
    occ = attrs.get("occlusion") or []

    def occ_mean(dream: bool) -> float:
        v = [r["success"] for r in occ if r["dream"] == dream]
        return 100.0 * float(np.mean(v)) if v else float("nan")

    other = next(k for k in attrs if k.startswith("success_mean_"))
    return {
        "success": 100.0 * attrs["success_mean"],
        "success_seed_std": 100.0 * attrs["success_std"],
        "success_other_rule": 100.0 * attrs[other],
        "occlusion_success_dream": occ_mean(True),
        "occlusion_success_no_dream": occ_mean(False),
        "dream_fraction": attrs["dream_fraction"],
        # clean e^dyn's 99th percentile beside the latent change of a 1 cm end-effector shift (docs/evaluation.md)
        "e_dyn_clean_p99": _number(attrs.get("tau_dyn_percentile")),
        "latent_change_1cm": _number(attrs.get("tau_dyn_ee_1cm")),
        "controller_step_ms": attrs["controller_step_ms_median"],
    }


def compare_sim(
    policies: list[Path],
    out_dir: Path,
    cfg: SimEvalConfig,
    force: bool = False,
    progress: Progress | None = None,
    workers: int = 1,
) -> tuple[list[dict[str, Any]], list[Path]]:
    """Closed-loop evaluation of every policy in ``cfg.task`` and one table: success mean ± std over the
    seeds (one policy per label) or over the policies sharing a label; frame strips per policy.

    ``workers`` > 1 evaluates that many policies at once, one process each with ``cfg.threads`` torch
    threads; each evaluation is the same as on its own (its seeds fix it), so the table does not depend
    on ``workers``."""
    if workers < 1:
        raise PdxError(f"--workers must be 1 or more, got {workers}")
    say = progress or (lambda _m: None)
    calls = [
        Call(c.name, evaluate_compared, (c.policy, c.output, cfg, force, c.strips))
        for c in compared_evaluations(policies, out_dir, cfg)
    ]
    out_dir.mkdir(parents=True, exist_ok=True)
    headlines = run_calls(calls, workers, say)
    return _sim_table([sim_row_values(h) for h in headlines], [str(h["label"]) for h in headlines], out_dir, cfg)


@dataclasses.dataclass(frozen=True)
class ComparedEvaluation:
    """One policy's evaluation in a comparison: its name (the policy's file name), the policy, the evaluation
    artifact in the table's folder and its frame strips (None without kept frames)."""

    name: str
    policy: Path
    output: Path
    strips: Path | None


def compared_evaluations(policies: list[Path], out_dir: Path, cfg: SimEvalConfig) -> list[ComparedEvaluation]:
    """The evaluations :func:`compare_sim` makes into ``out_dir``, after checking the policies and ``cfg``: every
    one can be made on its own (``pdx run`` starts each once its policy is trained)."""
    if not policies:
        raise PdxError("--compare: name at least one policy artifact")
    names = [p.name.removesuffix(".zarr") for p in policies]
    if len(set(names)) != len(names):
        raise PdxError("--compare: two policy artifacts share a name; their evaluations would overwrite each other")
    cfg.check()
    return [
        ComparedEvaluation(name, policy, out_dir / f"{name}.zarr", out_dir / f"{name}_frames" if cfg.frames else None)
        for policy, name in zip(policies, names, strict=True)
    ]


def evaluate_compared(
    policy: Path, out: Path, cfg: SimEvalConfig, force: bool, strips: Path | None, progress: Progress
) -> dict:
    """One policy's closed-loop evaluation for a comparison (:func:`compared_evaluations`); its headline."""
    out.parent.mkdir(parents=True, exist_ok=True)
    progress(f"evaluating {policy} in {cfg.task}")
    return evaluate_sim(policy, out, cfg, force=force, progress=progress, strips_dir=strips).headline


def _sim_table(
    values: list[dict[str, float]], labels: list[str], out_dir: Path, cfg: SimEvalConfig
) -> tuple[list[dict[str, Any]], list[Path]]:
    """The closed-loop table of evaluations (``sim_row_values`` and label of each, in row order) made with ``cfg``."""
    per_variant = _by_label(values, labels)
    rows = _rows(per_variant, SIM_COLUMNS)
    for r, vs in zip(rows, per_variant.values(), strict=True):
        # the spread over evaluation seeds, within a training (the mean over the trainings of a label)
        r["success_seed_std"] = float(np.mean([v["success_seed_std"] for v in vs]))
        if r["artifacts"] == 1:  # one training: the only spread there is is over its evaluation seeds
            r["success_std"] = r["success_seed_std"]
    mark_gaps(rows, "success")
    files = [
        _write_tables(rows, out_dir, SIM_COLUMNS, always_std=("success",), gap="success"),
        _bar_chart(
            rows,
            out_dir / "table.png",
            "success",
            f"success (%), {cfg.task}",
            f"closed loop, {cfg.episodes} episodes × {len(cfg.seeds)} seeds",
        ),
    ]
    return rows, files


# The settings that change an evaluation's figures, which evaluations tabled together must share. Left out:
# Dream mode (evaluated without it, a row is labelled "w/o closed-loop"), and in the loop the batch, threads
# and kept frames (the same results whatever they are). Offline evaluations must also share their dataset.
OFFLINE_SHARED = tuple(f.name for f in dataclasses.fields(EvalConfig) if f.name != "dream")
SIM_SHARED = tuple(
    f.name for f in dataclasses.fields(SimEvalConfig) if f.name not in ("dream", "batch", "threads", "frames")
)


def table_of_evaluations(evaluations: list[Path], out_dir: Path) -> tuple[list[dict[str, Any]], list[Path]]:
    """``pdx eval table``: the table of ``pdx eval compare`` from evaluation artifacts already written (by ``pdx
    eval sim``, ``pdx eval offline`` or a comparison's folder), e.g. with a training evaluated later; rows
    grouped by label in the order the artifacts are named. They must be of one kind, made with the same
    settings (``SIM_SHARED``, ``OFFLINE_SHARED``), and evaluate different policies (one training counted twice
    would shrink the spread): else one line naming the artifact. Nothing is written before they are checked."""
    if not evaluations:
        raise PdxError("pdx eval table: name at least one evaluation artifact")
    arts = [open_artifact(p) for p in evaluations]
    first = arts[0]
    for a in arts:
        if a.meta.kind not in (EVALUATION.name, SIM_EVALUATION.name):
            raise input_error(a.path, f"a '{a.meta.kind}' artifact, not an evaluation ('pdx eval sim' or 'offline')")
        if a.meta.kind != first.meta.kind:
            raise input_error(
                a.path, f"a '{a.meta.kind}' artifact, {first.path} a '{first.meta.kind}': a table holds one kind"
            )
    sim = first.meta.kind == SIM_EVALUATION.name
    shared = SIM_SHARED if sim else OFFLINE_SHARED
    ref, policies = _evaluation_settings(first, shared, sim), {}
    for a in arts:
        settings = _evaluation_settings(a, shared, sim)
        differ = next((k for k in ref if settings.get(k) != ref[k]), None)
        if differ == "dataset":
            theirs, ours = (_dataset_input(x).path for x in (a, first))
            raise input_error(
                a.path,
                f"evaluated on the dataset {theirs}, {first.path} on {ours}: a table holds one dataset's evaluations",
            )
        if differ is not None:
            raise input_error(
                a.path,
                f"evaluated with {differ} = {settings.get(differ)!r}, {first.path} with {ref[differ]!r}; "
                "a table compares evaluations made alike",
            )
        policy = next((i for i in a.meta.inputs if i.role == "policy"), None)
        if policy is None:
            raise input_error(a.path, "its metadata names no policy input; the evaluation artifact is damaged")
        twin = policies.get(policy.digest)
        if twin is not None:
            again = "is named twice" if twin.resolve() == a.path.resolve() else f"evaluates the same policy as {twin}"
            raise input_error(a.path, f"{again}: one training would count as two")
        policies[policy.digest] = a.path
    values, labels = [], []
    for a in arts:
        attrs = dict(a.attrs)
        try:
            values.append((sim_row_values if sim else row_values)(attrs))
            labels.append(str(attrs["label"]))
        except (KeyError, StopIteration) as exc:
            raise input_error(a.path, f"its headline figures are incomplete ({exc}); evaluate again") from None
    out_dir.mkdir(parents=True, exist_ok=True)
    if sim:
        return _sim_table(values, labels, out_dir, SimEvalConfig(**{k: ref[k] for k in ("task", "episodes", "seeds")}))
    return _offline_table(values, labels, out_dir)


def _evaluation_settings(art: Artifact, shared: tuple[str, ...], sim: bool) -> dict[str, Any]:
    config = art.meta.params.get("config", {})
    settings = {k: config.get(k) for k in shared}
    if not sim:
        settings["dataset"] = _dataset_input(art).digest
    return settings


def _dataset_input(art: Artifact) -> Any:
    """The evaluation's dataset input (its path and digest)."""
    return next(i for i in art.meta.inputs if i.role == "dataset")


def mark_gaps(rows: list[dict[str, Any]], key: str) -> None:
    """Each row's gap to the first row in ``key`` (``KEY_gap``), the spread of that gap (``KEY_gap_spread``: the
    two rows' spreads ``KEY_std`` added in quadrature, the std of a difference of independent figures) and
    whether the gap is within it (``KEY_gap_within_spread``: then it is no gap)."""
    first = rows[0]
    for r in rows:
        r[f"{key}_gap"] = float(r[key] - first[key])
        r[f"{key}_gap_spread"] = float(np.hypot(r[f"{key}_std"], first[f"{key}_std"]))
        r[f"{key}_gap_within_spread"] = bool(abs(r[f"{key}_gap"]) <= r[f"{key}_gap_spread"])


def _tidy(x: float) -> float:
    """``x`` without float rounding noise, for the table's text: three seeds' 80 % have a std of 1e-14, not 0;
    and -0 is 0."""
    return round(x, 9) + 0.0


def _write_tables(
    rows: list[dict[str, Any]],
    out_dir: Path,
    columns: tuple[str, ...],
    always_std: tuple[str, ...] = (),
    gap: str | None = None,
) -> Path:
    """table.csv (every field of the rows) and table.md (``columns``, mean ± std; with ``gap`` a last column:
    each row's gap to the first in that figure, marked when it is within the spread, :func:`mark_gaps`)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    replace_atomic(out_dir / "table.csv", lambda p: p.write_text(buf.getvalue()))

    def cell(r: dict[str, Any], k: str) -> str:
        std = f" ± {_tidy(r[k + '_std']):.2g}" if r["artifacts"] > 1 or k in always_std else ""
        return f"{_tidy(r[k]):.4g}" + std

    def gap_cell(r: dict[str, Any]) -> str:
        if r is rows[0]:
            return "—"
        text = f"{_tidy(r[gap + '_gap']):+.3g}"
        within = f" (within ±{_tidy(r[gap + '_gap_spread']):.2g}: no gap)" if r[gap + "_gap_within_spread"] else ""
        return text + within

    head = list(columns) + ([f"{gap} gap to {rows[0]['variant']}"] if gap else [])
    lines = ["| variant | n | " + " | ".join(head) + " |", "| --- | --- |" + " --- |" * len(head)]
    lines += [
        f"| {r['variant']} | {r['artifacts']} | "
        + " | ".join([cell(r, k) for k in columns] + ([gap_cell(r)] if gap else []))
        + " |"
        for r in rows
    ]
    return replace_atomic(out_dir / "table.md", lambda p: p.write_text("\n".join(lines) + "\n"))


def _bar_chart(rows: list[dict[str, Any]], path: Path, key: str, ylabel: str, title: str) -> Path:
    def draw(p: Path) -> None:
        fig, ax = plt.subplots(figsize=(1.5 + 1.2 * len(rows), 3.2), layout="constrained")
        x = np.arange(len(rows))
        ax.bar(x, [r[key] for r in rows], yerr=[r[f"{key}_std"] for r in rows], capsize=3)
        ax.set_xticks(x, [r["variant"] for r in rows], rotation=20, fontsize=8)
        ax.set(ylabel=ylabel, title=title)
        fig.savefig(p, dpi=110, format="png")
        plt.close(fig)

    return replace_atomic(path, draw)
