"""Pinhole camera maths in the OpenCV convention.

Pixel (u, v) has its centre at integer coordinates, u to the right, v down; the camera frame
has x right, y down, z forward (metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, for an image of ``width`` x ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_json(self) -> dict[str, float | int]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


def backproject(depth_m: np.ndarray, mask: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Camera-frame points (N, 3), metres, of the pixels where ``mask`` is set and depth > 0."""
    valid = mask & np.isfinite(depth_m) & (depth_m > 0)
    v, u = np.nonzero(valid)
    d = depth_m[v, u].astype(np.float64)
    return np.stack([(u - K.cx) * d / K.fx, (v - K.cy) * d / K.fy, d], axis=1)


def project(points: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3); points need z > 0."""
    z = points[:, 2]
    return np.stack([K.fx * points[:, 0] / z + K.cx, K.fy * points[:, 1] / z + K.cy], axis=1)


def pixel_rays(K: Intrinsics, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ray directions (N, 3) through pixel centres, scaled so that z = 1 (t along a ray = depth)."""
    return np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=np.float64)], axis=1)
