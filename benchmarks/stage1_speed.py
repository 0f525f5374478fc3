"""Stage-1 speed at the seed's sizes: training samples/s, batch-1 latencies, loader throughput,
and the encoder against a plain DP3-style encoder of the same width, without and with a gradient.

    python benchmarks/stage1_speed.py DATASET.zarr [--steps 20]

DATASET is a dataset artifact (e.g. runs/sample/dataset.zarr from the README's main command).
Training steps use the default config (Table 4: point feature 128, FDM hidden 256, batch 64) on
shuffled windows of the dataset's training split. Prints one line per figure.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from machine import seconds_per_call
from torch import nn

from pipelines.artifacts import open_artifact
from pipelines.learning.data import WindowDataset
from pipelines.learning.models.point_encoder import PointEncoder
from pipelines.learning.optim import AdamW
from pipelines.learning.stage1 import Stage1Model, joint_step_loss, stage1_preset
from pipelines.learning.training import fit_dataset_normalizer, loader


class PlainDP3Encoder(nn.Module):
    """A plain re-implementation of DP3's point encoder at the same width (xyz only, no masking)."""

    def __init__(self, feature: int = 128, hidden: tuple[int, ...] = (64, 128, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        sizes = [3, *hidden]
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU()]
        self.mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(hidden[-1], feature), nn.LayerNorm(feature))

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        return self.project(self.mlp(cloud).amax(dim=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    torch.manual_seed(0)
    cfg = stage1_preset("default")
    H = cfg.fdm.horizon
    data = WindowDataset(args.dataset, "train", 1 + H, H)
    art = open_artifact(args.dataset)
    model = Stage1Model(
        cfg,
        torch.as_tensor(art.array("meta/point_part")[...].astype(np.int64)),
        art.array("data/state").shape[1],
        art.array("data/action").shape[1],
        art.array("data/prox").shape[1],
        fit_dataset_normalizer(data.store, data.train_frames()),
    )
    n_points = art.array("data/point_cloud").shape[1]
    batches_of = loader(data, cfg.optim.batch_size, True, torch.Generator().manual_seed(0))

    t0 = time.perf_counter()
    batches = []
    for batch in batches_of:
        batches.append(batch)
        if len(batches) * cfg.optim.batch_size >= args.steps * cfg.optim.batch_size:
            break
    load_s = time.perf_counter() - t0
    loaded = sum(len(b["valid"]) for b in batches)
    print(f"loader: {loaded / load_s:,.0f} windows/s ({n_points} points, batch {cfg.optim.batch_size})")

    opt = AdamW([p for p in model.parameters() if p.requires_grad], cfg.optim.lr, cfg.optim.weight_decay)
    g = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for batch in batches[: args.steps]:
        loss, _ = joint_step_loss(model, batch, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.update_target()
    train_s = time.perf_counter() - t0
    trained = sum(len(b["valid"]) for b in batches[: args.steps])
    print(
        f"training (joint stage, default sizes): {trained / train_s:,.0f} samples/s "
        f"(loader supplies {loaded / load_s / (trained / train_s):.1f}x that)"
    )

    model.eval()
    b1 = {k: v[:1] for k, v in batches[0].items()}
    with torch.no_grad():
        cloud, state = b1["point_cloud"][:, 0], b1["state"][:, 0]
        z = model.encode(cloud, state)
        act = model.normalizer.normalize("action", b1["action"][:, :H])
        h1 = torch.ones(1, dtype=torch.long)
        for name, fn in (
            ("encoder", lambda: model.encode(cloud, state)),
            ("IDM", lambda: model.idm(z, z)),
            ("phase head", lambda: model.phase(z)),
            ("FDM prediction (1 step)", lambda: model.fdm.predict(z, act, h1)),
        ):
            print(f"latency batch 1, {name}: {seconds_per_call(fn, 200) * 1e3:.2f} ms")
        ours = model.encoder.points
        plain = PlainDP3Encoder(cfg.encoder.point_feature, (64, 128, 256))
        x = torch.nan_to_num(batches[0]["point_cloud"][:, 0])
        t_ours = seconds_per_call(lambda: ours(x), 20)
        t_plain = seconds_per_call(lambda: plain(x), 20)
        print(
            f"point encoder, batch {len(x)} x {n_points} points: pdx {len(x) / t_ours:,.0f} clouds/s, plain DP3 "
            f"{len(x) / t_plain:,.0f} clouds/s (ratio {t_plain / t_ours:.2f})"
        )
    assert isinstance(ours, PointEncoder)

    def train_pass(encoder: nn.Module) -> None:
        encoder.zero_grad(set_to_none=True)
        encoder(x).sum().backward()

    t_ours, t_plain = seconds_per_call(lambda: train_pass(ours), 10), seconds_per_call(lambda: train_pass(plain), 10)
    print(
        f"point encoder forward and backward (the backward on the pool's winners), batch {len(x)} x {n_points} "
        f"points: pdx {len(x) / t_ours:,.0f} clouds/s, plain DP3 {len(x) / t_plain:,.0f} clouds/s "
        f"(ratio {t_plain / t_ours:.2f})"
    )


if __name__ == "__main__":
    main()
