"""Synthetic RGB-D views of known objects, for sample data, tests and benchmarks.

Views are ray cast with open3d through pixel centres (OpenCV convention), in front of a flat
background wall, with the depth-sensor faults that calibration must survive: depth noise growing
with distance, missing pixels, outlier pixels, and a segmentation mask a pixel too large.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import trimesh

from pipelines.calibration.inputs import Mesh
from pipelines.geometry.camera import Intrinsics, pixel_rays
from pipelines.geometry.rotations import random_rotations

SHAPES = ("box", "cylinder", "cone", "torus", "capsule", "ellipsoid")


def shape_mesh(name: str, size_m: float = 0.1) -> Mesh:
    """A test solid whose largest dimension is about ``size_m`` metres, centred on its origin."""
    s = size_m
    if name == "box":
        tm = trimesh.creation.box(extents=(s, 0.6 * s, 0.35 * s))
    elif name == "cylinder":
        tm = trimesh.creation.cylinder(radius=0.3 * s, height=s, sections=64)
    elif name == "cone":
        tm = trimesh.creation.cone(radius=0.4 * s, height=0.8 * s, sections=64)
        tm.apply_translation((0, 0, -0.4 * s))
    elif name == "torus":
        tm = trimesh.creation.torus(major_radius=0.35 * s, minor_radius=0.15 * s, major_sections=64,
                                    minor_sections=32)
    elif name == "capsule":
        tm = trimesh.creation.capsule(height=0.6 * s, radius=0.2 * s, count=(32, 32))
    elif name == "ellipsoid":
        tm = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        tm.apply_scale((0.5 * s, 0.35 * s, 0.25 * s))
    else:
        raise ValueError(f"unknown shape '{name}' (one of {', '.join(SHAPES)})")
    return Mesh(vertices=np.asarray(tm.vertices, np.float64), faces=np.asarray(tm.faces, np.int64))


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


def render_view(mesh_m: Mesh, pose_cam_obj: np.ndarray, K: Intrinsics, sensor: SensorModel,
                rng: np.random.Generator, wall_behind_m: float = 0.3) -> SyntheticView:
    """Ray-cast a view of ``mesh_m`` (metres, own frame) posed by ``pose_cam_obj`` in the camera frame."""
    v = mesh_m.vertices @ pose_cam_obj[:3, :3].T + pose_cam_obj[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    obj_id = scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                 o3d.core.Tensor(mesh_m.faces.astype(np.uint32)))
    vv, uu = np.mgrid[0 : K.height, 0 : K.width]
    dirs = pixel_rays(K, uu.ravel().astype(np.float64), vv.ravel().astype(np.float64))
    rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy().astype(np.float64).reshape(K.height, K.width)
    normals = hit["primitive_normals"].numpy().reshape(K.height, K.width, 3)
    on_object = np.isfinite(t) & (hit["geometry_ids"].numpy().reshape(K.height, K.width) == obj_id)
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
