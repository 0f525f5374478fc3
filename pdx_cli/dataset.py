"""``pdx build-dataset``, ``pdx label`` and ``pdx viz``: the interaction dataset and a look at it."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import frames_bar, guarded, say
from pdx_cli.options import command, output_options
from pipelines.dataset.build import relabel, run_build_dataset
from pipelines.dataset.request import BuildRequest


def _build(request: BuildRequest, output: Path, force: bool) -> None:
    outcome = run_build_dataset(request, output, force=force, progress=say, frames_progress=frames_bar)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and parameters); use --force to rebuild")
        return
    say(
        f"{outcome.frames} frames in {outcome.seconds:.1f} s ({outcome.frames / max(outcome.seconds, 1e-9):,.0f} "
        f"frames/s), {len(outcome.regions)} regions -> {output}"
    )


# the options come from BuildRequest's declared fields (pipelines/step_params.py), then -o and --force
build_dataset = guarded(
    command(
        BuildRequest,
        output_options("Output dataset artifact (.zarr)."),
        _build,
        """Build interaction clouds, region proximity and phase labels for every frame.

    Examples:

      pdx build-dataset runs/sample/episodes.zarr --object runs/sample/object.zarr
      --hand sample_data/hand/hand.urdf -o runs/sample/dataset.zarr

      pdx build-dataset episodes.zarr --object can=can.zarr --object tool=tool.zarr --hand hand.urdf
      --regions regions.yaml --sigma 0.015 --workers 2 -o dataset.zarr
    """,
    )
)


@guarded
def label(
    dataset: Path = typer.Argument(..., help="Dataset artifact."),
    tau: float = typer.Option(..., "--tau", help="New phase threshold on the palm proximity."),
    output: Path = typer.Option(..., "-o", "--output", help="New dataset artifact."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Relabel the phase with a new threshold; writes a new dataset artifact (clouds are copied, not rebuilt).

    Example:

      pdx label runs/sample/dataset.zarr --tau 0.15 -o runs/sample/dataset_tau015.zarr
    """
    outcome = relabel(dataset, tau, output, force)
    if outcome.up_to_date:
        say(f"{output}: up to date; use --force to rebuild")
        return
    say(f"relabelled {outcome.frames} frames with tau {tau} -> {output}")


@guarded
def viz(
    source: Path = typer.Argument(
        ..., help="Dataset artifact (with --rerun/--spawn also an evaluation or a sim-evaluation artifact)."
    ),
    episode: int | None = typer.Option(
        None,
        "--episode",
        help="Episode index (of a sim-evaluation: its kept rollouts). \\[default: 0 for the PNGs; every episode with "
        "--rerun/--spawn]",
    ),
    frame: int | None = typer.Option(
        None, "--frame", help="Frame within the episode (default: the frame of highest palm proximity)."
    ),
    out: Path = typer.Option(Path("viz"), "--out", help="Folder for the PNGs and the PLY."),
    rerun: Path | None = typer.Option(
        None, "--rerun", help="Write the episodes' time lines as a rerun recording (.rrd) instead (pdx[viz])."
    ),
    spawn: bool = typer.Option(False, "--spawn", help="Show the time lines in a live rerun viewer (pdx[viz])."),
) -> None:
    """Draw a frame's interaction cloud (hand coloured by proximity) and the episode's proximity over time;
    with --rerun or --spawn, every frame of the episodes as a rerun time line.

    Examples:

      pdx viz runs/sample/dataset.zarr --episode 0 --out runs/sample/viz

      pdx viz runs/sample/dataset.zarr --rerun runs/sample/dataset.rrd

      pdx viz runs/sample/eval.zarr --rerun runs/sample/eval.rrd

      pdx viz runs/sim/eval.zarr --rerun runs/sim/rollouts.rrd

      pdx viz dataset.zarr --episode 3 --spawn
    """
    if rerun is not None or spawn:
        from pipelines.viz.timeline import record

        outcome = record(source, rerun, None if episode is None else [episode], spawn, progress=say)
        where = f" -> {outcome.path}" if outcome.path is not None else " (live viewer)"
        say(f"{len(outcome.episodes)} episodes, {outcome.frames} frames{where}")
        return
    from pipelines.viz.pictures import visualise

    for path in visualise(source, 0 if episode is None else episode, frame, out):
        say(f"wrote {path}")


@guarded
def merge(
    datasets: list[Path] = typer.Argument(..., help="Dataset artifacts, e.g. the shards of one build (--shard I/N)."),
    output: Path = typer.Option(..., "-o", "--output", help="Merged dataset artifact (.zarr)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Join dataset artifacts built with the same parameters and hand; shards go back in their episodes' order.

    Example:

      pdx build-dataset episodes.zarr --object object.zarr --hand hand.urdf --shard 0/2 -o part0.zarr

      pdx build-dataset episodes.zarr --object object.zarr --hand hand.urdf --shard 1/2 -o part1.zarr

      pdx merge part0.zarr part1.zarr -o dataset.zarr
    """
    from pipelines.dataset.merge import run_merge

    outcome = run_merge(datasets, output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs); use --force to merge again")
        return
    say(f"{outcome.episodes} episodes, {outcome.frames} frames -> {output}")
