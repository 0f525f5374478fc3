"""``pdx sim``: the MuJoCo closed-loop benchmark (expert demonstrations; policies are run by ``pdx eval sim``)."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say
from pipelines.sim.experts import EXPERTS

app = typer.Typer(help="Simulated tasks (MuJoCo Adroit; needs pip install 'pdx[sim]').", no_args_is_help=True)


@app.command("record", no_args_is_help=True)
@guarded
def record(
    task: str = typer.Argument(..., help=f"Task with a scripted expert ({', '.join(sorted(EXPERTS))})."),
    episodes: int = typer.Option(30, "-n", "--episodes", help="Successful expert episodes to record."),
    output: Path = typer.Option(..., "-o", "--output", help="Output episodes artifact (.zarr)."),
    assets: Path | None = typer.Option(
        None, help="Folder for the exported hand model and object artifacts (default: TASK-assets beside the output)."
    ),
    seed: int = typer.Option(0, help="First environment seed; seeds are tried in order."),
    val_fraction: float = typer.Option(0.2, help="Share of episodes held out for validation."),
    noise: float = typer.Option(
        0.0,
        help="DART-style recoveries: std (rad) of smooth noise on the executed arm "
        "targets; the recorded action stays the expert's.",
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Record scripted-expert demonstrations as an episodes artifact, like pdx ingest does for a real robot.

    Examples:

      pdx sim record relocate -n 30 -o runs/sim/relocate.zarr

      pdx sim record door -n 30 --seed 100 -o runs/sim/door.zarr --assets runs/sim/door-assets

      pdx sim record door -n 30 --noise 0.02 -o runs/sim/door-noisy.zarr
    """
    from pipelines.sim.record import RecordRequest, build_dataset_hint, run_record
    from pipelines.sim.tasks import task_spec

    folder = assets if assets is not None else output.parent / f"{task}-assets"
    req = RecordRequest(task=task, episodes=episodes, seed=seed, val_fraction=val_fraction, noise=noise)
    outcome = run_record(req, output, folder, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same task and parameters); use --force to record again")
    else:
        say(f"{outcome.kept} episodes recorded ({outcome.kept}/{outcome.tries} expert tries solved) -> {output}")
    spec = task_spec(task)
    say("next: " + build_dataset_hint(output, outcome.assets, spec.tau_palm, spec.goals))
