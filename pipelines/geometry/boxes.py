"""Oriented bounding-box extents of point sets (same units as the points)."""

from __future__ import annotations

import numpy as np
import open3d as o3d


def _normalised(points: np.ndarray) -> tuple[o3d.geometry.PointCloud, np.ndarray, float]:
    """open3d's box fits use absolute tolerances: fit on centred points of unit size, scale back."""
    centre = points.mean(axis=0)
    scale = float(np.abs(points - centre).max()) or 1.0
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector((points - centre) / scale)), centre, scale


def obb_extents_pca(points: np.ndarray) -> np.ndarray:
    """Extents (3,) of open3d's PCA-oriented bounding box, as the seed paper uses."""
    pcd, _, scale = _normalised(points)
    return np.asarray(pcd.get_oriented_bounding_box().extent, dtype=np.float64) * scale


def obb_extents_minimal(points: np.ndarray, trim: float = 0.0) -> np.ndarray:
    """Extents (3,) of the minimal-volume oriented box, each trimmed to the
    [trim, 1 - trim] quantile range of the points along that box axis."""
    pcd, centre, scale = _normalised(points)
    box = pcd.get_minimal_oriented_bounding_box()
    if trim <= 0:
        return np.asarray(box.extent, dtype=np.float64) * scale
    along = (points - centre) @ np.asarray(box.R)
    lo, hi = np.quantile(along, [trim, 1.0 - trim], axis=0)
    return hi - lo


def sorted_ratios(extents_rgbd: np.ndarray, extents_mesh: np.ndarray) -> np.ndarray:
    """The seed's axis ratios r = sort(e_rgbd) / sort(e_obj) (both sorted ascending)."""
    return np.sort(extents_rgbd) / np.sort(extents_mesh)
