"""Per-key normalisers fitted on the training split, kept as module buffers so checkpoints carry them.

``limits`` maps each feature's [min, max] onto [-1, 1]; ``gaussian`` maps mean/std onto 0/1.
Statistics are accumulated streaming (chunk by chunk), NaN values (invalid frames) ignored.
A feature with no spread is passed through centred (scale 1) instead of divided by zero.
``min_half`` floors a ``limits`` half-range (robot units): a joint that barely moved in the
demonstrations is not blown up to [-1, 1], so the loop's slightly wider range stays in distribution.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

MODES = ("limits", "gaussian")
_EPS = 1e-8


class StreamingStats:
    """Count, sum, sum of squares, min and max per feature (last axis), ignoring NaN."""

    def __init__(self, features: int) -> None:
        self.count = np.zeros(features)
        self.total = np.zeros(features)
        self.total_sq = np.zeros(features)
        self.lo = np.full(features, np.inf)
        self.hi = np.full(features, -np.inf)

    def update(self, x: np.ndarray) -> None:
        """Add the rows of ``x`` (..., features). Reduced feature by feature over a (features, rows) float64
        copy: numpy reduces a row of a contiguous array in one vectorised pass, while a column of a
        (rows, 3) array is 3 values wide (a cloud chunk's extremes and sums 4-6x faster); a chunk with a
        NaN or inf masks them out."""
        z = np.ascontiguousarray(np.asarray(x).reshape(-1, len(self.count)).T, dtype=np.float64)
        if not z.shape[1]:  # no rows: nothing to add
            return
        if np.isfinite(z.sum()):  # no NaN or inf anywhere (their sum would be one)
            self.count += z.shape[1]
            self.total += z.sum(axis=1)
            self.total_sq += np.einsum("ij,ij->i", z, z)
            self.lo = np.minimum(self.lo, z.min(axis=1))
            self.hi = np.maximum(self.hi, z.max(axis=1))
            return
        ok = np.isfinite(z)
        clean = np.where(ok, z, 0.0)
        self.count += ok.sum(axis=1)
        self.total += clean.sum(axis=1)
        self.total_sq += np.einsum("ij,ij->i", clean, clean)
        self.lo = np.minimum(self.lo, np.where(ok, z, np.inf).min(axis=1))
        self.hi = np.maximum(self.hi, np.where(ok, z, -np.inf).max(axis=1))

    @property
    def mean(self) -> np.ndarray:
        return self.total / np.maximum(self.count, 1)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.total_sq / np.maximum(self.count, 1) - self.mean**2, 0.0))


class Normalizer(nn.Module):
    """``normalize(key, x)`` / ``unnormalize(key, y)`` over the last axis of tensors, per key."""

    def __init__(self) -> None:
        super().__init__()
        self.modes: dict[str, str] = {}

    def fit(self, key: str, stats: StreamingStats, mode: str, min_half: float = 0.0) -> None:
        if mode not in MODES:
            raise ValueError(f"normaliser mode must be one of {MODES}, got '{mode}'")
        if (stats.count == 0).any():
            raise ValueError(f"'{key}': a feature has no finite value to fit")
        if mode == "limits":
            centre, half = (stats.hi + stats.lo) / 2, np.maximum((stats.hi - stats.lo) / 2, min_half)
        else:
            centre, half = stats.mean, stats.std
        scale = np.where(half > _EPS, half, 1.0)
        self.register_buffer(f"{key}_offset", torch.as_tensor(centre, dtype=torch.float32))
        self.register_buffer(f"{key}_scale", torch.as_tensor(scale, dtype=torch.float32))
        self.modes[key] = mode

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(self, f"{key}_offset")) / getattr(self, f"{key}_scale")

    def unnormalize(self, key: str, y: torch.Tensor) -> torch.Tensor:
        return y * getattr(self, f"{key}_scale") + getattr(self, f"{key}_offset")

    @classmethod
    def from_weights(cls, modes: dict[str, str], weights: dict[str, torch.Tensor], prefix: str) -> Normalizer:
        """A normaliser rebuilt from stored state-dict tensors (``{prefix}{key}_offset`` / ``_scale``)."""
        norm = cls()
        norm.modes = dict(modes)
        for key in modes:
            norm.register_buffer(f"{key}_offset", weights[f"{prefix}{key}_offset"].clone())
            norm.register_buffer(f"{key}_scale", weights[f"{prefix}{key}_scale"].clone())
        return norm

    def get_extra_state(self) -> dict[str, str]:
        return dict(self.modes)

    def set_extra_state(self, state: dict[str, str]) -> None:
        self.modes = dict(state)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # noqa: ANN001 - torch's signature
        for name in [k[len(prefix) :] for k in state_dict if k.startswith(prefix) and not k.endswith("_extra_state")]:
            if name not in self._buffers:
                self.register_buffer(name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


def fit_normalizer(
    arrays: dict[str, object], modes: dict[str, str], frames: np.ndarray, chunk_frames: int = 4096
) -> Normalizer:
    """Fit a Normalizer on the frames selected by the boolean mask ``frames`` (T,), reading the arrays
    (zarr or numpy, first axis = frame) ``chunk_frames`` at a time; features are the last axis."""
    norm = Normalizer()
    for key, mode in modes.items():
        arr = arrays[key]
        stats = StreamingStats(int(arr.shape[-1]))
        for start in range(0, len(frames), chunk_frames):
            sel = frames[start : start + chunk_frames]
            if sel.any():
                stats.update(np.asarray(arr[start : start + chunk_frames])[sel])
        norm.fit(key, stats, mode)
    return norm
