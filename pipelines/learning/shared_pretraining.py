"""Stage 1's VAE pre-training, trained once for the trainings that would repeat it.

A benchmark file trains several stage-1 rows on one dataset that differ only in what the joint stage does
(the w/o FDM and w/o IDM ablations set ``loss.forward`` or ``loss.inverse`` to 0). Their first
``vae.epochs`` epochs are the same computation: the same seeds, modules, data order and VAE losses. The
first such training saves its state at the end of the VAE epochs (every module's weights, the VAE's
optimiser and schedule, the data-order generator and torch's global generator, the epoch metrics) under a
digest of everything that phase depends on; the others load it and go on with their own joint stage, and
end with the weights they would have trained alone (tests/test_stage1.py compares them). A training that
starts while another trains the same phase waits for it (a ``flock`` on the entry) rather than repeat it.

The entries live in ``.pdx-shared/`` beside the outputs, ``stage1-vae-DIGEST.pt`` (a few MB each at the
benchmark presets); deleting the folder only costs the next training its VAE epochs. Not used under
``torchrun`` (each rank draws its own data order) nor when ``optim.max_steps`` ends the run within the VAE
epochs, nor with ``--resume`` (the checkpoint has the state).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from pipelines.artifacts import code_digest, replace_atomic

SHARED_FOLDER = ".pdx-shared"
# keys of a flattened Stage1Config that only the joint stage reads (or only say how long the run goes)
JOINT_ONLY = (
    "loss.forward",
    "loss.inverse",
    "loss.traj",
    "loss.geometry",
    "action_dropout",
    "negative_sampling",
    "negative_margin",
    "negative_margin_steps",
    "target_ema",
    "optim.epochs",
    "optim.max_steps",
)


def vae_phase_key(dataset_digest: str, config: dict[str, Any], vae_epochs: int, steps_per_epoch: int) -> str:
    """The digest of what the VAE epochs compute: the dataset, the code, the config less ``JOINT_ONLY``,
    and the phase's length (its learning-rate schedule spans it)."""
    key = {
        "dataset": dataset_digest,
        "code": code_digest(),
        "config": {k: v for k, v in config.items() if k not in JOINT_ONLY},
        "vae_epochs": vae_epochs,
        "steps_per_epoch": steps_per_epoch,
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]


class SharedVaePhase:
    """One entry of the shared VAE pre-trainings: ``acquire`` gives its saved state, or None and the right
    (and duty) to ``save`` it; ``release`` gives that right back unused."""

    def __init__(self, folder: Path, key: str) -> None:
        self.path = folder / SHARED_FOLDER / f"stage1-vae-{key}.pt"
        self._fd: int | None = None

    def acquire(self, say: Callable[[str], None]) -> dict[str, Any] | None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path.with_suffix(".lock"), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if os.pread(fd, 32, 0).decode(errors="replace").strip() == str(os.getpid()):
                os.close(fd)  # this process holds it (a training of it that failed early): no one to wait for
                return None
            say(f"waiting for another training's VAE pre-training of the same inputs ({self.path.name})")
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        if self.path.is_file():
            state = torch.load(self.path, weights_only=False)
            os.close(fd)
            say(f"VAE pre-training shared with an earlier training ({self.path}): {state['epoch']} epochs skipped")
            return state
        self._fd = fd
        return None

    def save(self, state: dict[str, Any]) -> None:
        """Keep the state at the end of the VAE epochs for the trainings after this one."""
        if self._fd is None:
            return
        replace_atomic(self.path, lambda tmp: torch.save(state, tmp))
        self.release()

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
