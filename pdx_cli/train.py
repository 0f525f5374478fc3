"""``pdx train stage1`` (latent interaction dynamics) and ``pdx train stage2`` (the policy)."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import typer

from pdx_cli.common import guarded, say, steps_bar
from pipelines.learning.config import parse_sets, resolve_config
from pipelines.learning.stage1 import stage1_preset
from pipelines.learning.stage2 import VARIANTS, stage2_preset
from pipelines.learning.tracking import Tracking
from pipelines.learning.train_stage1 import train_stage1
from pipelines.learning.train_stage2 import train_stage2
from pipelines.learning.training import TrainOutcome

app = typer.Typer(help="Train the ProxiDex models.", no_args_is_help=True)

OUTPUT = typer.Option(..., "-o", "--output", help="Output artifact (.zarr).")
CONFIG = typer.Option(None, help="Overrides from a TOML/YAML file (nested or dotted keys).")
SET = typer.Option([], "--set", help="Override one key, e.g. --set optim.lr=3e-4 (repeatable).")
MAX_STEPS = typer.Option(None, help="Stop after this many optimiser steps.")
DEVICE = typer.Option("auto", help="auto, cpu or cuda.")
RESUME = typer.Option(False, "--resume", help="Continue from OUTPUT.ckpt.")
CHECKPOINT_EVERY = typer.Option(5, help="Epochs between checkpoints (OUTPUT.ckpt).")
TENSORBOARD = typer.Option(None, help="Also log the losses for TensorBoard in this folder (pip install tensorboard).")
WANDB = typer.Option(
    None, "--wandb", help="Also log the losses to this Weights & Biases project (pip install 'pdx\\[wandb]')."
)
LOG_EVERY = typer.Option(50, help="Optimiser steps per logged training-loss point (TensorBoard, wandb).")
FORCE = typer.Option(False, "--force", help="Replace an existing output.")


def _sets(items: list[str], epochs: int | None, max_steps: int | None, extra: dict | None = None) -> dict:
    sets = parse_sets(items)
    sets.update(extra or {})
    if epochs is not None:
        sets["optim.epochs"] = epochs
    if max_steps is not None:
        sets["optim.max_steps"] = max_steps
    return sets


def _report(outcome: TrainOutcome, output: Path) -> None:
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and config); use --force to retrain")
        return
    if not outcome.main_process:
        return
    last = outcome.metrics[-1] if outcome.metrics else {}
    say(
        f"trained {len(outcome.metrics)} epochs, {outcome.samples_per_s:,.0f} samples/s; validation: "
        + ", ".join(f"{k[4:]} {v:.4g}" for k, v in last.items() if k.startswith("val_"))
        + f" -> {output}"
    )


@app.command("stage1", no_args_is_help=True)
@guarded
def stage1(
    dataset: Path = typer.Argument(..., help="Dataset artifact (from pdx build-dataset)."),
    output: Path = OUTPUT,
    preset: str = typer.Option("default", help="default (the seed's Table 4) or tiny (tests and demo)."),
    config: Path | None = CONFIG,
    set_: list[str] = SET,
    epochs: int | None = typer.Option(None, help="Total epochs (VAE pre-training included)."),
    max_steps: int | None = MAX_STEPS,
    device: str = DEVICE,
    resume: bool = RESUME,
    checkpoint_every: int = CHECKPOINT_EVERY,
    tensorboard: Path | None = TENSORBOARD,
    wandb: str | None = WANDB,
    log_every: int = LOG_EVERY,
    force: bool = FORCE,
) -> None:
    """Train stage 1 (proximity VAE, observation encoder, FDM, IDM, phase head) on a dataset.

    Examples:

      pdx train stage1 runs/sample/dataset.zarr --preset tiny -o runs/sample/stage1.zarr

      pdx train stage1 dataset.zarr --set fdm.hidden=128 --set optim.batch_size=32 --epochs 50 -o stage1.zarr

      WANDB_MODE=offline pdx train stage1 dataset.zarr --wandb pdx-runs --tensorboard tb --log-every 20 -o stage1.zarr

      torchrun --nproc_per_node 2 -m pdx_cli train stage1 dataset.zarr -o stage1.zarr
    """
    cfg = resolve_config(stage1_preset, preset, config, _sets(set_, epochs, max_steps))
    _report(
        train_stage1(
            dataset,
            output,
            cfg,
            device,
            resume=resume,
            force=force,
            checkpoint_every=checkpoint_every,
            progress=say,
            step_progress=steps_bar,
            tracking=Tracking(tensorboard, wandb, log_every),
        ),
        output,
    )


@app.command("stage2", no_args_is_help=True)
@guarded
def stage2(
    dataset: Path = typer.Argument(..., help="Dataset artifact (from pdx build-dataset)."),
    output: Path = OUTPUT,
    stage1: Path | None = typer.Option(None, "--stage1", help="Stage-1 model artifact (not needed by no-pretrain)."),
    variant: str | None = typer.Option(None, help="Policy variant: " + ", ".join(VARIANTS) + " (default proxidex)."),
    preset: str = typer.Option("default", help="default (the seed's Table 5) or tiny (tests and demo)."),
    config: Path | None = CONFIG,
    set_: list[str] = SET,
    epochs: int | None = typer.Option(None, help="Training epochs."),
    max_steps: int | None = MAX_STEPS,
    device: str = DEVICE,
    resume: bool = RESUME,
    checkpoint_every: int = CHECKPOINT_EVERY,
    tensorboard: Path | None = TENSORBOARD,
    wandb: str | None = WANDB,
    log_every: int = LOG_EVERY,
    force: bool = FORCE,
) -> None:
    """Train the stage-2 proximity diffusion policy (or one of its baselines) on a dataset.

    Examples:

      pdx train stage2 runs/sample/dataset.zarr --stage1 runs/sample/stage1.zarr --preset tiny \
        -o runs/sample/policy.zarr

      pdx train stage2 dataset.zarr --stage1 stage1.zarr --variant no-prox -o no_prox.zarr

      pdx train stage2 dataset.zarr --variant dp3 --preset tiny -o dp3.zarr   # needs sim record --scene-cloud

      torchrun --nproc_per_node 2 -m pdx_cli train stage2 dataset.zarr --stage1 stage1.zarr -o policy.zarr
    """
    extra = {"policy.variant": variant} if variant is not None else None
    cfg = resolve_config(partial(stage2_preset, variant=variant), preset, config, _sets(set_, epochs, max_steps, extra))
    _report(
        train_stage2(
            dataset,
            output,
            cfg,
            stage1,
            device,
            resume=resume,
            force=force,
            checkpoint_every=checkpoint_every,
            progress=say,
            step_progress=steps_bar,
            tracking=Tracking(tensorboard, wandb, log_every),
        ),
        output,
    )
