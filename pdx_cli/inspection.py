"""``pdx inspect``: show an artifact's kind, parameters, lineage and arrays."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from pdx_cli.common import guarded, stdout
from pipelines.artifacts import open_artifact
from pipelines.errors import PdxError
from pipelines.inspection import describe, render_text


@guarded
def inspect(
    path: Path = typer.Argument(..., help="Artifact folder (.zarr)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON document (for other programs)."),
    verify: bool = typer.Option(
        False, "--verify", help="Recompute the content digest and compare (a mismatch: exit status 2)."
    ),
) -> None:
    """Show an artifact: kind, version, parameters, lineage, every array with statistics.

    Examples:

      pdx inspect runs/sample/object.zarr

      pdx inspect runs/sample/object.zarr --json | python -c 'import json,sys; print(json.load(sys.stdin)["attrs"])'
    """
    art = open_artifact(path)
    desc = describe(art)
    if verify:
        desc["digest_ok"] = art.verify()
    if as_json:
        stdout(json.dumps(desc, indent=2, sort_keys=True))
    else:
        stdout(render_text(desc))
        if verify:
            stdout(f"  digest check: {'ok' if desc['digest_ok'] else 'MISMATCH'}")
    if verify and not desc["digest_ok"]:
        raise PdxError(
            f"{path}: its content does not match the digest it was written with; the artifact was changed or damaged"
        )
