"""Training loop of stage 2 (the policy): EMA, top-k checkpoints, gate schedules, resume, artifact.

Pre-trained variants train on windows of the frozen stage-1 latents (:mod:`pipelines.learning.latents`);
the ``no-pretrain`` variant reads the T_o clouds of each window and trains its encoder too. Under
``torchrun`` the model is wrapped in DistributedDataParallel and rank 0 validates and writes, as
in stage 1. Validation uses the EMA weights: ``val_loss`` is the denoising loss (fixed noise) and
``val_action_mse`` the mean squared error, in normalised units ([-1, 1] per joint), of the T_a
executed actions DDIM samples against the expert's, every ``optim.sample_every`` epochs and at the
last (ten DDIM passes over 256 windows cost more than a training epoch on a small dataset). Validation runs
every ``optim.val_every`` epochs and at the last: it changes no weight (its noise and data order are its own),
so a policy that encodes every validation cloud each epoch (dp3) may validate less often and train the same.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.artifacts import (
    DATASET,
    POLICY,
    STAGE1_MODEL,
    Artifact,
    ArtifactWriter,
    artifact_input,
    open_artifact,
    plan_output,
    replace_atomic,
)
from pipelines.errors import PdxError
from pipelines.learning.config import flatten
from pipelines.learning.data import (
    KEYS,
    FrameStore,
    as_float32,
    check_cloud,
    frame_keys,
    split_episodes,
    split_frames,
)
from pipelines.learning.ema import EMA
from pipelines.learning.latents import frame_latents, rollout_proximity
from pipelines.learning.model_io import check_stage1_fits, dataset_names, load_stage1, load_weights
from pipelines.learning.optim import AdamW, warmup_cosine
from pipelines.learning.sampler import make_windows
from pipelines.learning.stage2 import Stage2Config, Stage2Policy, variant
from pipelines.learning.tracking import Tracker, Tracking
from pipelines.learning.training import (
    Progress,
    RunningMeans,
    StepProgress,
    TopK,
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
    write_tensors,
    write_weights_and_metrics,
)


class PolicyWindows(torch.utils.data.Dataset):
    """Windows of T frames of one split, T_o - 1 frames padded before an episode and T_a - 1 after
    (diffusion_policy's convention). Items: ``frames`` (T,) global frame indices and ``action`` (T, A);
    with ``cloud`` (a dataset array: ``point_cloud`` or ``scene_cloud``) also that cloud (T_o, N, 3) and
    ``state`` (T_o, S) of the observation frames."""

    def __init__(
        self,
        art: Artifact,
        split: str,
        horizon: int,
        obs_horizon: int,
        action_horizon: int,
        cloud: str | None,
        fraction: float = 1.0,
        seed: int = 0,
    ) -> None:
        episodes = split_episodes(art, split)
        if not 0 < fraction <= 1:
            raise PdxError(f"optim.episode_fraction must lie in (0, 1], got {fraction}")
        if fraction < 1:  # the first ceil(f n) episodes of a seeded shuffle: nested as f grows
            keep = np.random.default_rng(seed).permutation(len(episodes))[: math.ceil(fraction * len(episodes))]
            episodes = np.sort(episodes[keep])
        self.episodes = episodes
        self.windows = make_windows(
            art.array("meta/episode_ends")[...], horizon, obs_horizon - 1, action_horizon - 1, episodes
        )
        self.actions = np.asarray(art.array("data/action")[...], dtype=np.float32)  # (T, A): small
        self.obs_horizon, self.cloud = obs_horizon, cloud
        keys = KEYS if cloud == "point_cloud" else (cloud, "state", "action", "valid")
        self.store = FrameStore(art, keys=keys) if cloud is not None else None
        self.artifact = art

    def __len__(self) -> int:
        return len(self.windows)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """Windows ``indices`` as one batch (B, T, ...): one read of the frame store for all of them."""
        frames = self.windows.frames[np.asarray(indices, dtype=np.int64)]
        batch = {"frames": torch.from_numpy(frames), "action": torch.from_numpy(self.actions[frames])}
        if self.store is not None:
            f = self.store.frames(frames[:, : self.obs_horizon])
            batch[self.cloud] = as_float32(f[self.cloud])
            batch["state"] = as_float32(f["state"])
        return batch

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}


def window_conditions(
    policy: Stage2Policy, batch: dict[str, torch.Tensor], latents: dict[str, torch.Tensor] | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
    """z^obs (B, T_o, D), z^prox (B, T_o, P) (None without proximity), the raw states (B, T_o, S) and the
    raw cloud geometry (B, T_o, G) (None unless ``policy.geometry_condition``) of a batch of windows."""
    obs = batch["frames"][:, : policy.cfg.policy.obs_horizon]
    if latents is None:
        cloud = batch[policy.cloud]
        return policy.encode(cloud, batch["state"]), None, batch["state"], policy.observation_geometry(cloud)
    source = "z_idm" if policy.cfg.policy.proximity_source == "idm" else "z_prox"
    z_prox = latents[source][obs] if policy.variant.proximity else None
    if z_prox is not None and policy.future_steps:
        z_prox = torch.cat([z_prox, latents["z_future"][obs[:, -1]]], dim=1)
    geometry = latents["geometry"][obs] if policy.cfg.policy.geometry_condition else None
    return latents["z_obs"][obs], z_prox, latents["state"][obs], geometry


class _Step(torch.nn.Module):
    """The training loss as a module's forward, so DistributedDataParallel can wrap it."""

    def __init__(self, policy: Stage2Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(
        self, batch: dict[str, torch.Tensor], latents: dict[str, torch.Tensor] | None, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        z_obs, z_prox, state, geometry = window_conditions(self.policy, batch, latents)
        return self.policy.loss(z_obs, z_prox, batch["action"], generator, state, geometry)


def train_stage2(
    dataset: Path,
    out: Path,
    cfg: Stage2Config,
    stage1_path: Path | None = None,
    device_name: str = "auto",
    resume: bool = False,
    force: bool = False,
    checkpoint_every: int = 5,
    progress: Progress | None = None,
    step_progress: StepProgress | None = None,
    tracking: Tracking | None = None,
) -> TrainOutcome:
    """Train the stage-2 policy of ``cfg.policy.variant`` on a dataset and write a ``policy`` artifact;
    ``tracking``: where the scalars go besides ``OUT.metrics.csv`` (:mod:`pipelines.learning.tracking`)."""
    say = progress or (lambda _m: None)
    var = variant(cfg.policy.variant)
    for name in ("sample_every", "val_every"):
        if getattr(cfg.optim, name) < 1:
            raise PdxError(f"optim.{name} must be 1 or more, got {getattr(cfg.optim, name)}")
    if not var.point_encoder:  # lowdim: its only conditions
        cfg = dataclasses.replace(
            cfg, policy=dataclasses.replace(cfg.policy, state_condition=True, geometry_condition=True)
        )
    art = open_artifact(dataset, DATASET)
    inputs = [artifact_input("dataset", art)]
    s1_art = None
    if var.pretrained:
        if stage1_path is None:
            raise PdxError(
                f"variant '{cfg.policy.variant}' needs a stage-1 model: --stage1 S1.zarr (or --variant no-pretrain)"
            )
        s1_art = open_artifact(stage1_path, STAGE1_MODEL)
        check_stage1_fits(s1_art, art)
        inputs.append(artifact_input("stage1", s1_art))
    plan = plan_output(out, POLICY, {"config": flatten(cfg)}, inputs, force)
    if plan.up_to_date:
        return TrainOutcome(out, True)
    ckpt = out.parent / f"{out.name}.ckpt"
    state = load_checkpoint(ckpt, flatten(cfg), {"variant": cfg.policy.variant}) if resume else None
    device = pick_device(device_name)
    dist_info, device = init_distributed(device)
    p = cfg.policy
    # the cloud the policy observes: its stage 1's encoder's, else its variant's own encoder's
    observed = str(dict(s1_art.attrs["config"]).get("cloud", "point_cloud")) if s1_art is not None else var.cloud
    check_cloud(art, observed, f"variant '{p.variant}'" if s1_art is None else f"stage 1 {s1_art.path}")
    cloud = var.cloud if not var.pretrained else None
    train = PolicyWindows(
        art,
        "train",
        p.horizon,
        p.obs_horizon,
        p.action_horizon,
        cloud,
        cfg.optim.episode_fraction,
        cfg.optim.seed,
    )
    val = PolicyWindows(art, "val", p.horizon, p.obs_horizon, p.action_horizon, cloud)
    torch.manual_seed(cfg.optim.seed)
    generator = torch.Generator().manual_seed(cfg.optim.seed + dist_info.rank)
    store = train.store or FrameStore(art, keys=frame_keys(observed))
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    geometry_part = None if observed != "point_cloud" else point_part  # a scene cloud has no parts
    normalizer = fit_dataset_normalizer(
        store, split_frames(art, train.windows), point_part=geometry_part, shape=p.geometry_shape
    )
    state_dim, action_dim = art.array("data/state").shape[1], art.array("data/action").shape[1]
    # after the seed: building the stage-1 modules draws from torch's generator before the policy's own init
    stage1 = load_stage1(stage1_path, str(device)) if s1_art is not None else None
    policy = Stage2Policy(cfg, action_dim, normalizer, stage1, point_part, state_dim).to(device)
    moved = train.actions[np.unique(train.windows.frames)]
    policy.action_fixed.copy_(torch.as_tensor(np.ptp(moved, axis=0) <= 1e-9))
    latents = None
    if stage1 is not None:
        latents = frame_latents(stage1, store, art.array("meta/episode_ends")[...], device, shape=p.geometry_shape)
        if policy.future_steps:  # the FDM-predicted proximity after each frame, once (stage 1 is frozen)
            latents["z_future"] = rollout_proximity(stage1, latents["z_obs"], policy.future_steps)
    step_model, sampler = wrap_distributed(_Step(policy), train, dist_info, cfg.optim.seed)
    ema = EMA(policy, cfg.optim.ema_power)
    params = [q for q in policy.parameters() if q.requires_grad]
    steps_per_epoch = math.ceil(len(sampler if sampler is not None else train) / cfg.optim.batch_size)
    total = cfg.optim.epochs * steps_per_epoch
    schedule = warmup_cosine(cfg.optim.lr_warmup_steps, total)
    opt = AdamW(params, cfg.optim.lr, cfg.optim.weight_decay, betas=(0.95, 0.999), schedule=schedule)
    top = TopK(out.parent / f"{out.name}.topk", cfg.optim.top_k)
    epoch, step, metrics = 0, 0, []
    if state is not None:
        load_weights(policy, state["model"], f"--resume: {ckpt}")
        ema.load_state_dict(state["ema"])
        opt.load_state_dict(state["opt"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])  # attention dropout draws from the global generator
        epoch, step, metrics = state["epoch"], state["step"], state["metrics"]
        top = TopK(top.folder, top.k, [tuple(t) for t in state["top_k"]])
        say(f"resumed from {ckpt} at epoch {epoch}")

    def checkpoint_state() -> dict[str, Any]:
        return {
            "model": policy.state_dict(),
            "ema": ema.state_dict(),
            "opt": opt.state_dict(),
            "generator": generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "epoch": epoch,
            "step": step,
            "metrics": metrics,
            "config": flatten(cfg),
            "variant": cfg.policy.variant,
            "top_k": top.kept,
        }

    def save_checkpoint() -> None:
        if dist_info.main:
            state = checkpoint_state()
            replace_atomic(ckpt, lambda tmp: torch.save(state, tmp))

    tracker = Tracker(tracking, out.name, flatten(cfg), dist_info.main)
    started, seen = time.perf_counter(), 0
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        while epoch < cfg.optim.epochs and not (cfg.optim.max_steps and step >= cfg.optim.max_steps):
            policy.train()
            means = RunningMeans()
            if sampler is not None:
                sampler.set_epoch(epoch)
            for batch in loader(train, cfg.optim.batch_size, True, generator, sampler):
                batch = to_device(batch, device)
                policy.set_schedule(step)
                loss, parts = step_model(batch, latents, generator)
                check_finite(loss, step, epoch, ckpt)
                opt.zero_grad()
                loss.backward()
                opt.step()
                ema.update(policy)
                step += 1
                seen += len(batch["action"])
                values = {k: float(v.detach()) for k, v in parts.items()}
                means.add(values)
                tracker.step(step, values)
                if step_progress is not None and dist_info.main:
                    step_progress(epoch, cfg.optim.epochs, means.count, steps_per_epoch, means.means())
                if cfg.optim.max_steps and step >= cfg.optim.max_steps:
                    break
            alpha, tau, warm = policy.set_schedule(step)
            ema.model.gate_state.copy_(policy.gate_state)
            row = {
                "epoch": float(epoch),
                "step": float(step),
                "sched_alpha": alpha,
                "sched_tau": tau,
                "sched_warmup": float(warm),
                "sched_lr": opt.lr,
            }
            row.update({f"train_{k}": v for k, v in means.means().items()})
            last = epoch + 1 >= cfg.optim.epochs or bool(cfg.optim.max_steps and step >= cfg.optim.max_steps)
            validated = dist_info.main and (last or (epoch + 1) % cfg.optim.val_every == 0)
            if validated:
                sampled = 256 if last or (epoch + 1) % cfg.optim.sample_every == 0 else 0
                row.update({f"val_{k}": v for k, v in validate(ema.model, val, latents, device, sampled).items()})
            if dist_info.main:
                say(epoch_line(epoch, cfg.optim.epochs, cfg.policy.variant, row))
            metrics.append(row)
            tracker.epoch(row, step)
            epoch += 1
            if validated:
                top.offer(row["val_loss"], epoch - 1, checkpoint_state)
            if checkpoint_every and epoch % checkpoint_every == 0:
                save_checkpoint()
    except KeyboardInterrupt:
        save_checkpoint()
        raise
    n_train = len(train.episodes)
    return finish_run(
        out,
        metrics,
        tracker,
        seen / max(1e-9, time.perf_counter() - started),
        dist_info,
        save_checkpoint,
        lambda: write_policy(plan, policy, ema, cfg, metrics, step, top, art, s1_art, n_train),
    )


@torch.no_grad()
def validate(
    policy: Stage2Policy,
    data: PolicyWindows,
    latents: dict[str, torch.Tensor] | None,
    device: torch.device,
    sampled: int = 256,
) -> dict[str, float]:
    """Validation denoising loss (fixed noise) and, unless ``sampled`` is 0, the executed-action MSE of DDIM
    samples (first ``sampled`` windows), both with ``policy`` (the EMA weights) in eval mode."""
    policy.eval()
    g = torch.Generator(device=device).manual_seed(12345)
    loss_sum, n, mse_sum, m = 0.0, 0, 0.0, 0
    p = policy.cfg.policy
    for batch in loader(data, 256, False, torch.Generator().manual_seed(0)):
        batch = to_device(batch, device)
        z_obs, z_prox, state, geometry = window_conditions(policy, batch, latents)
        _, parts = policy.loss(z_obs, z_prox, batch["action"], g, state, geometry)
        B = len(batch["action"])
        loss_sum += float(parts["diffusion"]) * B
        n += B
        if m < sampled:
            x, _ = policy.sample(policy.condition(z_obs, z_prox, state, geometry), g, B)
            start = p.obs_horizon - 1
            target = policy.normalizer.normalize("action", batch["action"])[:, start : start + p.action_horizon]
            mse_sum += float(((x[:, start : start + p.action_horizon] - target) ** 2).mean()) * B
            m += B
    return {"loss": loss_sum / max(1, n), **({"action_mse": mse_sum / m} if m else {})}


def write_policy(
    plan,
    policy: Stage2Policy,
    ema: EMA,
    cfg: Stage2Config,
    metrics: list[dict[str, float]],
    step: int,
    top: TopK,
    dataset: Artifact,
    stage1: Artifact | None,
    train_episodes: int,
) -> None:
    """Weights and EMA weights (one Zarr array per tensor), config, variant, gate schedule, metrics."""
    alpha, tau, warm = (float(v) for v in policy.gate_state.tolist())
    best = top.best
    var = policy.variant
    with ArtifactWriter(plan) as w:
        write_weights_and_metrics(w, policy.state_dict(), metrics)
        write_tensors(w, "ema", ema.model.state_dict())
        w.array("meta/point_part", dataset.array("meta/point_part")[...].astype(np.int32))
        s1_modes = policy.stage1.normalizer.modes if policy.stage1 is not None else {}
        w.group_attrs(
            "meta", normalizer_modes=policy.normalizer.modes, stage1_normalizer_modes=s1_modes, **dataset_names(dataset)
        )
        last = metrics[-1] if metrics else {}
        w.attrs(
            config=flatten(cfg),
            variant=cfg.policy.variant,
            variant_flags=dataclasses.asdict(var),
            stage1_config=flatten(policy.stage1.cfg) if policy.stage1 is not None else None,
            state_dim=int(dataset.array("data/state").shape[1]),
            action_dim=int(dataset.array("data/action").shape[1]),
            regions=int(dataset.array("data/prox").shape[1]),
            schedule={"step": step, "alpha": alpha, "tau": tau, "warmup": bool(warm > 0.5)},
            top_k=[{"val_loss": v, "epoch": e, "file": f} for v, e, f in top.kept],
            best_epoch=best[1] if best else None,
            epochs=len(metrics),
            train_episodes=train_episodes,
            **{k: float(v) for k, v in last.items() if k.startswith("val_")},
        )
