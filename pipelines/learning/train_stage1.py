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

import math
import time
from pathlib import Path

import numpy as np
import torch

from pipelines.artifacts import (
    STAGE1_MODEL,
    ArtifactWriter,
    artifact_input,
    open_artifact,
    plan_output,
    replace_atomic,
)
from pipelines.errors import PdxError
from pipelines.learning.config import flatten
from pipelines.learning.data import WindowDataset, check_cloud
from pipelines.learning.model_io import dataset_names, load_weights
from pipelines.learning.optim import AdamW, cosine
from pipelines.learning.shared_pretraining import SharedVaePhase, vae_phase_key
from pipelines.learning.stage1 import Stage1Config, Stage1Model, joint_step_loss, vae_step_loss
from pipelines.learning.tracking import Tracker, Tracking
from pipelines.learning.training import (
    Progress,
    StepProgress,
    TrainOutcome,
    check_finite,
    epoch_line,
    finish_run,
    fit_dataset_normalizer,
    init_distributed,
    load_checkpoint,
    loader,
    pick_device,
    to_device,
    wrap_distributed,
    write_weights_and_metrics,
)


def train_stage1(
    dataset: Path,
    out: Path,
    cfg: Stage1Config,
    device_name: str = "auto",
    resume: bool = False,
    force: bool = False,
    checkpoint_every: int = 5,
    progress: Progress | None = None,
    step_progress: StepProgress | None = None,
    tracking: Tracking | None = None,
) -> TrainOutcome:
    """Train stage 1 on a dataset artifact and write a ``stage1-model`` artifact.

    ``step_progress(epoch, epochs, step_in_epoch, steps_per_epoch, running_losses)`` is called
    after every optimiser step on rank 0 (a progress bar); ``progress`` gets one line per epoch.
    ``tracking``: where the scalars go besides ``OUT.metrics.csv`` (:mod:`pipelines.learning.tracking`)."""
    say = progress or (lambda _m: None)
    art = open_artifact(dataset, None)
    if art.meta.kind != "dataset":
        raise PdxError(f"{dataset}: expected a 'dataset' artifact, found '{art.meta.kind}'")
    check_cloud(art, cfg.cloud, f"stage 1 (cloud '{cfg.cloud}')")
    params = {"config": flatten(cfg)}
    plan = plan_output(out, STAGE1_MODEL, params, [artifact_input("dataset", art)], force)
    if plan.up_to_date:
        return TrainOutcome(out, True)
    device = pick_device(device_name)
    dist_info, device = init_distributed(device)
    H = cfg.fdm.horizon
    train = WindowDataset(dataset, "train", 1 + H, H, cloud=cfg.cloud)
    val = WindowDataset(dataset, "val", 1 + H, H, cloud=cfg.cloud)
    torch.manual_seed(cfg.optim.seed)
    generator = torch.Generator().manual_seed(cfg.optim.seed + dist_info.rank)
    normalizer = fit_dataset_normalizer(train.store, train.train_frames())
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    state_dim, action_dim = art.array("data/state").shape[1], art.array("data/action").shape[1]
    regions = art.array("data/prox").shape[1]
    model = Stage1Model(cfg, point_part, state_dim, action_dim, regions, normalizer).to(device)
    step_model, sampler = wrap_distributed(model, train, dist_info, cfg.optim.seed)
    steps_per_epoch = math.ceil(len(train) / cfg.optim.batch_size)
    vae_epochs = min(cfg.vae.epochs, cfg.optim.epochs)
    joint_epochs = max(1, cfg.optim.epochs - vae_epochs)
    lr, wd = cfg.optim.lr, cfg.optim.weight_decay
    vae_opt = AdamW(model.vae.parameters(), lr, wd, schedule=cosine(vae_epochs * steps_per_epoch))
    joint_params = [p for n, p in model.named_parameters() if not n.startswith(("vae.", "target_encoder."))]
    joint_opt = AdamW(joint_params, lr, wd, schedule=cosine(joint_epochs * steps_per_epoch))
    ckpt = out.parent / f"{out.name}.ckpt"
    epoch, step, metrics = 0, 0, []
    if resume:
        state = load_checkpoint(ckpt, flatten(cfg))
        load_weights(model, state["model"], f"--resume: {ckpt}")
        vae_opt.load_state_dict(state["vae_opt"])
        joint_opt.load_state_dict(state["joint_opt"])
        generator.set_state(state["generator"])
        epoch, step, metrics = state["epoch"], state["step"], state["metrics"]
        say(f"resumed from {ckpt} at epoch {epoch}")

    def save_checkpoint() -> None:
        if dist_info.main:
            state = {
                "model": model.state_dict(),
                "vae_opt": vae_opt.state_dict(),
                "joint_opt": joint_opt.state_dict(),
                "generator": generator.get_state(),
                "epoch": epoch,
                "step": step,
                "metrics": metrics,
                "config": flatten(cfg),
            }
            replace_atomic(ckpt, lambda tmp: torch.save(state, tmp))

    tracker = Tracker(tracking, out.name, flatten(cfg), dist_info.main)
    started, seen = time.perf_counter(), 0
    out.parent.mkdir(parents=True, exist_ok=True)
    # the VAE epochs of another training of the same inputs and VAE-phase config, when one kept them
    vae_steps = vae_epochs * steps_per_epoch
    shared = None
    try:
        if not resume and dist_info.world == 1 and not (0 < cfg.optim.max_steps < vae_steps) and vae_epochs > 0:
            key = vae_phase_key(art.meta.digest, flatten(cfg), vae_epochs, steps_per_epoch)
            shared = SharedVaePhase(out.parent, key)
            kept = shared.acquire(say)
            if kept is not None:
                model.load_state_dict(kept["model"])
                vae_opt.load_state_dict(kept["vae_opt"])
                generator.set_state(kept["generator"])
                torch.set_rng_state(kept["torch_rng"])
                epoch, step, metrics = kept["epoch"], kept["step"], list(kept["metrics"])
                shared = None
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
            for batch in loader(train, cfg.optim.batch_size, True, generator, sampler):
                batch = to_device(batch, device)
                loss, parts = step_model(batch, in_vae, generator)
                opt = vae_opt if in_vae else joint_opt
                check_finite(loss, step, epoch, ckpt)
                opt.zero_grad()
                loss.backward()
                opt.step()
                if not in_vae:
                    model.update_target()
                step += 1
                seen += len(batch["valid"])
                count += 1
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
                tracker.step(step, parts)
                if step_progress is not None and dist_info.main:
                    step_progress(epoch, cfg.optim.epochs, count, epoch_steps, {k: v / count for k, v in sums.items()})
                if cfg.optim.max_steps and step >= cfg.optim.max_steps:
                    break
            row = {"epoch": float(epoch), "step": float(step), "phase": 0.0 if in_vae else 1.0}
            row.update({f"train_{k}": v / max(1, count) for k, v in sums.items()})
            if dist_info.main:
                row.update({f"val_{k}": v for k, v in validate(model, val, device, in_vae).items()})
                say(epoch_line(epoch, cfg.optim.epochs, "vae" if in_vae else "joint", row))
            metrics.append(row)
            tracker.epoch(row, step)
            epoch += 1
            if shared is not None and epoch == vae_epochs:
                shared.save(
                    {
                        "model": model.state_dict(),
                        "vae_opt": vae_opt.state_dict(),
                        "generator": generator.get_state(),
                        "torch_rng": torch.get_rng_state(),
                        "epoch": epoch,
                        "step": step,
                        "metrics": metrics,
                    }
                )
            if checkpoint_every and epoch % checkpoint_every == 0:
                save_checkpoint()
    except KeyboardInterrupt:
        save_checkpoint()
        raise
    finally:
        if shared is not None:
            shared.release()
    return finish_run(
        out,
        metrics,
        tracker,
        seen / max(1e-9, time.perf_counter() - started),
        dist_info,
        save_checkpoint,
        lambda: write_stage1(plan, model, cfg, metrics, state_dim, action_dim, regions, point_part, art),
    )


@torch.no_grad()
def validate(model: Stage1Model, data: WindowDataset, device: torch.device, vae_only: bool) -> dict[str, float]:
    """Mean validation losses (same losses as training; noise from a fixed, separate generator)."""
    model.eval()
    g = torch.Generator().manual_seed(12345)
    sums: dict[str, float] = {}
    n = 0
    for batch in loader(data, 256, False, g):
        batch = to_device(batch, device)
        _, parts = vae_step_loss(model, batch) if vae_only else joint_step_loss(model, batch, g)
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v
        n += 1
    model.train()
    return {k: v / max(1, n) for k, v in sums.items()}


def write_stage1(
    plan,
    model: Stage1Model,
    cfg: Stage1Config,
    metrics: list[dict[str, float]],
    state_dim: int,
    action_dim: int,
    regions: int,
    point_part: torch.Tensor,
    dataset,
) -> None:
    """Weights as one Zarr array per state-dict entry (group ``weights``), config, metrics."""
    with ArtifactWriter(plan) as w:
        write_weights_and_metrics(w, model.state_dict(), metrics)
        w.array("meta/point_part", point_part.numpy().astype(np.int32))
        w.group_attrs("meta", normalizer_modes=model.normalizer.modes, **dataset_names(dataset))
        last = metrics[-1] if metrics else {}
        w.attrs(
            config=flatten(cfg),
            state_dim=state_dim,
            action_dim=action_dim,
            regions=regions,
            epochs=len(metrics),
            **{k: float(v) for k, v in last.items() if k.startswith("val_")},
        )
