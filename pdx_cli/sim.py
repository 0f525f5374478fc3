"""``pdx sim``: the MuJoCo closed-loop benchmark (expert demonstrations; policies are run by ``pdx eval sim``)."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say
from pdx_cli.options import command, output_options
from pipelines.sim.expert_policy import PPOConfig, TrainExpertRequest, write_expert
from pipelines.sim.record import RecordRequest, build_dataset_hint, run_record
from pipelines.sim.tasks import task_spec

app = typer.Typer(help="Simulated tasks (MuJoCo Adroit; needs pip install 'pdx[sim]').", no_args_is_help=True)


def _record(request: RecordRequest, output: Path, force: bool) -> None:
    outcome = run_record(request, output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same task and parameters); use --force to record again")
    else:
        say(f"{outcome.kept} episodes recorded ({outcome.kept}/{outcome.tries} expert tries solved) -> {output}")
    spec = task_spec(request.task)
    say("next: " + build_dataset_hint(output, outcome.assets, spec.tau_palm, spec.goals))


# the options come from RecordRequest's declared fields (pipelines/step_params.py), then -o and --force
app.command("record", no_args_is_help=True)(
    guarded(
        command(
            RecordRequest,
            output_options("Output episodes artifact (.zarr)."),
            _record,
            """Record expert demonstrations as an episodes artifact, like pdx ingest does for a real robot.

    Examples:

      pdx sim record relocate -n 30 -o runs/sim/relocate.zarr

      pdx sim record door -n 30 --seed 100 -o runs/sim/door.zarr --assets runs/sim/door-assets

      pdx sim record door -n 30 --noise 0.02 -o runs/sim/door-noisy.zarr

      pdx sim record pen -n 30 --workers 2 -o runs/sim/pen.zarr
    """,
        )
    )
)


def _train_expert(request: TrainExpertRequest, output: Path, force: bool) -> None:
    plan = write_expert(output, request, PPOConfig(), force=force, progress=say)
    if plan.up_to_date:
        say(f"{output}: up to date (same task and parameters); use --force to train again")
    else:
        say(f"expert policy -> {output}")
    recording = output.with_name(f"{request.task}.zarr")
    say(f"next: pdx sim record {request.task} -n 30 --expert-policy {output} -o {recording}")


app.command("train-expert", no_args_is_help=True)(
    guarded(
        command(
            TrainExpertRequest,
            output_options("Output expert-policy artifact (.zarr)."),
            _train_expert,
            """Train a task's expert policy by reinforcement learning (PPO) in the simulator.

    pdx ships Pen's (pdx sim record pen uses it); this trains another one, e.g. with other seeds (docs/sim.md).

    Examples:

      pdx sim train-expert pen -o runs/sim/pen-expert.zarr

      pdx sim train-expert pen --iterations 100 --init runs/sim/pen-expert.zarr --anneal -o runs/sim/pen-settled.zarr
    """,
        )
    )
)
