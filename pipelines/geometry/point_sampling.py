"""Farthest-point sampling of point clouds (metres, any frame): arrays in, indices out."""

from __future__ import annotations

import numpy as np


def farthest_point_indices(points: np.ndarray, count: int) -> np.ndarray:
    """(B, N, 3) finite points -> (B, count) indices of a farthest-point sample starting at point 0 (each
    next point the one farthest from those taken). With ``count`` ≥ N every point is taken, in order,
    and the list repeats from the start. Distances are float32 (|p|² − 2 p·q + |q|², points centred per
    frame first), so near-ties may break differently from a float64 reference."""
    B, N, _ = points.shape
    if count >= N:
        return np.broadcast_to(np.resize(np.arange(N), count), (B, count)).copy()
    p = np.ascontiguousarray(points - points.mean(axis=1, keepdims=True), dtype=np.float32)
    sq = (p * p).sum(-1)
    idx = np.zeros((B, count), np.int64)
    nearest = np.full((B, N), np.inf, np.float32)
    d = np.empty((B, N, 1), np.float32)
    rows = np.arange(B)
    last = p[:, 0]
    for k in range(1, count):
        np.matmul(p, last[:, :, None], out=d)
        dist = sq - 2.0 * d[..., 0] + (last * last).sum(-1)[:, None]
        np.minimum(nearest, dist, out=nearest)
        idx[:, k] = nearest.argmax(1)
        last = p[rows, idx[:, k]]
    return idx
