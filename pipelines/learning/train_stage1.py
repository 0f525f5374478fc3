"""Training loop of stage 1: VAE pre-training, then the joint stage; checkpoints, resume, artifact.

Runs unchanged under ``torchrun --nproc_per_node N``: the model is wrapped in
DistributedDataParallel (gloo on CPU, NCCL on CUDA), each rank draws its share of the shuffled
windows (DistributedSampler), and rank 0 alone validates and writes checkpoints, metrics and the
artifact. Seeded and deterministic on CPU in one process: one torch generator drives shuffling, noise and the stochastic
parts of the losses, and its state is saved in every checkpoint, so ``--resume`` continues
bit-identically. A checkpoint is written every ``checkpoint_every`` epochs and on Ctrl-C, next
to the output (``OUT.ckpt``); the artifact is written once training ends.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.artifacts import STAGE1_MODEL, ArtifactWriter, artifact_input, open_artifact, plan_output
from pipelines.errors import PdxError
from pipelines.learning.config import flatten, override
from pipelines.learning.data import WindowDataset
from pipelines.learning.normalizer import Normalizer, StreamingStats
from pipelines.learning.stage1 import Stage1Config, Stage1Model, joint_step_loss, vae_step_loss

Progress = Callable[[str], None]


def _run_independent(config: dict[str, Any]) -> dict[str, Any]:
    """The config without the keys that only say how long this run goes (a resumed run may change them)."""
    return {k: v for k, v in config.items() if k != "optim.max_steps"}


def pick_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PdxError("--device cuda: no CUDA device is available (use --device auto or cpu)")
    if name not in ("cpu", "cuda"):
        raise PdxError(f"--device must be auto, cpu or cuda, got '{name}'")
    return torch.device(name)


def fit_stage1_normalizer(data: WindowDataset, chunk: int = 256) -> Normalizer:
    """Point clouds: gaussian per coordinate over all points; state and action: limits; train frames only."""
    frames = np.flatnonzero(data.train_frames())
    stats = {"point_cloud": StreamingStats(3), "state": None, "action": None}
    arrays = data.store.arrays
    stats["state"] = StreamingStats(arrays["state"].shape[1])
    stats["action"] = StreamingStats(arrays["action"].shape[1])
    for s in range(0, len(frames), chunk):
        f = data.store.frames(frames[s:s + chunk])
        for key, st in stats.items():
            st.update(f[key])
    norm = Normalizer()
    norm.fit("point_cloud", stats["point_cloud"], "gaussian")
    norm.fit("state", stats["state"], "limits")
    norm.fit("action", stats["action"], "limits")
    return norm


@dataclass
class TrainOutcome:
    path: Path
    up_to_date: bool
    metrics: list[dict[str, float]] = dataclasses.field(default_factory=list)
    samples_per_s: float = 0.0
    main_process: bool = True  # False on the other ranks of a torchrun job


def _loader(data: WindowDataset, batch: int, shuffle: bool, generator: torch.Generator,
            sampler: torch.utils.data.Sampler | None = None) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(data, batch_size=batch, shuffle=shuffle and sampler is None,
                                       generator=generator, sampler=sampler, drop_last=False, num_workers=0)


@dataclass(frozen=True)
class Distributed:
    """This process's place in a torchrun job (world 1 without torchrun)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Distributed:
    """Join the torchrun process group when WORLD_SIZE > 1 (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Distributed(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _barrier(d: Distributed) -> None:
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device) for k, v in batch.items()}


StepProgress = Callable[[int, int, int, int, dict[str, float]], None]


def train_stage1(dataset: Path, out: Path, cfg: Stage1Config, device_name: str = "auto", resume: bool = False,
                 force: bool = False, checkpoint_every: int = 5, progress: Progress | None = None,
                 step_progress: StepProgress | None = None, tensorboard: Path | None = None) -> TrainOutcome:
    """Train stage 1 on a dataset artifact and write a ``stage1-model`` artifact.

    ``step_progress(epoch, epochs, step_in_epoch, steps_per_epoch, running_losses)`` is called
    after every optimiser step on rank 0 (a progress bar); ``progress`` gets one line per epoch.
    ``tensorboard``: a folder for TensorBoard event files (needs the ``tensorboard`` package)."""
    say = progress or (lambda _m: None)
    art = open_artifact(dataset, None)
    if art.meta.kind != "dataset":
        raise PdxError(f"{dataset}: expected a 'dataset' artifact, found '{art.meta.kind}'")
    params = {"config": flatten(cfg)}
    plan = plan_output(out, STAGE1_MODEL, params, [artifact_input("dataset", art)], force)
    if plan.up_to_date:
        return TrainOutcome(out, True)
    device = pick_device(device_name)
    dist_info = init_distributed(device)
    if device.type == "cuda" and dist_info.world > 1:
        device = torch.device("cuda", dist_info.local_rank)
    H = cfg.fdm.horizon
    train = WindowDataset(dataset, "train", 1 + H, H)
    val = WindowDataset(dataset, "val", 1 + H, H)
    torch.manual_seed(cfg.optim.seed)
    generator = torch.Generator().manual_seed(cfg.optim.seed)
    normalizer = fit_stage1_normalizer(train)
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    state_dim, action_dim = art.array("data/state").shape[1], art.array("data/action").shape[1]
    regions = art.array("data/prox").shape[1]
    model = Stage1Model(cfg, point_part, state_dim, action_dim, regions, normalizer).to(device)
    step_model: torch.nn.Module = model
    sampler = None
    if dist_info.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        step_model = DistributedDataParallel(model, find_unused_parameters=True)
        sampler = torch.utils.data.distributed.DistributedSampler(train, dist_info.world, dist_info.rank,
                                                                  shuffle=True, seed=cfg.optim.seed)
        generator.manual_seed(cfg.optim.seed + dist_info.rank)
    vae_opt = torch.optim.AdamW(model.vae.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    joint_params = [p for n, p in model.named_parameters() if not n.startswith(("vae.", "target_encoder."))]
    joint_opt = torch.optim.AdamW(joint_params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    steps_per_epoch = math.ceil(len(train) / cfg.optim.batch_size)
    vae_epochs = min(cfg.vae.epochs, cfg.optim.epochs)
    joint_epochs = max(1, cfg.optim.epochs - vae_epochs)
    vae_sched = torch.optim.lr_scheduler.CosineAnnealingLR(vae_opt, max(1, vae_epochs * steps_per_epoch))
    joint_sched = torch.optim.lr_scheduler.CosineAnnealingLR(joint_opt, max(1, joint_epochs * steps_per_epoch))
    ckpt = out.parent / f"{out.name}.ckpt"
    epoch, step, metrics = 0, 0, []
    if resume:
        if not ckpt.is_file():
            raise PdxError(f"--resume: no checkpoint at {ckpt}")
        state = torch.load(ckpt, weights_only=False)
        if _run_independent(state["config"]) != _run_independent(flatten(cfg)):
            raise PdxError(f"--resume: {ckpt} was trained with another config; drop --resume or use the same one")
        try:
            model.load_state_dict(state["model"])
        except RuntimeError as exc:
            detail = next((ln.strip() for ln in str(exc).splitlines() if "size mismatch" in ln), str(exc)[:200])
            raise PdxError(f"--resume: {ckpt} does not fit this dataset's dimensions ({detail})") from None
        vae_opt.load_state_dict(state["vae_opt"])
        joint_opt.load_state_dict(state["joint_opt"])
        vae_sched.load_state_dict(state["vae_sched"])
        joint_sched.load_state_dict(state["joint_sched"])
        generator.set_state(state["generator"])
        epoch, step, metrics = state["epoch"], state["step"], state["metrics"]
        say(f"resumed from {ckpt} at epoch {epoch}")

    def save_checkpoint() -> None:
        if not dist_info.main:
            return
        tmp = ckpt.with_name(f".{ckpt.name}.tmp-{uuid.uuid4().hex[:8]}")
        torch.save({"model": model.state_dict(), "vae_opt": vae_opt.state_dict(), "joint_opt": joint_opt.state_dict(),
                    "vae_sched": vae_sched.state_dict(), "joint_sched": joint_sched.state_dict(),
                    "generator": generator.get_state(), "epoch": epoch, "step": step, "metrics": metrics,
                    "config": flatten(cfg)}, tmp)
        os.replace(tmp, ckpt)

    writer = _tensorboard(tensorboard) if tensorboard is not None and dist_info.main else None
    started, seen = time.perf_counter(), 0
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        while epoch < cfg.optim.epochs and not (cfg.optim.max_steps and step >= cfg.optim.max_steps):
            in_vae = epoch < vae_epochs
            model.train()
            model.vae.train(in_vae)
            model.vae.requires_grad_(in_vae)
            sums: dict[str, float] = {}
            count = 0
            if sampler is not None:
                sampler.set_epoch(epoch)
            epoch_steps = math.ceil((len(sampler) if sampler is not None else len(train)) / cfg.optim.batch_size)
            for batch in _loader(train, cfg.optim.batch_size, True, generator, sampler):
                batch = _to(batch, device)
                loss, parts = step_model(batch, in_vae, generator)
                opt, sched = (vae_opt, vae_sched) if in_vae else (joint_opt, joint_sched)
                if not torch.isfinite(loss):
                    raise PdxError(f"loss is {loss.item()} at step {step} (epoch {epoch}); training stopped, the "
                                   f"last good checkpoint is {ckpt if ckpt.exists() else 'not written yet'}")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                if not in_vae:
                    model.update_target()
                step += 1
                seen += len(batch["valid"])
                count += 1
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
                if step_progress is not None and dist_info.main:
                    step_progress(epoch, cfg.optim.epochs, count, epoch_steps, {k: v / count for k, v in sums.items()})
                if cfg.optim.max_steps and step >= cfg.optim.max_steps:
                    break
            row = {"epoch": float(epoch), "step": float(step), "phase": 0.0 if in_vae else 1.0}
            row.update({f"train_{k}": v / max(1, count) for k, v in sums.items()})
            if dist_info.main:
                row.update({f"val_{k}": v for k, v in evaluate(model, val, device, in_vae, generator).items()})
            metrics.append(row)
            if writer is not None:
                for k, v in row.items():
                    if k.startswith(("train_", "val_")):
                        writer.add_scalar(k.replace("_", "/", 1), v, epoch)
                writer.flush()
            if dist_info.main:
                say(f"epoch {epoch + 1}/{cfg.optim.epochs} ({'vae' if in_vae else 'joint'}): "
                    + ", ".join(f"{k} {v:.4g}" for k, v in row.items() if k.startswith(("train_", "val_"))))
            epoch += 1
            if checkpoint_every and epoch % checkpoint_every == 0:
                save_checkpoint()
    except KeyboardInterrupt:
        save_checkpoint()
        raise
    if writer is not None:
        writer.close()
    samples_per_s = seen * dist_info.world / max(1e-9, time.perf_counter() - started)
    save_checkpoint()
    if dist_info.main:
        write_stage1(plan, model, cfg, metrics, state_dim, action_dim, regions, point_part)
        _write_csv(out.parent / f"{out.name}.metrics.csv", metrics)
    _barrier(dist_info)
    return TrainOutcome(out, False, metrics, samples_per_s, dist_info.main)


def _tensorboard(folder: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise PdxError("--tensorboard needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(folder))


@torch.no_grad()
def evaluate(model: Stage1Model, data: WindowDataset, device: torch.device, vae_only: bool,
             generator: torch.Generator) -> dict[str, float]:
    """Mean validation losses (same losses as training; noise from a fixed, separate generator)."""
    model.eval()
    g = torch.Generator().manual_seed(12345)
    sums: dict[str, float] = {}
    n = 0
    for batch in _loader(data, 256, False, g):
        batch = _to(batch, device)
        _, parts = vae_step_loss(model, batch) if vae_only else joint_step_loss(model, batch, g)
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        n += 1
    model.train()
    return {k: v / max(1, n) for k, v in sums.items()}


def _write_csv(path: Path, metrics: list[dict[str, float]]) -> None:
    keys = sorted({k for row in metrics for k in row}, key=lambda k: (k not in ("epoch", "step", "phase"), k))
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(metrics)
    os.replace(tmp, path)


def write_stage1(plan, model: Stage1Model, cfg: Stage1Config, metrics: list[dict[str, float]], state_dim: int,
                 action_dim: int, regions: int, point_part: torch.Tensor) -> None:
    """Weights as one Zarr array per state-dict entry (group ``weights``), config, metrics."""
    with ArtifactWriter(plan) as w:
        for name, tensor in model.state_dict().items():
            if isinstance(tensor, torch.Tensor):
                w.array(f"weights/{name}", tensor.detach().cpu().numpy())
        w.array("meta/point_part", point_part.numpy().astype(np.int32))
        keys = sorted({k for row in metrics for k in row})
        for k in keys:
            w.array(f"metrics/{k}", np.array([row.get(k, np.nan) for row in metrics], dtype=np.float64))
        w.group_attrs("meta", normalizer_modes=model.normalizer.modes)
        last = metrics[-1] if metrics else {}
        w.attrs(config=flatten(cfg), state_dim=state_dim, action_dim=action_dim, regions=regions,
                epochs=len(metrics), **{k: float(v) for k, v in last.items() if k.startswith("val_")})


def load_stage1(path: Path | str, device: str = "cpu") -> Stage1Model:
    """Rebuild a trained stage-1 model from its artifact (kind and version checked); eval mode."""
    art = open_artifact(path, STAGE1_MODEL)
    cfg = override(Stage1Config(), dict(art.attrs["config"]), source=str(path))
    norm = Normalizer()
    norm.set_extra_state(dict(art.root["meta"].attrs["normalizer_modes"]))
    weights = {n[len("weights/"):]: torch.as_tensor(np.asarray(a[...])) for n, a in art.arrays()
               if n.startswith("weights/")}
    for key in norm.modes:
        norm.register_buffer(f"{key}_offset", weights[f"normalizer.{key}_offset"].clone())
        norm.register_buffer(f"{key}_scale", weights[f"normalizer.{key}_scale"].clone())
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    model = Stage1Model(cfg, point_part, int(art.attrs["state_dim"]), int(art.attrs["action_dim"]),
                        int(art.attrs["regions"]), norm)
    state: dict[str, Any] = dict(weights)
    state["normalizer._extra_state"] = norm.modes
    model.load_state_dict(state)
    return model.to(device).eval()
