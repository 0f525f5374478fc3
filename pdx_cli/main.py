"""The ``pdx`` console script."""

from __future__ import annotations

import importlib
from collections.abc import Iterable

import typer

from pdx_cli.common import DEBUG
from pipelines import __version__

# every command: (module in pdx_cli, its function or sub-app); a command's module is imported only when
# the app is made with it, so that ``pdx build-dataset`` does not pay for importing torch or MuJoCo
COMMANDS: dict[str, tuple[str, str]] = {
    "calibrate": ("calibrate", "calibrate"),
    "ingest": ("ingest", "ingest"),
    "build-dataset": ("dataset", "build_dataset"),
    "merge": ("dataset", "merge"),
    "label": ("dataset", "label"),
    "viz": ("dataset", "viz"),
    "inspect": ("inspection", "inspect"),
    "export": ("export", "export"),
    "train": ("train", "app"),
    "sim": ("sim", "app"),
    "eval": ("evaluate", "app"),
    "stream": ("stream", "stream"),
    "run": ("run", "run"),
}


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pdx {__version__}")
        raise typer.Exit()


def root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks instead of one-line errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    DEBUG["on"] = debug


def make_app(names: Iterable[str] | None = None) -> typer.Typer:
    """The ``pdx`` app with the commands ``names`` (default: all), in COMMANDS' order."""
    chosen = set(COMMANDS if names is None else names)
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
    app.callback()(root)
    for name, (module, attr) in COMMANDS.items():
        if name in chosen:
            target = getattr(importlib.import_module(f"pdx_cli.{module}"), attr)
            if isinstance(target, typer.Typer):
                app.add_typer(target, name=name)
            else:
                app.command(name, no_args_is_help=True)(target)
    return app


def command_of(argv: list[str]) -> str | None:
    """The command ``argv`` (pdx's arguments) names: its first word that is not an option (the root options
    are flags); None when there is none or it is no command."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def __getattr__(name: str) -> typer.Typer:
    """``pdx_cli.main.app``: the app with every command (made on first use: tests, the docs' examples)."""
    if name != "app":
        raise AttributeError(name)
    app = globals()["app"] = make_app()
    return app
