"""Check a ``pdx export --format lerobot`` folder with LeRobot itself, in an environment that has ``lerobot``
installed (pdx's own environment does not need it; LeRobot 0.4 pins torch < 2.11). Usage:

    python scripts/check_lerobot_export.py EXPORT_FOLDER WORK_FOLDER

What a LeRobot user does with a dataset, each step one line of output, exit 1 at the first failure:

1. ``LeRobotDataset`` loads the folder; every feature of every frame is finite;
2. ``MultiLeRobotDataset`` over two copies of it (LeRobot checks the statistics' shapes there);
3. ``aggregate_datasets`` merges the two copies (what ``lerobot-edit-dataset`` merge runs) and the merged
   dataset loads, with twice the frames and finite values;
4. ``NormalizerProcessorStep`` in MEAN_STD, MIN_MAX and QUANTILES normalises every observation feature and
   the action of a batch, every output finite;
5. one ACT training step (a tiny ACT on the state and the environment state) gives a finite loss and
   changes the weights.

WORK_FOLDER receives the copies and the merged dataset (it must not exist).
"""

from __future__ import annotations

import shutil
from pathlib import Path


def _finite(batch: dict, what: str) -> None:
    import torch

    for key, value in batch.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not torch.isfinite(value).all():
            raise AssertionError(f"{what}: {key} has non-finite values")


def main(folder: Path, work: Path) -> int:
    import torch
    from lerobot.configs.types import FeatureType, NormalizationMode
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, MultiLeRobotDataset
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.processor.normalize_processor import NormalizerProcessorStep

    ds = LeRobotDataset(repo_id=f"local/{folder.name}", root=folder)
    loader = torch.utils.data.DataLoader(ds, batch_size=256, shuffle=False)
    for batch in loader:
        _finite(batch, "LeRobotDataset")
    print(f"1. LeRobotDataset: {ds.num_episodes} episodes, {ds.num_frames} frames, every value finite")

    work.mkdir(parents=True)
    for name in ("a", "b"):
        shutil.copytree(folder, work / "copies" / name)
    multi = MultiLeRobotDataset(["a", "b"], root=work / "copies")
    assert len(multi) == 2 * ds.num_frames, (len(multi), ds.num_frames)
    _finite(multi[len(multi) - 1], "MultiLeRobotDataset")
    print(f"2. MultiLeRobotDataset over two copies: {len(multi)} frames")

    merged_root = work / "merged"
    copies = [work / "copies" / "a", work / "copies" / "b"]
    aggregate_datasets(["a", "b"], "merged", roots=copies, aggr_root=merged_root)
    merged = LeRobotDataset(repo_id="local/merged", root=merged_root)
    assert merged.num_frames == 2 * ds.num_frames, (merged.num_frames, ds.num_frames)
    for batch in torch.utils.data.DataLoader(merged, batch_size=256):
        _finite(batch, "aggregate_datasets")
    print(f"3. aggregate_datasets: {merged.num_episodes} episodes, {merged.num_frames} frames, every value finite")

    features = dataset_to_policy_features(ds.meta.features)
    batch = next(iter(loader))
    for mode in (NormalizationMode.MEAN_STD, NormalizationMode.MIN_MAX, NormalizationMode.QUANTILES):
        norm_map = {FeatureType.STATE: mode, FeatureType.ENV: mode, FeatureType.ACTION: mode}
        step = NormalizerProcessorStep.from_lerobot_dataset(ds, features, norm_map)
        observation = {k: v for k, v in batch.items() if k in features and features[k].type != FeatureType.ACTION}
        out = step._normalize_observation(observation, inverse=False)
        out["action"] = step._normalize_action(batch["action"], inverse=False)
        _finite(out, f"NormalizerProcessorStep {mode.value}")
        spread = {k: float(v.std()) for k, v in out.items()}
        print(f"4. NormalizerProcessorStep {mode.value}: {len(out)} features finite (std of each: "
              + ", ".join(f"{k} {s:.3g}" for k, s in spread.items()) + ")")  # fmt: skip

    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    chunk = 10
    inputs = {k: features[k] for k in ("observation.state", "observation.environment_state")}
    cfg = ACTConfig(
        input_features=inputs,
        output_features={"action": features["action"]},
        chunk_size=chunk,
        n_action_steps=chunk,
        dim_model=64,
        n_heads=4,
        dim_feedforward=128,
        n_encoder_layers=1,
        n_vae_encoder_layers=1,
        pretrained_backbone_weights=None,
        device="cpu",
    )
    policy = ACTPolicy(cfg)
    fps = ds.fps
    chunked = LeRobotDataset(
        repo_id=f"local/{folder.name}", root=folder, delta_timestamps={"action": [i / fps for i in range(chunk)]}
    )
    raw = next(iter(torch.utils.data.DataLoader(chunked, batch_size=8, shuffle=True)))
    norm_map = {FeatureType.STATE: NormalizationMode.MEAN_STD, FeatureType.ENV: NormalizationMode.MEAN_STD}
    norm_map[FeatureType.ACTION] = NormalizationMode.MEAN_STD
    step = NormalizerProcessorStep.from_lerobot_dataset(chunked, features, norm_map)
    train = {k: raw[k] for k in (*inputs, "action", "action_is_pad")}
    train |= step._normalize_observation({k: raw[k] for k in inputs}, inverse=False)
    train["action"] = step._normalize_action(raw["action"], inverse=False)
    before = [p.detach().clone() for p in policy.parameters()]
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    loss, _ = policy.forward(train)
    loss.backward()
    optimizer.step()
    moved = sum(not torch.equal(a, p) for a, p in zip(before, policy.parameters(), strict=True))
    assert torch.isfinite(loss) and moved > 0, (loss.item(), moved)
    print(f"5. ACT training step: loss {loss.item():.4g}, {moved} parameter tensors updated")
    return 0


if __name__ == "__main__":
    from check_common import run_check

    run_check(main, "usage: python scripts/check_lerobot_export.py EXPORT_FOLDER WORK_FOLDER")
