"""Oriented bounding-box extents of point sets (same units as the points)."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from pipelines.geometry.rotations import principal_axes


def _normalised(points: np.ndarray) -> tuple[o3d.geometry.PointCloud, np.ndarray, float]:
    """open3d's box fits use absolute tolerances: fit on centred points of unit size, scale back."""
    centre = points.mean(axis=0)
    scale = float(np.abs(points - centre).max()) or 1.0
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector((points - centre) / scale)), centre, scale


def _flat_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box axes (columns) and extents of a (near-)planar cloud: the minimum-area rectangle in the
    plane of the two principal axes, and the spread along the normal."""
    centred = points - points.mean(axis=0)
    axes = principal_axes(centred)
    in_plane = centred @ axes[:, :2]
    scale = float(np.abs(in_plane).max()) or 1.0
    (_, _), (w, h), angle = cv2.minAreaRect((in_plane / scale).astype(np.float32))
    a = np.deg2rad(angle)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    box_axes = np.column_stack([axes[:, :2] @ rot, axes[:, 2]])
    return box_axes, np.array([w * scale, h * scale, np.ptp(centred @ axes[:, 2])])


def obb_extents_pca(points: np.ndarray) -> np.ndarray:
    """Extents (3,) of open3d's PCA-oriented bounding box, as the seed paper uses."""
    pcd, _, scale = _normalised(points)
    try:
        return np.asarray(pcd.get_oriented_bounding_box().extent, dtype=np.float64) * scale
    except RuntimeError:  # qhull fails on a planar cloud
        centred = points - points.mean(axis=0)
        return np.ptp(centred @ principal_axes(centred), axis=0)


def obb_extents_minimal(points: np.ndarray, trim: float = 0.0) -> np.ndarray:
    """Extents (3,) of the minimal-volume oriented box, each trimmed to the
    [trim, 1 - trim] quantile range of the points along that box axis."""
    pcd, centre, scale = _normalised(points)
    try:
        box = pcd.get_minimal_oriented_bounding_box()
        axes, extents = np.asarray(box.R), np.asarray(box.extent, dtype=np.float64) * scale
    except RuntimeError:  # qhull fails on a planar cloud
        axes, extents = _flat_box(points)
    if trim <= 0:
        return extents
    along = (points - centre) @ axes
    lo, hi = np.quantile(along, [trim, 1.0 - trim], axis=0)
    return hi - lo


def sorted_ratios(extents_rgbd: np.ndarray, extents_mesh: np.ndarray) -> np.ndarray:
    """The seed's axis ratios r = sort(e_rgbd) / sort(e_obj) (both sorted ascending)."""
    return np.sort(extents_rgbd) / np.sort(extents_mesh)
