"""Stage-2 speed at the seed's sizes (Table 4 stage 1, Table 5 policy): one full policy step at batch 1
— encoder, IDM, phase head, gate, conditioning and the DDIM denoising steps — and training samples/s.

    python benchmarks/stage2_speed.py DATASET.zarr [--repeats 50] [--denoise-steps 10 4 2]

The ProxiDex step is timed at each ``--denoise-steps`` count and printed against the plain reference
(10 steps of ``nn.TransformerDecoder``) as a ratio, with its achieved GFLOP/s (torch's FLOP counter)
against a dense matmul of the denoiser's feed-forward shape measured in the same run.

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
from torch.utils.flop_counter import FlopCounterMode

from pipelines.artifacts import open_artifact
from pipelines.learning.data import FrameStore
from pipelines.learning.latents import frame_latents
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


def _dense_gflops(repeats: int) -> float:
    """GFLOP/s of the denoiser's feed-forward matmul at batch 1: (16 tokens x 256) @ (256 x 1024)."""
    x, w = torch.randn(16, 256), torch.randn(256, 1024)
    with torch.inference_mode():
        t = _time(lambda: [x @ w for _ in range(100)], repeats) / 100
    return 2 * 16 * 256 * 1024 / t / 1e9


def policy_step(
    name: str, stage1: Stage1Model, norm, point_part, S: int, A: int, art, frames: int, steps: int
) -> float:
    """The whole Algorithm-1 step at batch 1 (encoder, FDM check, IDM, phase head, policy planning with
    ``steps`` DDIM steps) of one variant on the dataset's frames, through the controller the loop uses;
    prints its parts and returns the median planning-frame step (seconds)."""
    from pipelines.evaluation.controller import DreamController

    cfg = stage2_preset("default")
    cfg.policy.variant = name
    policy = Stage2Policy(cfg, A, norm, stage1, point_part, S).eval()
    policy.set_schedule(10**6)
    policy.set_denoise_steps(steps)
    ctrl = DreamController(policy, tau_dyn=1e9)
    clouds = art.array("data/point_cloud")[100 : 100 + frames]
    states, actions = art.array("data/state")[100 : 100 + frames], art.array("data/action")[100 : 100 + frames]
    for t in range(9):  # warm-up: two planning frames
        ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
    ctrl.reset()
    planning, every = [], []
    for t in range(frames):
        out = ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
        if t >= 8:
            every.append(out.timings["step"])
            if out.plan is not None:
                planning.append(out.timings)
    step = float(np.median([p["step"] for p in planning]))
    parts = ", ".join(f"{k} {np.median([p[k] for p in planning]) * 1e3:.2f} ms" for k in planning[0] if k != "step")
    with torch.inference_mode(), FlopCounterMode(display=False) as flops:
        ctrl.reset()
        for t in range(8):  # T_a = 8: the first frame plans
            ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
    gflops = flops.get_total_flops() / 8 / np.mean(every) / 1e9
    print(
        f"[{name}, {steps} DDIM steps] planning frame {step * 1e3:.1f} ms = {1 / step:.1f} Hz ({parts}); "
        f"average control frame {np.mean(every) * 1e3:.1f} ms; {gflops:.1f} GFLOP/s"
    )
    return step


def training_speed(name: str, stage1: Stage1Model, norm, point_part, S: int, A: int, art, store, steps: int) -> None:
    """Optimiser steps per second at the default batch (128) on the dataset's training windows."""
    cfg = stage2_preset("default")
    cfg.policy.variant = name
    pretrained = name != "no-pretrain"
    policy = Stage2Policy(cfg, A, norm, stage1 if pretrained else None, point_part, S)
    data = PolicyWindows(art, "train", 16, 4, 8, None if pretrained else "point_cloud")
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
    parser.add_argument("--denoise-steps", type=int, nargs="+", default=[10, 4, 2])
    args = parser.parse_args()
    torch.manual_seed(0)
    art = open_artifact(args.dataset)
    store = FrameStore(art)
    norm = fit_dataset_normalizer(store, art.array("data/valid")[...].astype(bool))
    point_part = torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64))
    S, A, K = art.array("data/state").shape[1], art.array("data/action").shape[1], art.array("data/prox").shape[1]
    stage1 = Stage1Model(stage1_preset("default"), point_part, S, A, K, norm).eval()
    print(f"threads {torch.get_num_threads()}, cloud {len(point_part)} points, state {S}, actions {A}, regions {K}")
    t_plain = _plain_decoder_step(max(5, args.repeats // 5), 10)
    print(
        f"plain nn.TransformerDecoder (8 x 256, 8 heads), 10 steps at batch 1: {t_plain * 1e3:.1f} ms "
        f"({t_plain * 1e2:.2f} ms/step); dense matmul (16 x 256) @ (256 x 1024): "
        f"{_dense_gflops(args.repeats):.1f} GFLOP/s"
    )
    frames = 8 + 8 * max(3, args.repeats // 5)
    for steps in args.denoise_steps:
        t = policy_step("proxidex", stage1, norm, point_part, S, A, art, frames, steps)
        print(f"[proxidex, {steps} DDIM steps] {t_plain / t:.2f}x the plain reference (10 steps)")
    for name in ("transformer", "unet"):
        policy_step(name, stage1, norm, point_part, S, A, art, frames, 10)
    for name in ("proxidex", "no-pretrain"):
        training_speed(name, stage1, norm, point_part, S, A, art, store, args.train_steps)


if __name__ == "__main__":
    main()
