"""Experiment tracking: a training run's scalars to TensorBoard and to Weights & Biases, both optional.

Two kinds of scalars go out, to every backend the run asked for, with the global optimiser step as x:

- ``train_step/NAME``: the mean of each training loss part over the last ``every`` optimiser steps
  (``--log-every``), so a long epoch still shows its curve;
- ``train/NAME``, ``val/NAME``, ``sched/NAME`` and ``epoch``: the epoch's row, as in ``OUT.metrics.csv``.

Only rank 0 tracks (a DDP run logs once). Neither ``tensorboard`` nor ``wandb`` is a dependency of
pdx: each is imported when asked for, and missing says how to install it in one line.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipelines.errors import PdxError

EPOCH_PREFIXES = ("train_", "val_", "sched_")


@dataclass(frozen=True)
class Tracking:
    """Where a training run's scalars go: a TensorBoard folder, a wandb project, and how often."""

    tensorboard: Path | None = None
    wandb: str | None = None  # project name
    every: int = 50  # optimiser steps per train_step/* point

    def check(self) -> None:
        if self.every < 1:
            raise PdxError(f"--log-every must be 1 or more, got {self.every}")


def _tensorboard_writer(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise PdxError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(folder))


def _wandb_run(project: str, name: str, config: Mapping[str, Any]):
    try:
        import wandb
    except ImportError:
        raise PdxError("--wandb needs the wandb package: pip install 'pdx[wandb]'") from None
    try:
        return wandb.init(project=project, name=name, config=dict(config))
    except Exception as exc:  # wandb raises its own errors (no login, no network) of several types
        raise PdxError(
            f"--wandb {project}: wandb could not start a run ({type(exc).__name__}: {exc}); run 'wandb login', "
            "or set WANDB_MODE=offline to keep the run on disk"
        ) from None


class Tracker:
    """The open backends of one run; ``step`` after every optimiser step, ``epoch`` after every epoch."""

    def __init__(self, tracking: Tracking | None, name: str, config: Mapping[str, Any], main: bool) -> None:
        t = tracking or Tracking()
        t.check()
        self.every = t.every
        self.writer = _tensorboard_writer(t.tensorboard) if t.tensorboard is not None and main else None
        self.run = _wandb_run(t.wandb, name, config) if t.wandb is not None and main else None
        self._sums: dict[str, float] = {}  # since the last train_step point, per loss part
        self._counts: dict[str, int] = {}

    @property
    def active(self) -> bool:
        return self.writer is not None or self.run is not None

    def _log(self, values: Mapping[str, float], step: int) -> None:
        if self.writer is not None:
            for k, v in values.items():
                self.writer.add_scalar(k, v, step)
        if self.run is not None:
            self.run.log(dict(values), step=step)

    def step(self, step: int, parts: Mapping[str, float]) -> None:
        """One optimiser step's loss parts (floats); every ``every`` steps each part's mean over the steps
        that had it goes out (stage 1's VAE epochs have other parts than its joint ones)."""
        if not self.active:
            return
        for k, v in parts.items():
            self._sums[k] = self._sums.get(k, 0.0) + float(v)
            self._counts[k] = self._counts.get(k, 0) + 1
        if step % self.every == 0:
            self._log({f"train_step/{k}": v / self._counts[k] for k, v in self._sums.items()}, step)
            self._sums, self._counts = {}, {}

    def epoch(self, row: Mapping[str, float], step: int) -> None:
        """An epoch's row (``train_*``, ``val_*``, ``sched_*``, ``epoch``) at the global step it ended on."""
        if not self.active:
            return
        values = {k.replace("_", "/", 1): v for k, v in row.items() if k.startswith(EPOCH_PREFIXES)}
        self._log({**values, "epoch": row.get("epoch", 0.0)}, step)
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.run is not None:
            self.run.finish()
            self.run = None
