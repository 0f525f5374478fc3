"""``pdx build-dataset``, ``pdx label`` and ``pdx viz``: the interaction dataset and a look at it."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import frames_bar, guarded, say
from pipelines.dataset.build import relabel, run_build_dataset
from pipelines.dataset.request import BuildRequest
from pipelines.errors import PdxError

_D = BuildRequest(episodes=Path(), objects=(), hand=Path())


def _objects(values: list[str]) -> tuple[tuple[str | None, Path], ...]:
    out = []
    for v in values:
        name, sep, path = v.partition("=")
        out.append((name, Path(path)) if sep and not Path(v).exists() else (None, Path(v)))
    return tuple(out)


def _package_dirs(values: list[str]) -> dict[str, Path]:
    out = {}
    for v in values:
        name, sep, path = v.partition("=")
        if not sep or not name or not path:
            raise PdxError(f"--package-dir '{v}': expected NAME=DIR")
        out[name] = Path(path)
    return out


@guarded
def build_dataset(
    episodes: Path = typer.Argument(..., help="Episodes artifact (from pdx ingest)."),
    object_: list[str] = typer.Option(
        ..., "--object", help="Calibrated-object artifact per tracked object, in the episodes' order or as NAME=PATH."
    ),
    hand: Path = typer.Option(..., "--hand", help="Hand model (URDF)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output dataset artifact (.zarr)."),
    regions: Path | None = typer.Option(
        None,
        help="Regions file (YAML: region -> links); default: derived from the link tree (palm + one region per link).",
    ),
    sigma: float = typer.Option(_D.sigma_m, help="Proximity kernel width sigma, metres."),
    tau: float = typer.Option(_D.tau_palm, help="Phase threshold on the palm proximity."),
    hand_points: int = typer.Option(_D.hand_points, help="Surface samples on the hand."),
    object_points: int = typer.Option(_D.object_points, help="Surface samples per object."),
    geometry: str = typer.Option(_D.geometry, help="Hand link geometry to sample: collision or visual."),
    package_dir: list[str] = typer.Option([], help="NAME=DIR for package://NAME/ mesh paths."),
    hand_root: str | None = typer.Option(
        None, help="Sample only links at or below this link (e.g. the hand of an arm + hand model)."
    ),
    inside_test: bool = typer.Option(
        True,
        help="Clip hand points inside objects to distance 0 (needs "
        "watertight object meshes; --no-inside-test skips it).",
    ),
    seed: int = typer.Option(_D.seed, help="Seed of the surface samples."),
    workers: int = typer.Option(_D.workers, help="Episodes processed in parallel (same output)."),
    zarr_format: int = typer.Option(_D.zarr_format, help="3, or 2 for readers on zarr 2."),
    goal: list[str] = typer.Option(
        [],
        "--goal",
        help="A tracked object that is a goal marker (e.g. a target "
        "pose): its points enter the cloud, not the proximity. Repeatable.",
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Build interaction clouds, region proximity and phase labels for every frame.

    Examples:

      pdx build-dataset runs/sample/episodes.zarr --object runs/sample/object.zarr
      --hand sample_data/hand/hand.urdf -o runs/sample/dataset.zarr

      pdx build-dataset episodes.zarr --object can=can.zarr --object tool=tool.zarr --hand hand.urdf
      --regions regions.yaml --sigma 0.015 --workers 2 -o dataset.zarr
    """
    req = BuildRequest(
        episodes=episodes,
        objects=_objects(object_),
        hand=hand,
        regions=regions,
        sigma_m=sigma,
        tau_palm=tau,
        hand_points=hand_points,
        object_points=object_points,
        geometry=geometry,
        package_dirs=_package_dirs(package_dir),
        hand_root=hand_root,
        inside_test=inside_test,
        seed=seed,
        workers=workers,
        zarr_format=zarr_format,
        goals=tuple(goal),
    )
    outcome = run_build_dataset(req, output, force=force, progress=say, frames_progress=frames_bar)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and parameters); use --force to rebuild")
        return
    say(
        f"{outcome.frames} frames in {outcome.seconds:.1f} s ({outcome.frames / max(outcome.seconds, 1e-9):,.0f} "
        f"frames/s), {len(outcome.regions)} regions -> {output}"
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
    dataset: Path = typer.Argument(..., help="Dataset artifact."),
    episode: int = typer.Option(0, "--episode", help="Episode index."),
    frame: int | None = typer.Option(
        None, "--frame", help="Frame within the episode (default: the frame of highest palm proximity)."
    ),
    out: Path = typer.Option(Path("viz"), "--out", help="Folder for the PNGs and the PLY."),
) -> None:
    """Draw a frame's interaction cloud (hand coloured by proximity) and the episode's proximity over time.

    Example:

      pdx viz runs/sample/dataset.zarr --episode 0 --out runs/sample/viz
    """
    from pipelines.viz import visualise

    for path in visualise(dataset, episode, frame, out):
        say(f"wrote {path}")
