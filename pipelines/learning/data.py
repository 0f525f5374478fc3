"""Training data: windows of frames read from a ``dataset`` artifact through a chunk cache.

Arrays are read a chunk (256 frames) at a time and kept in a per-process LRU cache, never the
whole dataset at once unless it fits the cache. Windows come from :mod:`pipelines.learning.sampler`.
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch

from pipelines.artifacts import DATASET, Artifact, open_artifact
from pipelines.errors import PdxError, input_error
from pipelines.learning.sampler import Windows, make_windows

KEYS = ("point_cloud", "state", "action", "prox", "traj", "valid")
# the cloud arrays an encoder can read, and how each is normalised: the interaction cloud (gaussian per
# coordinate), a depth camera's scene cloud (limits -> [-1, 1] per coordinate, DP3's)
CLOUD_MODES = {"point_cloud": "gaussian", "scene_cloud": "limits"}


def frame_keys(cloud: str) -> tuple[str, ...]:
    """The per-frame arrays a stage-1 model of the ``cloud`` array trains and encodes on: ``KEYS`` (the
    interaction cloud among them, a label where the encoder reads another) and that cloud."""
    return KEYS if cloud == "point_cloud" else (*KEYS, cloud)


def check_cloud(art: Artifact, cloud: str, reader: str) -> None:
    """A model (``reader``, e.g. "variant 'dp3'") reads the cloud array ``cloud``: a known one, present in the
    dataset; else one line naming the dataset."""
    if cloud not in CLOUD_MODES:
        raise PdxError(f"{reader}: cloud must be one of {', '.join(CLOUD_MODES)}, got '{cloud}'")
    if f"data/{cloud}" not in art.root:
        raise input_error(
            art.path,
            f"{reader} reads the scene cloud (data/{cloud}), which this dataset lacks: record its episodes "
            "with pdx sim record --scene-cloud",
        )


class FrameStore:
    """Random access to the per-frame arrays ``data/KEY`` of a dataset artifact, chunk by chunk (LRU cache)."""

    def __init__(self, artifact: Artifact, cache_bytes: int = 1 << 30, keys: tuple[str, ...] = KEYS) -> None:
        self.art, self.keys = artifact, keys
        self.arrays = {k: artifact.array(f"data/{k}") for k in keys}
        self.chunk = int(self.arrays[keys[0]].chunks[0])
        row = sum(int(np.prod(a.shape[1:])) * a.dtype.itemsize for a in self.arrays.values())
        self.max_chunks = max(2, cache_bytes // max(1, row * self.chunk))
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()

    def _chunk(self, c: int) -> dict[str, np.ndarray]:
        if c in self._cache:
            self._cache.move_to_end(c)
            return self._cache[c]
        s = slice(c * self.chunk, (c + 1) * self.chunk)
        block = {k: np.asarray(a[s]) for k, a in self.arrays.items()}
        self._cache[c] = block
        if len(self._cache) > self.max_chunks:
            self._cache.popitem(last=False)
        return block

    def frames(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Arrays for frame indices ``idx`` (any shape), keyed as the store's ``keys``."""
        flat = idx.reshape(-1)
        out = {k: np.empty((len(flat), *a.shape[1:]), dtype=a.dtype) for k, a in self.arrays.items()}
        chunks = flat // self.chunk
        for c in np.unique(chunks):
            sel = chunks == c
            block = self._chunk(int(c))
            local = flat[sel] - c * self.chunk
            for k in self.keys:
                out[k][sel] = block[k][local]
        return {k: v.reshape(*idx.shape, *v.shape[1:]) for k, v in out.items()}


def as_float32(a: np.ndarray) -> torch.Tensor:
    """A float32 tensor sharing ``a``'s memory where ``a`` is float32 already."""
    return torch.from_numpy(a.astype(np.float32, copy=False))


SPLITS = {"train": 0, "val": 1}


def split_episodes(art: Artifact, split: str) -> np.ndarray:
    """Indices of the episodes of ``split`` (train or val) in a dataset; none is an error."""
    if split not in SPLITS:
        raise PdxError(f"unknown split '{split}' (train, val)")
    flags = art.array("meta/split")[...]
    episodes = np.flatnonzero(flags == SPLITS[split])
    if len(episodes) == 0:
        raise PdxError(
            f"{art.path}: no '{split}' episodes (the dataset's split has "
            f"{int((flags == 0).sum())} train, {int((flags == 1).sum())} val); "
            "ingest more episodes or change --val-fraction"
        )
    return episodes


def split_frames(art: Artifact, windows: Windows) -> np.ndarray:
    """Boolean mask (T,) of the valid, unpadded frames the ``windows`` cover (for fitting normalisers)."""
    mask = np.zeros(art.array("data/valid").shape[0], bool)
    mask[np.unique(windows.frames[~windows.padded])] = True
    return mask & art.array("data/valid")[...].astype(bool)


class WindowDataset(torch.utils.data.Dataset):
    """Windows (``horizon`` frames from t) of one split; items are dicts of tensors plus masks:
    ``valid`` (frame valid and not padding) per window frame. With ``cloud`` another cloud array than the
    interaction cloud (``scene_cloud``), read beside it (the interaction cloud stays a training label)."""

    def __init__(
        self,
        path: Path | str,
        split: str,
        horizon: int,
        pad_after: int,
        cache_bytes: int = 1 << 30,
        cloud: str = "point_cloud",
    ) -> None:
        art = open_artifact(path, DATASET)
        episodes = split_episodes(art, split)
        self.path, self.split, self.cloud = Path(path), split, cloud
        self.windows: Windows = make_windows(art.array("meta/episode_ends")[...], horizon, 0, pad_after, episodes)
        self.store = FrameStore(art, cache_bytes, frame_keys(cloud))
        self.artifact = art

    def __len__(self) -> int:
        return len(self.windows)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """Windows ``indices`` as one batch (B, horizon, ...): one read of the frame store for all of them
        (the loader hands whole batches here; 3x faster than a window at a time)."""
        idx = np.asarray(indices, dtype=np.int64)
        f = self.store.frames(self.windows.frames[idx])
        valid = f["valid"].astype(bool) & ~self.windows.padded[idx]
        return {
            **({self.cloud: as_float32(f[self.cloud])} if self.cloud != "point_cloud" else {}),
            "point_cloud": as_float32(f["point_cloud"]),
            "state": as_float32(f["state"]),
            "action": as_float32(f["action"]),
            "prox": torch.from_numpy(np.nan_to_num(f["prox"].astype(np.float32, copy=False))),
            "traj": as_float32(f["traj"]),
            "valid": torch.from_numpy(valid),
        }

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}

    def train_frames(self) -> np.ndarray:
        """Boolean mask (T,) of the valid frames of this split's episodes (for fitting normalisers)."""
        return split_frames(self.artifact, self.windows)
