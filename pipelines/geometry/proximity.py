"""Hand-object proximity (seed App. A.3): nearest-neighbour distance, inside clipping, Gaussian kernel.

For each hand point: d = distance to the nearest object surface sample, 0 when the point is inside
an object (signed distance of the calibrated mesh < 0); eta = exp(-(d / sigma)^2 / 2). Distances
are searched up to ``cutoff_sigmas * sigma``; beyond it eta is taken as exactly 0 (at the default
5 sigma the kernel is 3.7e-6 there). Metres throughout; queries run in each object's own frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

from pipelines.errors import PdxError
from pipelines.geometry.mesh import Mesh


@dataclass(frozen=True)
class ProximityConfig:
    """sigma_m: kernel width (metres); cutoff_sigmas: search bound in units of sigma; inside_test:
    clip points inside objects to distance 0 (needs watertight object meshes)."""

    sigma_m: float = 0.01
    cutoff_sigmas: float = 5.0
    inside_test: bool = True

    @property
    def bound_m(self) -> float:
        return self.sigma_m * self.cutoff_sigmas


class ObjectField:
    """A calibrated object prepared for queries: surface samples, KD-tree, occupancy test (object frame)."""

    def __init__(
        self, mesh_m: Mesh, n_points: int, seed: int, inside_test: bool, name: str = "object", query_threads: int = -1
    ) -> None:
        tm = trimesh.Trimesh(mesh_m.vertices, mesh_m.faces, process=False)
        samples, _ = trimesh.sample.sample_surface(tm, n_points, seed=seed)
        self.samples = np.asarray(samples, np.float64)
        self.tree = cKDTree(self.samples)
        self.query_threads = query_threads  # -1: all cores; 1 inside worker processes
        self.lo, self.hi = mesh_m.vertices.min(axis=0), mesh_m.vertices.max(axis=0)
        self.scene = None
        if inside_test:
            if not tm.is_watertight:
                raise PdxError(
                    f"object '{name}': its calibrated mesh is not watertight, so no inside test is "
                    "reliable; repair the mesh and calibrate again, or pass --no-inside-test"
                )
            self.scene = o3d.t.geometry.RaycastingScene()
            self.scene.add_triangles(
                o3d.core.Tensor(mesh_m.vertices.astype(np.float32)), o3d.core.Tensor(mesh_m.faces.astype(np.uint32))
            )

    def distances(self, points: np.ndarray, bound_m: float) -> np.ndarray:
        """Distance (M,) of object-frame points to the surface samples; inf beyond ``bound_m``, 0 inside.

        Points farther than the bound from the mesh's bounding box cannot be within it of any sample:
        they are not queried (an exact cull)."""
        gap = np.maximum(np.maximum(self.lo - points, points - self.hi), 0.0)
        near = np.flatnonzero(np.einsum("ij,ij->i", gap, gap) <= bound_m * bound_m)
        d = np.full(len(points), np.inf)
        if len(near):
            d[near], _ = self.tree.query(points[near], k=1, distance_upper_bound=bound_m, workers=self.query_threads)
        if self.scene is not None:
            box = np.all((points >= self.lo) & (points <= self.hi), axis=1)
            if box.any():
                occ = self.scene.compute_occupancy(o3d.core.Tensor(points[box].astype(np.float32))).numpy()
                idx = np.flatnonzero(box)
                d[idx[occ > 0.5]] = 0.0
        return d


def to_object_frame(points_base: np.ndarray, T_base_obj: np.ndarray) -> np.ndarray:
    """Points (T, N, 3) in the base frame -> each frame's object frame, given poses (T, 4, 4)."""
    R, t = T_base_obj[:, :3, :3], T_base_obj[:, :3, 3]
    return np.matmul(points_base - t[:, None, :], R)


def hand_distances(
    hand_base: np.ndarray, poses: np.ndarray, valid: np.ndarray, fields: list[ObjectField], bound_m: float
) -> np.ndarray:
    """Effective distance (T, N_h) of hand points to the nearest object (inf beyond the bound).

    Frames whose pose of any object is invalid get NaN (proximity is unknown there)."""
    T, N, _ = hand_base.shape
    d = np.full((T, N), np.inf)
    for o, field in enumerate(fields):
        ok = valid[:, o]
        if not ok.any():
            continue
        local = to_object_frame(hand_base[ok], poses[ok, o])
        d[ok] = np.minimum(d[ok], field.distances(local.reshape(-1, 3), bound_m).reshape(-1, N))
    d[~valid.all(axis=1)] = np.nan
    return d


def kernel(d: np.ndarray, sigma_m: float) -> np.ndarray:
    """eta = exp(-(d / sigma)^2 / 2); inf -> 0, NaN stays NaN."""
    return np.exp(-0.5 * np.square(d / sigma_m))


def region_means(eta: np.ndarray, region: np.ndarray, n_regions: int) -> np.ndarray:
    """gamma (T, K): mean eta of the hand points of each region (points with region < 0 belong to none)."""
    onehot = np.zeros((len(region), n_regions))
    member = region >= 0
    onehot[np.flatnonzero(member), region[member]] = 1.0
    return (eta @ onehot) / onehot.sum(axis=0)
