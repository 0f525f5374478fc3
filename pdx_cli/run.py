"""``pdx run``: the whole chain from one pipeline file."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say, stdout
from pipelines.artifacts import open_artifact
from pipelines.inspection import describe, render_text
from pipelines.run import run_pipeline


@guarded
def run(
    pipeline: Path = typer.Argument(..., help="Pipeline file (TOML); its paths are relative to its folder."),
    out: Path = typer.Option(Path("runs/pipeline"), "--out", help="Folder for the artifacts."),
    force: bool = typer.Option(False, "--force", help="Rebuild every step, replacing existing artifacts."),
    jobs: int | None = typer.Option(
        None,
        "--jobs",
        help="Trainings of one step run this many at once, each on its share of the cores "
        "(default: the file's \\[run] jobs, else 1).",
    ),
) -> None:
    """Run every step of a pipeline file in order, then inspect what it produced.

    A step whose inputs, parameters and code are unchanged is reported up to date and skipped; a
    stale one (other inputs, parameters, pdx version or code) is rebuilt, and the reason printed.

    Examples:

      pdx run sample_data/pipeline.toml --out runs/sample

      pdx run sample_data/pipeline.toml --out runs/sample --force

      pdx run benchmarks/sim/relocate.toml --out runs/bench-relocate

      pdx run benchmarks/sim/door.toml --out runs/bench-door --jobs 1
    """
    report = None
    for result in run_pipeline(pipeline, out, force=force, progress=say, jobs=jobs):
        if result.step in ("viz", "compare-sim"):
            say(f"[{result.step}] wrote " + ", ".join(str(f) for f in result.files))
            continue
        say(f"[{result.step}] {'up to date' if result.up_to_date else 'written'}: {result.path}")
        stdout(render_text(describe(open_artifact(result.path))))
        if result.step == "eval":
            report = result.files[0]
    if report is not None:
        say(f"evaluation report: {report}")
