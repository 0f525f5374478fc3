"""Windows of consecutive frames over a concatenated-episodes dataset (diffusion_policy convention).

A window of ``horizon`` frames may start up to ``pad_before`` frames before an episode's first
frame and end up to ``pad_after`` frames after its last; frames outside the episode repeat the
edge frame and are flagged as padding. Windows never cross episodes. Indices are computed once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Windows:
    """Frame indices (M, horizon) into the flat frame arrays, padding flags (M, horizon), episode (M,)."""

    frames: np.ndarray
    padded: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)


def episode_bounds(episode_ends: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of every episode from cumulative ends."""
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def make_windows(
    episode_ends: np.ndarray, horizon: int, pad_before: int = 0, pad_after: int = 0, episodes: np.ndarray | None = None
) -> Windows:
    """All windows of the selected ``episodes`` (indices; default all), edge frames repeated as padding."""
    if horizon < 1 or pad_before < 0 or pad_after < 0:
        raise ValueError("horizon must be >= 1 and padding >= 0")
    pad_before, pad_after = min(pad_before, horizon - 1), min(pad_after, horizon - 1)
    bounds = episode_bounds(episode_ends)
    chosen = range(len(bounds)) if episodes is None else np.asarray(episodes, dtype=np.int64)
    frames, padded, owner = [], [], []
    offsets = np.arange(horizon)
    for e in chosen:
        start, end = bounds[int(e)]
        length = end - start
        if length == 0:
            continue
        first = np.arange(-pad_before, length - horizon + pad_after + 1)
        if len(first) == 0:
            continue
        rel = first[:, None] + offsets[None, :]
        frames.append(start + np.clip(rel, 0, length - 1))
        padded.append((rel < 0) | (rel >= length))
        owner.append(np.full(len(first), int(e), np.int64))
    if not frames:
        return Windows(np.zeros((0, horizon), np.int64), np.zeros((0, horizon), bool), np.zeros(0, np.int64))
    return Windows(np.concatenate(frames), np.concatenate(padded), np.concatenate(owner))
