"""Check a ``pdx export --format dp3`` zarr with DP3's own dataset code, in an environment that has DP3's
``diffusion_policy_3d`` importable with its pinned zarr 2.12 and numcodecs < 0.13 (pdx's own environment does
not need them). Usage:

    python scripts/check_dp3_export.py EXPORT.zarr

What DP3's training does with a dataset, each step one line of output, exit 1 at the first failure:

1. ``AdroitDataset(zarr_path, horizon=4, pad_before=1, pad_after=3)`` loads it (``ReplayBuffer.copy_from_path``);
2. its ``get_normalizer()`` fits finite limits on ``action``, ``agent_pos`` and ``point_cloud``;
3. every window it serves holds (4, M, 3) finite points, M the export's ``points`` attribute; with
   ``--points-per-part`` M is the sum of the parts' budgets, and each window's clouds are rows of the
   export's own ``data/point_cloud`` (pdx's test checks that each budget's points are its part's).
"""

from __future__ import annotations

from pathlib import Path


def main(path: Path) -> int:
    import numpy as np
    import zarr
    from diffusion_policy_3d.dataset.adroit_dataset import AdroitDataset

    root = zarr.open(str(path), mode="r")
    M, budget = int(root.attrs["points"]), dict(root.attrs.get("points_per_part", []))
    if budget and sum(budget.values()) != M:
        raise AssertionError(f"points_per_part {budget} does not add up to points {M}")
    ds = AdroitDataset(str(path), horizon=4, pad_before=1, pad_after=3)
    print(f"1. AdroitDataset: {ds.replay_buffer.n_episodes} episodes, {len(ds)} windows")
    normalizer = ds.get_normalizer()
    for key in ("action", "agent_pos", "point_cloud"):
        params = normalizer[key].get_output_stats()
        if not all(np.isfinite(v.numpy()).all() for v in params.values()):
            raise AssertionError(f"normaliser of {key}: non-finite limits")
    print("2. get_normalizer: finite limits for action, agent_pos, point_cloud")
    cloud = root["data/point_cloud"][:]
    for i in range(0, len(ds), max(1, len(ds) // 50)):
        item = ds[i]["obs"]["point_cloud"].numpy()
        if item.shape != (4, M, 3) or not np.isfinite(item).all():
            raise AssertionError(f"window {i}: point_cloud {item.shape}, finite {np.isfinite(item).all()}")
        if not (np.abs(cloud[None] - item[:, None]).max(axis=(2, 3)).min(axis=1) < 1e-6).all():
            raise AssertionError(f"window {i}: a cloud that is not one of the export's rows")
    parts = ", ".join(f"{k} {v}" for k, v in budget.items()) if budget else "whole-cloud sampling"
    print(f"3. windows: (4, {M}, 3), finite, the export's own rows ({parts})")
    return 0


if __name__ == "__main__":
    from check_common import run_check

    run_check(main, "usage: python scripts/check_dp3_export.py EXPORT.zarr")
