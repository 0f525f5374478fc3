"""Load a ``pdx export --format lerobot`` folder with LeRobot itself (run in an environment that has
``lerobot`` installed; pdx's own environment does not need it). Usage:

    python scripts/check_lerobot_export.py runs/sample/lerobot

Prints the episode and frame counts, the first frame's features with their shapes, and the
normalisation statistics LeRobot read; exits non-zero when LeRobot cannot load the folder.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(folder: Path) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id=f"local/{folder.name}", root=folder)
    print(f"{folder}: {ds.num_episodes} episodes, {ds.num_frames} frames, fps {ds.fps}")
    frame = ds[0]
    for key, value in frame.items():
        print(f"  {key}: {tuple(getattr(value, 'shape', ()))} {getattr(value, 'dtype', type(value).__name__)}")
    for key in ("observation.state", "action", "observation.point_cloud"):
        print(f"  stats[{key}]: {sorted(ds.meta.stats[key])}")
    last = ds[ds.num_frames - 1]
    assert int(last["episode_index"]) == ds.num_episodes - 1, "the last frame is not in the last episode"
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python scripts/check_lerobot_export.py EXPORT_FOLDER")
    sys.exit(main(Path(sys.argv[1])))
