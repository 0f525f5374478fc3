"""What every training loop shares: devices, torchrun processes, loaders, normaliser fitting,
checkpoint files, resume checks, NaN stops, metric logs (CSV, TensorBoard, artifact arrays).

Stage 1 (:mod:`pipelines.learning.train_stage1`) and stage 2
(:mod:`pipelines.learning.train_stage2`) are built from these pieces.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.artifacts import recover_leftovers, replace_atomic
from pipelines.errors import PdxError
from pipelines.learning.cloud_features import cloud_geometry, geometry_dim
from pipelines.learning.data import CLOUD_MODES, FrameStore
from pipelines.learning.normalizer import Normalizer, StreamingStats
from pipelines.learning.tracking import Tracker

Progress = Callable[[str], None]
StepProgress = Callable[[int, int, int, int, dict[str, float]], None]
"""``step_progress(epoch, epochs, step_in_epoch, steps_per_epoch, running_losses)``."""


@dataclass
class TrainOutcome:
    path: Path
    up_to_date: bool
    metrics: list[dict[str, float]] = field(default_factory=list)
    samples_per_s: float = 0.0
    main_process: bool = True  # False on the other ranks of a torchrun job


def finish_run(
    out: Path,
    metrics: list[dict[str, float]],
    tracker: Tracker,
    samples_per_s: float,
    d: Distributed,
    save_checkpoint: Callable[[], None],
    write_artifact: Callable[[], None],
) -> TrainOutcome:
    """End of a training run: close the tracker, write the last checkpoint, and on rank 0 the
    artifact and ``OUT.metrics.csv``; all ranks meet before returning. ``samples_per_s``: this rank's."""
    tracker.close()
    save_checkpoint()
    if d.main:
        write_artifact()
        write_metrics_csv(out.parent / f"{out.name}.metrics.csv", metrics)
    barrier(d)
    return TrainOutcome(out, False, metrics, samples_per_s * d.world, d.main)


def pick_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PdxError("--device cuda: no CUDA device is available (use --device auto or cpu)")
    if name not in ("cpu", "cuda"):
        raise PdxError(f"--device must be auto, cpu or cuda, got '{name}'")
    return torch.device(name)


@dataclass(frozen=True)
class Distributed:
    """This process's place in a torchrun job (world 1 without torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> tuple[Distributed, torch.device]:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, NCCL on CUDA, one GPU per
    local rank); returns this process's place and the device it trains on."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed(), device
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    d = Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))
    return d, torch.device("cuda", d.local_rank) if device.type == "cuda" else device


def barrier(d: Distributed) -> None:
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


def wrap_distributed(
    model: torch.nn.Module, data: torch.utils.data.Dataset, d: Distributed, seed: int
) -> tuple[torch.nn.Module, torch.utils.data.Sampler | None]:
    """DistributedDataParallel and a DistributedSampler in a torchrun job; the model itself otherwise."""
    if d.world <= 1:
        return model, None
    from torch.nn.parallel import DistributedDataParallel

    sampler = torch.utils.data.distributed.DistributedSampler(data, d.world, d.rank, shuffle=True, seed=seed)
    return DistributedDataParallel(model, find_unused_parameters=True), sampler


def _whole_batch(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return batch


def loader(
    data: torch.utils.data.Dataset,
    batch: int,
    shuffle: bool,
    generator: torch.Generator,
    sampler: torch.utils.data.Sampler | None = None,
) -> torch.utils.data.DataLoader:
    """Batches of ``data`` in the sampler's order; a dataset with ``__getitems__`` builds each batch itself
    (one read for the batch, nothing to collate)."""
    return torch.utils.data.DataLoader(
        data,
        batch_size=batch,
        shuffle=shuffle and sampler is None,
        generator=generator,
        sampler=sampler,
        drop_last=False,
        num_workers=0,
        collate_fn=_whole_batch if hasattr(data, "__getitems__") else None,
    )


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in batch.items()}


STATE_MIN_HALF_RANGE = 0.05  # rad or m: the state normaliser's smallest half-range (docs/training.md)


def fit_dataset_normalizer(
    store: FrameStore,
    frames: np.ndarray,
    chunk: int = 256,
    point_part: torch.Tensor | None = None,
    shape: bool = False,
) -> Normalizer:
    """Point clouds: the interaction cloud gaussian per coordinate over all points, a scene cloud (when the
    store reads one) limits -> [-1, 1] per coordinate (DP3's); state and action: limits -> [-1, 1] (the
    state's half-ranges at least ``STATE_MIN_HALF_RANGE``);
    with ``point_part`` also the cloud geometry (``cloud_features.cloud_geometry``, its part moments with
    ``shape``): gaussian per feature.
    ``frames``: boolean mask (T,) of the frames to fit on (the valid training frames)."""
    index = np.flatnonzero(frames)
    clouds = {k: mode for k, mode in CLOUD_MODES.items() if k in store.arrays}
    stats = {k: StreamingStats(3) for k in clouds}
    stats["state"] = StreamingStats(store.arrays["state"].shape[1])
    stats["action"] = StreamingStats(store.arrays["action"].shape[1])
    if point_part is not None:
        stats["geometry"] = StreamingStats(geometry_dim(point_part, shape))
    for s in range(0, len(index), chunk):
        f = store.frames(index[s : s + chunk])
        if point_part is not None:
            cloud = torch.from_numpy(f["point_cloud"].astype(np.float32))
            f["geometry"] = cloud_geometry(cloud, point_part, shape).numpy()
        for key, st in stats.items():
            st.update(f[key])
    norm = Normalizer()
    for key, mode in clouds.items():
        norm.fit(key, stats[key], mode)
    norm.fit("state", stats["state"], "limits", min_half=STATE_MIN_HALF_RANGE)
    norm.fit("action", stats["action"], "limits")
    if point_part is not None:
        norm.fit("geometry", stats["geometry"], "gaussian")
    return norm


def run_independent(config: dict[str, Any]) -> dict[str, Any]:
    """The config without the keys that only say how long this run goes (a resumed run may change them)."""
    return {k: v for k, v in config.items() if k != "optim.max_steps"}


def load_checkpoint(ckpt: Path, config: dict[str, Any], expect: dict[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint at ``ckpt`` for ``--resume``, refused when one of its ``expect`` entries (e.g. the
    variant) differs or when it was trained with another config."""
    recover_leftovers(ckpt)  # a run killed while it saved leaves a temporary file beside it
    if not ckpt.is_file():
        raise PdxError(f"--resume: no checkpoint at {ckpt}")
    state = torch.load(ckpt, weights_only=False)
    for key, want in (expect or {}).items():
        if state.get(key) != want:
            raise PdxError(f"--resume: {ckpt} is a checkpoint of {key} '{state.get(key)}', not '{want}'")
    theirs = run_independent(state["config"])
    ours = run_independent(config)
    if theirs != ours:
        differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        shown = ", ".join(f"{k} ({theirs.get(k)!r} there, {ours.get(k)!r} here)" for k in differ[:3])
        raise PdxError(f"--resume: {ckpt} was trained with another config: {shown}; drop --resume or use the same one")
    return state


def check_finite(loss: torch.Tensor, step: int, epoch: int, ckpt: Path) -> None:
    """Stop on a non-finite loss, naming the step and the last good checkpoint."""
    if not torch.isfinite(loss):
        raise PdxError(
            f"loss is {loss.item()} at step {step} (epoch {epoch}); training stopped, the "
            f"last good checkpoint is {ckpt if ckpt.exists() else 'not written yet'}"
        )


def epoch_line(epoch: int, epochs: int, label: str, row: dict[str, float]) -> str:
    return f"epoch {epoch + 1}/{epochs} ({label}): " + ", ".join(
        f"{k} {v:.4g}" for k, v in row.items() if k.startswith(("train_", "val_"))
    )


def write_metrics_csv(path: Path, metrics: list[dict[str, float]]) -> None:
    keys = sorted({k for row in metrics for k in row}, key=lambda k: (k not in ("epoch", "step", "phase"), k))

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(metrics)

    replace_atomic(path, write)


def write_weights_and_metrics(
    w, state_dict: dict[str, Any], metrics: list[dict[str, float]], group: str = "weights"
) -> None:
    """One Zarr array per state-dict tensor (under ``group``) and one per metric (``metrics/KEY``, per epoch)."""
    write_tensors(w, group, state_dict)
    keys = sorted({k for row in metrics for k in row})
    if keys:
        w.arrays("metrics", {k: np.array([row.get(k, np.nan) for row in metrics], dtype=np.float64) for k in keys})


def write_tensors(w, group: str, state_dict: dict[str, Any]) -> None:
    """One Zarr array per tensor of a state dict, under ``group`` (entries that are not tensors skipped)."""
    w.arrays(group, {n: t.detach().cpu().numpy() for n, t in state_dict.items() if isinstance(t, torch.Tensor)})


class RunningMeans:
    """Means of the per-step loss parts over an epoch."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}
        self.count = 0

    def add(self, parts: dict[str, float]) -> None:
        self.count += 1
        for k, v in parts.items():
            self.sums[k] = self.sums.get(k, 0.0) + v

    def means(self) -> dict[str, float]:
        return {k: v / max(1, self.count) for k, v in self.sums.items()}


class TopK:
    """The ``k`` checkpoints with the lowest validation loss, as files ``epoch=E-val_loss=L.ckpt`` in ``folder``
    (pdx's own folder next to the output; a file that drops out of the best k is deleted)."""

    def __init__(self, folder: Path, k: int, kept: list[tuple[float, int, str]] | None = None) -> None:
        self.folder, self.k = folder, k
        self.kept: list[tuple[float, int, str]] = list(kept or [])

    def offer(self, loss: float, epoch: int, state: Callable[[], dict[str, Any]]) -> bool:
        """Save ``state()`` when ``loss`` is among the best k so far; True when it was saved."""
        if self.k <= 0 or not math.isfinite(loss):
            return False
        if len(self.kept) >= self.k and loss >= self.kept[-1][0]:
            return False
        self.folder.mkdir(parents=True, exist_ok=True)
        name = f"epoch={epoch:04d}-val_loss={loss:.6f}.ckpt"
        kept = state()
        replace_atomic(self.folder / name, lambda tmp: torch.save(kept, tmp))
        self.kept = sorted([*self.kept, (loss, epoch, name)])
        while len(self.kept) > self.k:
            _, _, dropped = self.kept.pop()
            (self.folder / dropped).unlink(missing_ok=True)
        return True

    @property
    def best(self) -> tuple[float, int, str] | None:
        return self.kept[0] if self.kept else None
