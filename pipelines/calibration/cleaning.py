"""Turning a masked depth view into a clean object point cloud (camera frame, metres)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from pipelines.calibration.calibrated_object import REMOVAL_REASONS
from pipelines.calibration.inputs import View
from pipelines.geometry.camera import backproject
from pipelines.step_params import param


@dataclass(frozen=True)
class CleaningConfig:
    """Clean-up steps, in order. A step with its size set to 0 (or ``cluster=False``) is skipped.

    erode_px: erode the mask by this many pixels (segmentation masks run about a pixel too large,
        and their boundary pixels carry background depth).
    median_window, median_tol_m: drop pixels whose depth differs from the median of the valid
        masked pixels in a ``median_window`` square around them by more than ``median_tol_m``.
    sor_neighbors, sor_std_ratio: open3d statistical outlier removal.
    cluster: keep only the largest DBSCAN cluster, with eps = ``cluster_eps_factor`` x the median
        nearest-neighbour spacing of the cloud.
    min_points: fewer points than this after cleaning is an error.
    """

    erode_px: int = param(1, help="Erode the mask by this many pixels before use.")
    median_window: int = param(5, help="Window (px) of the neighbourhood-median depth test; 0 disables.")
    median_tol_m: float = param(
        0.01, help="Drop pixels this far (m) from their neighbourhood median.", flag="--median-tol", key="median_tol_m"
    )
    sor_neighbors: int = param(20, help="Statistical outlier removal: neighbours.")
    sor_std_ratio: float = param(
        2.0, help="Statistical outlier removal: std ratio.", flag="--sor-std", key="sor_std_ratio"
    )
    cluster: bool = param(True, help="Keep only the largest DBSCAN cluster.")
    cluster_eps_factor: float = param(
        4.0, help="DBSCAN eps as a multiple of the median nearest-neighbour spacing of the cloud."
    )
    min_points: int = param(100, help="Fail when fewer points are left after clean-up.")


SEED_CLEANING = CleaningConfig(erode_px=0, median_window=0, cluster=False)


@dataclass(frozen=True)
class CleanCloud:
    """Kept points (N, 3) and removed points (M, 3) with a reason index each (REMOVAL_REASONS).

    support_mask: the mask after erosion — where the object is believed to be.
    """

    points: np.ndarray
    removed: np.ndarray
    removed_reason: np.ndarray
    masked_pixels: int
    support_mask: np.ndarray


def _median_outliers(depth_m: np.ndarray, valid: np.ndarray, window: int, tol_m: float) -> np.ndarray:
    """Boolean image: valid pixels whose depth is off the local median of valid pixels by > tol_m."""
    r = window // 2
    vs, us = np.nonzero(valid)
    v0, v1, u0, u1 = vs.min(), vs.max() + 1, us.min(), us.max() + 1
    crop = np.where(valid[v0:v1, u0:u1], depth_m[v0:v1, u0:u1], np.nan)
    padded = np.pad(crop, r, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, (window, window))
    local = windows[vs - v0, us - u0].reshape(len(vs), -1)
    med = np.nanmedian(local, axis=1)
    out = np.zeros_like(valid)
    out[vs, us] = np.abs(depth_m[vs, us] - med) > tol_m
    return out


def median_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of a cloud (metres)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return float(np.median(np.asarray(pcd.compute_nearest_neighbor_distance())))


def clean_view(view: View, cfg: CleaningConfig) -> CleanCloud:
    """Back-project the masked valid depth of ``view`` and apply the clean-up steps of ``cfg``."""
    valid = view.mask & (view.depth_m > 0)
    masked_pixels = int(view.mask.sum())
    removed: list[np.ndarray] = []
    reasons: list[np.ndarray] = []

    def drop(points: np.ndarray, reason: str) -> None:
        removed.append(points)
        reasons.append(np.full(len(points), REMOVAL_REASONS.index(reason), dtype=np.uint8))

    keep = valid
    support = view.mask
    if cfg.erode_px > 0:
        kernel = np.ones((2 * cfg.erode_px + 1,) * 2, np.uint8)
        eroded = cv2.erode(view.mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        drop(backproject(view.depth_m, keep & ~eroded, view.intrinsics), "mask-erosion")
        keep = keep & eroded
        support = eroded
    if cfg.median_window > 1 and keep.any():
        bad = _median_outliers(view.depth_m, keep, cfg.median_window, cfg.median_tol_m)
        drop(backproject(view.depth_m, bad, view.intrinsics), "neighbourhood-median")
        keep = keep & ~bad
    points = backproject(view.depth_m, keep, view.intrinsics)
    if cfg.sor_neighbors > 0 and len(points) > cfg.sor_neighbors:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        _, idx = pcd.remove_statistical_outlier(cfg.sor_neighbors, cfg.sor_std_ratio)
        inlier = np.zeros(len(points), bool)
        inlier[np.asarray(idx, dtype=np.int64)] = True
        drop(points[~inlier], "statistical-outlier")
        points = points[inlier]
    if cfg.cluster and len(points) > 10:
        eps = cfg.cluster_eps_factor * median_spacing(points)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        labels = np.asarray(pcd.cluster_dbscan(eps=eps, min_points=5))
        if (labels >= 0).any():
            largest = np.bincount(labels[labels >= 0]).argmax()
            drop(points[labels != largest], "minor-cluster")
            points = points[labels == largest]
    return CleanCloud(
        points=points,
        removed=np.concatenate(removed) if removed else np.zeros((0, 3)),
        removed_reason=np.concatenate(reasons) if reasons else np.zeros(0, np.uint8),
        masked_pixels=masked_pixels,
        support_mask=support,
    )
