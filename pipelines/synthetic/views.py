"""Synthetic RGB-D views of known objects, for sample data, tests and benchmarks.

Views are ray cast with open3d through pixel centres (OpenCV convention), in front of a flat
background wall, with the depth-sensor faults that calibration must survive: depth noise growing
with distance, missing pixels, outlier pixels, and a segmentation mask a pixel too large.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pipelines.geometry.camera import Intrinsics
from pipelines.geometry.mesh import Mesh
from pipelines.geometry.raycast import render_depth
from pipelines.geometry.rotations import random_rotations


@dataclass(frozen=True)
class SensorModel:
    """Depth faults: noise std = sigma_m + sigma_rel * z; fractions of missing / outlier pixels."""

    sigma_m: float = 0.0005
    sigma_rel: float = 0.001
    missing: float = 0.02
    outliers: float = 0.03
    mask_dilate_px: int = 1


@dataclass(frozen=True)
class SyntheticView:
    depth_m: np.ndarray
    mask: np.ndarray
    rgb: np.ndarray
    intrinsics: Intrinsics


def default_intrinsics(width: int = 640, height: int = 480, f: float = 600.0) -> Intrinsics:
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


def random_object_pose(rng: np.random.Generator, distance_m: float = 0.5) -> np.ndarray:
    """4x4 object-in-camera pose: random orientation, about ``distance_m`` in front of the camera."""
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, rng)[0]
    T[:3, 3] = (rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), distance_m)
    return T


def render_view(
    mesh_m: Mesh,
    pose_cam_obj: np.ndarray,
    K: Intrinsics,
    sensor: SensorModel,
    rng: np.random.Generator,
    wall_behind_m: float = 0.3,
) -> SyntheticView:
    """Ray-cast a view of ``mesh_m`` (metres, own frame) posed by ``pose_cam_obj`` in the camera frame."""
    v = mesh_m.vertices @ pose_cam_obj[:3, :3].T + pose_cam_obj[:3, 3]
    t, normals = render_depth(v, mesh_m.faces, K)
    on_object = np.isfinite(t)
    wall = float(v[:, 2].max()) + wall_behind_m
    depth = np.where(on_object, t, wall)
    depth = depth + rng.normal(size=depth.shape) * (sensor.sigma_m + sensor.sigma_rel * depth)
    n = depth.size
    flat = depth.reshape(-1)
    out_idx = rng.choice(n, size=int(sensor.outliers * n), replace=False)
    flat[out_idx] = flat[out_idx] * rng.uniform(0.5, 1.5, size=len(out_idx))
    miss_idx = rng.choice(n, size=int(sensor.missing * n), replace=False)
    flat[miss_idx] = 0.0
    mask = on_object
    if sensor.mask_dilate_px > 0:
        k = np.ones((2 * sensor.mask_dilate_px + 1,) * 2, np.uint8)
        mask = cv2.dilate(mask.astype(np.uint8), k) > 0
    light = np.array([0.3, -0.5, -0.8]) / np.linalg.norm([0.3, -0.5, -0.8])
    shade = np.clip(np.abs(normals @ light), 0.15, 1.0)
    rgb = np.where(on_object[..., None], (shade[..., None] * np.array([200, 120, 60])), np.array([90, 90, 100]))
    return SyntheticView(depth_m=depth, mask=mask, rgb=rgb.astype(np.uint8), intrinsics=K)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_base_cam of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down, base z up)."""
    up = np.array([0.0, 0.0, 1.0])
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T
