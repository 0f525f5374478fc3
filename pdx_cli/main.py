"""The ``pdx`` console script."""

from __future__ import annotations

import typer

from pdx_cli import calibrate, dataset, evaluate, export, ingest, inspection, run, sim, stream, train
from pdx_cli.common import DEBUG
from pipelines import __version__

app = typer.Typer(
    name="pdx",
    help=(
        "ProxiDex data pipeline: recorded demonstrations -> interaction datasets -> policies.\n\n"
        "Examples:\n\n"
        "  pdx run sample_data/pipeline.toml --out runs/sample\n\n"
        "  pdx calibrate --mesh mesh.obj --depth depth.png --mask mask.png --intrinsics K.json -o object.zarr\n\n"
        "  pdx ingest demo0.mcap demo1.mcap --extrinsics extrinsics.json -o episodes.zarr\n\n"
        "  pdx build-dataset episodes.zarr --object object.zarr --hand hand.urdf -o dataset.zarr\n\n"
        "  pdx train stage1 dataset.zarr --preset tiny -o stage1.zarr\n\n"
        "  pdx train stage2 dataset.zarr --stage1 stage1.zarr --preset tiny -o policy.zarr\n\n"
        "  pdx eval offline policy.zarr dataset.zarr -o eval.zarr\n\n"
        "  pdx sim record relocate -n 30 -o relocate.zarr\n\n"
        "  pdx export dataset.zarr --format dp3 -o dp3.zarr\n"
        "  pdx export dataset.zarr --format lerobot -o lerobot_folder\n\n"
        "  pdx stream --dataset dataset.zarr --source mcap:demo0.mcap --publish tcp://*:5556\n\n"
        "  pdx inspect object.zarr --json"
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pdx {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks instead of one-line errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    DEBUG["on"] = debug


app.command("calibrate", no_args_is_help=True)(calibrate.calibrate)
app.command("ingest", no_args_is_help=True)(ingest.ingest)
app.command("build-dataset", no_args_is_help=True)(dataset.build_dataset)
app.command("merge", no_args_is_help=True)(dataset.merge)
app.command("label", no_args_is_help=True)(dataset.label)
app.command("viz", no_args_is_help=True)(dataset.viz)
app.command("inspect", no_args_is_help=True)(inspection.inspect)
app.command("export", no_args_is_help=True)(export.export)
app.add_typer(train.app, name="train")
app.add_typer(sim.app, name="sim")
app.add_typer(evaluate.app, name="eval")
app.command("stream", no_args_is_help=True)(stream.stream)
app.command("run", no_args_is_help=True)(run.run)
