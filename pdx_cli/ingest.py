"""``pdx ingest``: recordings and pose tracks -> a synchronised episodes artifact."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer

from pdx_cli.common import guarded, say, stdout
from pdx_cli.options import command, option_parameter, output_options
from pipelines.errors import PdxError
from pipelines.ingest.mcap_io import list_topics
from pipelines.ingest.step import IngestRequest, run_ingest


def _ingest(request: IngestRequest, output: Path | None, list_topics_: bool, force: bool, config: Path | None) -> None:
    if list_topics_:
        for rec in request.recordings:
            stdout(f"{rec}")
            for t in list_topics(rec):
                stdout(f"  {t.topic:30s} {t.type:34s} {t.count:8d} msgs  {t.rate_hz:8.2f} Hz")
        return
    if output is None:
        raise PdxError("-o/--output: an output path is needed (or use --list-topics)")
    outcome = run_ingest(dataclasses.replace(request, config_file=config), output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and parameters); use --force to rebuild")
        return
    frames = sum(len(e.timestamp) for e in outcome.episodes)
    say(
        f"{len(outcome.episodes)} episode(s), {frames} frames ingested; {outcome.total_episodes} episode(s) in {output}"
    )


# the options come from IngestRequest's declared fields (pipelines/step_params.py), then -o, --list-topics,
# --force and --config (the same keys as the [ingest] table of a pipeline file)
ingest = guarded(
    command(
        IngestRequest,
        [
            *output_options("Output episodes artifact (.zarr).", required=False),
            option_parameter(
                "list_topics_",
                bool,
                typer.Option(False, "--list-topics", help="Only list each recording's topics (type, count, rate)."),
            ),
        ],
        _ingest,
        """Synchronise demonstrations (robot state, actions, object poses) into one episodes artifact.

    Examples:

      pdx ingest sample_data/demos/demo0.mcap --list-topics

      pdx ingest sample_data/demos/demo*.mcap --extrinsics sample_data/camera/extrinsics.json -o episodes.zarr

      pdx ingest sample_data/demos/demo0.mcap --poses object=sample_data/demos/demo0_poses
      --extrinsics sample_data/camera/extrinsics.json -o demo0.zarr
    """,
        config_step="ingest",
    )
)
