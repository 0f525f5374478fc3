"""Stage-2 speed at the seed's sizes (Table 4 stage 1, Table 5 policy): one full policy step at batch 1
— encoder, IDM, phase head, gate, conditioning and 10 DDIM denoising steps — and training samples/s.

    python benchmarks/stage2_speed.py DATASET.zarr [--repeats 50] [--steps 10]

DATASET is a dataset artifact (e.g. runs/sample/dataset.zarr from the README's main command); it
gives the dimensions (cloud size, state, actions, regions) and the training windows. Weights are
freshly initialised: speed does not depend on their values. Also times a plain
``nn.TransformerDecoder`` of the same size (8 layers, 8 heads, 256) for the same 10 denoising steps,
the reference the issue measured. Prints one line per figure.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipelines.artifacts import open_artifact
from pipelines.learning.data import FrameStore
from pipelines.learning.latents import frame_latents
from pipelines.learning.policy import PolicyRunner
from pipelines.learning.stage1 import Stage1Model, stage1_preset
from pipelines.learning.stage2 import Stage2Policy, stage2_preset
from pipelines.learning.train_stage2 import PolicyWindows, _Step
from pipelines.learning.training import fit_dataset_normalizer, loader


def _time(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def _plain_decoder_step(repeats: int, steps: int) -> float:
    layer = nn.TransformerDecoderLayer(256, 8, 1024, 0.0, batch_first=True, norm_first=True)
    dec = nn.TransformerDecoder(layer, 8).eval()
    x, memory = torch.randn(1, 16, 256), torch.randn(1, 8, 256)
    with torch.inference_mode():
        return _time(lambda: [dec(x, memory) for _ in range(steps)], repeats)


def policy_step(name: str, stage1: Stage1Model, norm, point_part, S: int, A: int, art, repeats: int) -> None:
    """Batch-1 latencies of one variant and its full policy step."""
    cfg = stage2_preset("default")
    cfg.policy.variant = name
    policy = Stage2Policy(cfg, A, norm, stage1, point_part, S).eval()
    policy.set_schedule(10**6)
    runner = PolicyRunner(policy)
    cloud = torch.as_tensor(art.array("data/point_cloud")[100:101], dtype=torch.float32)
    state = torch.as_tensor(art.array("data/state")[100:101], dtype=torch.float32)
    label = name
    with torch.inference_mode():
        z = stage1.encode(cloud, state)
        z_hist = z.expand(4, -1)[None]
        prox = stage1.idm(z - z)[None].expand(1, 4, -1)
        t_enc = _time(lambda: stage1.encode(cloud, state), repeats)
        t_idm = _time(lambda: stage1.idm(z - z), repeats)
        t_phase = _time(lambda: policy.phase(z), repeats)
        t_cond = _time(lambda: policy.condition(z_hist, prox), repeats)

        def full_step() -> None:
            zz = stage1.encode(cloud, state)
            history = torch.cat([z_hist[:, 1:], zz[None]], dim=1)
            z_prox = torch.cat([prox[:, 1:], stage1.idm(zz - z)[None]], dim=1)
            runner.act(history, z_prox)

        t_full = _time(full_step, repeats)
    t_denoise = t_full - t_enc - t_idm - t_phase - t_cond
    print(
        f"[{label}] batch-1 latency: encoder {t_enc * 1e3:.2f} ms, IDM {t_idm * 1e3:.3f} ms, phase head "
        f"{t_phase * 1e3:.3f} ms, gate + conditioning {t_cond * 1e3:.2f} ms, 10 denoising steps "
        f"{t_denoise * 1e3:.1f} ms ({t_denoise * 1e2:.2f} ms/step)"
    )
    print(
        f"[{label}] full policy step (encoder + IDM + phase + gate + 10 DDIM steps): {t_full * 1e3:.1f} ms = "
        f"{1 / t_full:.1f} Hz (target >= 30 Hz)"
    )


def controller_step(stage1: Stage1Model, norm, point_part, S: int, A: int, art, frames: int) -> None:
    """The whole Algorithm-1 step (encoder, FDM check, IDM, phase head, policy planning) at batch 1."""
    from pipelines.evaluation.controller import DreamController

    cfg = stage2_preset("default")
    policy = Stage2Policy(cfg, A, norm, stage1, point_part, S).eval()
    policy.set_schedule(10**6)
    ctrl = DreamController(policy, tau_dyn=1e9)
    clouds = art.array("data/point_cloud")[100 : 100 + frames]
    states, actions = art.array("data/state")[100 : 100 + frames], art.array("data/action")[100 : 100 + frames]
    planning, every = [], []
    for t in range(frames):
        s = ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
        if t >= 8:
            every.append(s.timings["step"])
            if s.plan is not None:
                planning.append(s.timings["step"])
    step, frame = float(np.median(planning)), float(np.mean(every))
    print(
        f"[controller] whole Algorithm-1 step on a planning frame: {step * 1e3:.1f} ms = {1 / step:.1f} Hz; "
        f"average control frame (plans every T_a = 8): {frame * 1e3:.1f} ms = {1 / frame:.0f} Hz"
    )


def training_speed(name: str, stage1: Stage1Model, norm, point_part, S: int, A: int, art, store, steps: int) -> None:
    """Optimiser steps per second at the default batch (128) on the dataset's training windows."""
    cfg = stage2_preset("default")
    cfg.policy.variant = name
    pretrained = name != "no-pretrain"
    policy = Stage2Policy(cfg, A, norm, stage1 if pretrained else None, point_part, S)
    data = PolicyWindows(art, "train", 16, 4, 8, not pretrained)
    latents = (
        frame_latents(stage1, store, art.array("meta/episode_ends")[...], torch.device("cpu")) if pretrained else None
    )
    step = _Step(policy).train()
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    g = torch.Generator().manual_seed(0)
    batches = [b for _, b in zip(range(steps + 1), loader(data, cfg.optim.batch_size, True, g), strict=False)]
    seen, t0 = 0, 0.0
    for i in range(steps + 1):
        if i == 1:
            t0, seen = time.perf_counter(), 0
        batch = batches[i % len(batches)]
        loss, _ = step(batch, latents, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        seen += len(batch["action"])
    print(f"[{name}] training at batch {cfg.optim.batch_size}: {seen / (time.perf_counter() - t0):.0f} samples/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--train-steps", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    art = open_artifact(args.dataset)
    store = FrameStore(art)
    norm = fit_dataset_normalizer(store, art.array("data/valid")[...].astype(bool))
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    S, A, K = art.array("data/state").shape[1], art.array("data/action").shape[1], art.array("data/prox").shape[1]
    stage1 = Stage1Model(stage1_preset("default"), point_part, S, A, K, norm).eval()
    print(f"threads {torch.get_num_threads()}, cloud {len(point_part)} points, state {S}, actions {A}, regions {K}")
    for name in ("proxidex", "transformer", "unet"):
        policy_step(name, stage1, norm, point_part, S, A, art, args.repeats)
    controller_step(stage1, norm, point_part, S, A, art, 8 + 8 * max(3, args.repeats // 5))
    t_plain = _plain_decoder_step(max(5, args.repeats // 5), 10)
    print(
        f"plain nn.TransformerDecoder (8 x 256, 8 heads), 10 steps at batch 1: {t_plain * 1e3:.1f} ms "
        f"({t_plain * 1e2:.2f} ms/step)"
    )
    for name in ("proxidex", "no-pretrain"):
        training_speed(name, stage1, norm, point_part, S, A, art, store, args.train_steps)


if __name__ == "__main__":
    main()
