"""``pdx export``: a dataset artifact in the layout of another tool (DP3's zarr)."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say
from pdx_cli.options import command, option_parameter, output_options
from pipelines.errors import PdxError
from pipelines.export.dp3 import Dp3ExportRequest, run_export_dp3

FORMATS = ("dp3",)


def _export(request: Dp3ExportRequest, format_: str, output: Path, force: bool) -> None:
    if format_ not in FORMATS:
        raise PdxError(f"--format must be one of {', '.join(FORMATS)}, got '{format_}'")
    outcome = run_export_dp3(request, output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same dataset and options); use --force to export again")
        return
    say(f"{outcome.episodes} episodes, {outcome.frames} frames, {request.points} points per cloud -> {output}")


# the options come from Dp3ExportRequest's declared fields (pipelines/step_params.py), then --format, -o, --force
export = guarded(
    command(
        Dp3ExportRequest,
        [
            option_parameter("format_", str, typer.Option(..., "--format", help=f"Layout: {', '.join(FORMATS)}.")),
            *output_options("Output folder (.zarr)."),
        ],
        _export,
        """Export a dataset for another tool: --format dp3 writes the zarr that DP3's dataset classes load.

    Examples:

      pdx export runs/sample/dataset.zarr --format dp3 -o runs/sample/dp3.zarr

      pdx export dataset.zarr --format dp3 --points 1024 --split train -o dp3_train.zarr
    """,
    )
)
