"""A straightforward per-frame implementation of the dataset maths, to check the fast path against.

yourdfpy forward kinematics link by link, an unbounded KD-tree query, trimesh's signed distance as
the inside test — frame by frame. Slow on purpose; used by the tests and benchmarks/dataset_speed.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from pipelines.geometry.mesh import Mesh


def reference_hand_points(
    urdf: Path,
    joint_names: list[str],
    q: np.ndarray,
    link_names: list[str],
    point_link: np.ndarray,
    points_link: np.ndarray,
) -> np.ndarray:
    """Hand points (F, N, 3) in the base frame by yourdfpy FK, one frame and one link at a time."""
    import yourdfpy

    robot = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_scene_graph=True)
    out = np.zeros((len(q), len(point_link), 3))
    for f in range(len(q)):
        robot.update_cfg(dict(zip(joint_names, q[f], strict=True)))
        for li, name in enumerate(link_names):
            sel = point_link == li
            if sel.any():
                T = robot.get_transform(name, robot.base_link)
                out[f, sel] = points_link[sel] @ T[:3, :3].T + T[:3, 3]
    return out


def reference_distances(
    hand_base: np.ndarray, poses: np.ndarray, meshes: list[Mesh], samples: list[np.ndarray]
) -> np.ndarray:
    """Effective distances (F, N) for object poses (F, O, 4, 4): nearest object sample (unbounded),
    0 inside (trimesh signed distance)."""
    F, N, _ = hand_base.shape
    d = np.full((F, N), np.inf)
    for o, (mesh, pts) in enumerate(zip(meshes, samples, strict=True)):
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        tree = cKDTree(pts)
        for f in range(F):
            T = poses[f, o]
            local = (hand_base[f] - T[:3, 3]) @ T[:3, :3]
            dist, _ = tree.query(local)
            inside = trimesh.proximity.signed_distance(tm, local) > 0  # trimesh: positive inside
            d[f] = np.minimum(d[f], np.where(inside, 0.0, dist))
    return d
