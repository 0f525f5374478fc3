"""Ray casting meshes through camera pixels (open3d; metres, camera frame)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from pipelines.geometry.camera import Intrinsics, pixel_rays


def mesh_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene holding one triangle mesh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene


def cast_pixels(
    scene: o3d.t.geometry.RaycastingScene, K: Intrinsics, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (N,) along each pixel's centre ray (inf on a miss) and the hit triangles' normals (N, 3)."""
    dirs = pixel_rays(K, np.asarray(u, np.float64), np.asarray(v, np.float64))
    rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit["t_hit"].numpy().astype(np.float64), hit["primitive_normals"].numpy()


def render_depth(vertices_cam: np.ndarray, faces: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Full-image depth (H, W), inf where the mesh is missed, and normals (H, W, 3)."""
    vv, uu = np.mgrid[0 : K.height, 0 : K.width]
    depth, normals = cast_pixels(mesh_scene(vertices_cam, faces), K, uu.ravel(), vv.ravel())
    return depth.reshape(K.height, K.width), normals.reshape(K.height, K.width, 3)
