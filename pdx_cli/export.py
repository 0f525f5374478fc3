"""``pdx export``: a dataset artifact in the layout of another tool (DP3's zarr, LeRobotDataset v3.0)."""

from __future__ import annotations

from pathlib import Path

from pdx_cli.common import guarded, say
from pdx_cli.options import command, output_options
from pipelines.export.request import ExportRequest, run_export


def _export(request: ExportRequest, output: Path, force: bool) -> None:
    outcome = run_export(request, output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same dataset and options); use --force to export again")
        return
    say(f"{outcome.episodes} episodes, {outcome.frames} frames ({request.format}) -> {output}")


# the options come from ExportRequest's declared fields (pipelines/step_params.py), then -o, --force
export = guarded(
    command(
        ExportRequest,
        list(output_options("Output: a .zarr (dp3) or a folder (lerobot).")),
        _export,
        """Export a dataset for another tool: --format dp3 writes the zarr that DP3's dataset classes load,
    --format lerobot a LeRobotDataset v3.0 folder (needs the lerobot extra: pip install 'pdx\\[lerobot]').

    Examples:

      pdx export runs/sample/dataset.zarr --format dp3 -o runs/sample/dp3.zarr

      pdx export dataset.zarr --format dp3 --points 1024 --split train -o dp3_train.zarr

      pdx export runs/sample/dataset.zarr --format lerobot -o runs/sample/lerobot

      pdx export dataset.zarr --format lerobot --task "open the door" --robot-type adroit -o door_lerobot
    """,
    )
)
