"""``pdx train stage1``: the latent interaction dynamics model."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say, steps_bar
from pipelines.errors import PdxError
from pipelines.learning.config import load_overrides, override, parse_sets
from pipelines.learning.stage1 import preset as stage1_preset
from pipelines.learning.train_stage1 import train_stage1

app = typer.Typer(help="Train the ProxiDex models.", no_args_is_help=True)


@app.command("stage1", no_args_is_help=True)
@guarded
def stage1(
    dataset: Path = typer.Argument(..., help="Dataset artifact (from pdx build-dataset)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output stage1-model artifact (.zarr)."),
    preset: str = typer.Option("default", help="default (the seed's Table 4) or tiny (tests and demo)."),
    config: Path | None = typer.Option(None, help="Overrides from a TOML/YAML file (nested or dotted keys)."),
    set_: list[str] = typer.Option([], "--set", help="Override one key, e.g. --set fdm.hidden=128 (repeatable)."),
    epochs: int | None = typer.Option(None, help="Total epochs (VAE pre-training included)."),
    max_steps: int | None = typer.Option(None, help="Stop after this many optimiser steps."),
    device: str = typer.Option("auto", help="auto, cpu or cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUTPUT.ckpt."),
    checkpoint_every: int = typer.Option(5, help="Epochs between checkpoints (OUTPUT.ckpt)."),
    tensorboard: Path | None = typer.Option(None, help="Also log the epoch losses for TensorBoard in this folder "
                                            "(pip install tensorboard)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Train stage 1 (proximity VAE, observation encoder, FDM, IDM, phase head) on a dataset.

    Examples:

      pdx train stage1 runs/sample/dataset.zarr --preset tiny -o runs/sample/stage1.zarr

      pdx train stage1 dataset.zarr --set fdm.hidden=128 --set optim.batch_size=32 --epochs 50 -o stage1.zarr

      torchrun --nproc_per_node 2 -m pdx_cli train stage1 dataset.zarr -o stage1.zarr
    """
    try:
        cfg = stage1_preset(preset)
    except ValueError as exc:
        raise PdxError(f"--preset: {exc}") from None
    if config is not None:
        cfg = override(cfg, load_overrides(config), source=str(config))
    sets = parse_sets(set_)
    if epochs is not None:
        sets["optim.epochs"] = epochs
    if max_steps is not None:
        sets["optim.max_steps"] = max_steps
    cfg = override(cfg, sets)
    outcome = train_stage1(dataset, output, cfg, device, resume=resume, force=force,
                           checkpoint_every=checkpoint_every, progress=say, step_progress=steps_bar,
                           tensorboard=tensorboard)
    if outcome.up_to_date:
        say(f"{output}: up to date (same dataset and config); use --force to retrain")
        return
    if not outcome.main_process:
        return
    last = outcome.metrics[-1] if outcome.metrics else {}
    say(f"trained {len(outcome.metrics)} epochs, {outcome.samples_per_s:,.0f} samples/s; validation: "
        + ", ".join(f"{k[4:]} {v:.4g}" for k, v in last.items() if k.startswith("val_")) + f" -> {output}")
