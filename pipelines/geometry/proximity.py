"""Hand-object proximity (seed App. A.3): nearest-neighbour distance, inside clipping, Gaussian kernel.

For each hand point: d = distance to the nearest object surface sample, 0 when the point is inside
an object (signed distance of the calibrated mesh < 0); eta = exp(-(d / sigma)^2 / 2). Distances
are searched up to ``cutoff_sigmas * sigma``; beyond it eta is taken as exactly 0 (at the default
5 sigma the kernel is 3.7e-6 there). Metres throughout; queries run in each object's own frame.

Over a sequence of frames the nearest sample rarely changes from one frame to the next (96 % of the
points within the bound keep it on the benchmark's grasps), so :meth:`ObjectField.frame_distances`
first tests whether a point still lies in the Voronoi cell of the sample that was nearest in an
earlier frame (a half-space test against the sample's Delaunay neighbours, exact, skipped while the
point stays within its known distance of the cell's boundary), and sends only the points that left
their cell to the KD-tree. The result is the same as querying every point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import Delaunay, QhullError, cKDTree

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
        self.mesh = mesh_m  # object frame, metres
        tm = trimesh.Trimesh(mesh_m.vertices, mesh_m.faces, process=False)
        samples, _ = trimesh.sample.sample_surface(tm, n_points, seed=seed)
        self.samples = np.asarray(samples, np.float64)
        self.tree = cKDTree(self.samples)
        self.query_threads = query_threads  # -1: all cores; 1 inside worker processes
        self.lo, self.hi = mesh_m.vertices.min(axis=0), mesh_m.vertices.max(axis=0)
        self.cells = voronoi_cells(self.samples)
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
        """Distance (M,) of object-frame points to the surface samples; inf beyond ``bound_m``, 0 inside."""
        return self.frame_distances(points[None], bound_m)[0]

    def frame_distances(self, points: np.ndarray, bound_m: float) -> np.ndarray:
        """Distance (F, N) of object-frame points (F, N, 3), frames in time order, to the surface samples;
        inf beyond ``bound_m``, 0 inside.

        Points farther than the bound from the mesh's bounding box cannot be within it of any sample and
        points inside the mesh are at 0: neither is searched (exact culls). Each of the others keeps the
        sample found nearest in an earlier frame while it stays inside a ball known to lie in that sample's
        Voronoi cell, else is tested against the cell (:meth:`VoronoiCells.margin`, exact); the KD-tree
        takes only the points that left their cell."""
        F, N, _ = points.shape
        flat = points.reshape(-1, 3)
        gap = np.maximum(np.maximum(self.lo - flat, flat - self.hi), 0.0)
        need = (np.einsum("ij,ij->i", gap, gap) <= bound_m * bound_m).reshape(F, N)
        d = np.full((F, N), np.inf)
        if self.scene is not None:
            box = np.all((flat >= self.lo) & (flat <= self.hi), axis=1)
            if box.any():
                occ = self.scene.compute_occupancy(o3d.core.Tensor(flat[box].astype(np.float32))).numpy() > 0.5
                inside = np.zeros(F * N, bool)
                inside[np.flatnonzero(box)[occ]] = True
                inside = inside.reshape(F, N)
                d[inside] = 0.0
                need &= ~inside
        # per hand point, carried from frame to frame: the sample known nearest (-1: none) and a ball (centre
        # ``ref``, radius ``room``) inside that sample's Voronoi cell; while the point stays in the ball the
        # sample stays nearest (motion between frames at 30 Hz is millimetres)
        nearest = np.full(N, -1, np.int64)
        room = np.full(N, -np.inf)
        ref = np.zeros((N, 3))
        frame_of, point_of = np.nonzero(need)
        cuts = np.searchsorted(frame_of, np.arange(1, F))
        for t, sel in enumerate(np.split(point_of, cuts)):
            if not len(sel):
                continue
            x = points[t, sel]
            guess = nearest[sel]
            r, step = room[sel], x - ref[sel]
            kept = (guess >= 0) & (r > 0) & (np.einsum("ij,ij->i", step, step) < r * r)
            test = np.flatnonzero(~kept & (guess >= 0))
            if len(test) and self.cells is not None:
                slack = self.cells.margin(x[test], guess[test])
                kept[test] = slack >= 0
                room[sel[test]], ref[sel[test]] = slack, x[test]
            ask = np.flatnonzero(~kept)
            if len(ask):  # unbounded, so that every point has a nearest sample to carry
                _, iq = self.tree.query(x[ask], k=1, workers=self.query_threads if len(ask) > 4096 else 1)
                nearest[sel[ask]], room[sel[ask]], ref[sel[ask]] = iq, -np.inf, x[ask]
            diff = x - self.samples[nearest[sel]]
            dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            d[t, sel] = np.where(dist <= bound_m, dist, np.inf)
        return d


class VoronoiCells:
    """The Voronoi cells of surface samples as half-spaces from their Delaunay neighbours (object frame):
    ``normal[v, k]`` (unit) and ``offset[v, k]`` of the bisector plane between sample v and its k-th
    neighbour, padded with (0, inf) beyond the sample's ``degree``."""

    WIDTHS = (8, 12, 16, 24, 32)  # neighbours gathered per group of samples of similar degree

    def __init__(self, normal: np.ndarray, offset: np.ndarray, degree: np.ndarray) -> None:
        self.normal, self.offset, self.degree = normal, offset, degree
        widths = np.array([w for w in self.WIDTHS if w < normal.shape[1]] + [normal.shape[1]])
        self.width = widths[np.searchsorted(widths, degree)]

    def margin(self, points: np.ndarray, sample: np.ndarray) -> np.ndarray:
        """Signed distance (M,) of each point (M, 3) to the boundary of its ``sample``'s cell (metres):
        >= 0 inside, so that sample is a nearest one, and stays so while the point moves less than this;
        -inf for a sample left out of the triangulation (a duplicate)."""
        out = np.full(len(points), -np.inf)
        width = self.width[sample]
        for w in np.unique(width):
            rows = np.flatnonzero((width == w) & (self.degree[sample] > 0))
            v = sample[rows]
            slack = self.offset[v, :w] - np.einsum("mkc,mc->mk", self.normal[v, :w], points[rows])
            out[rows] = slack.min(axis=1)
        return out


def voronoi_cells(samples: np.ndarray) -> VoronoiCells | None:
    """The samples' Voronoi cells (None where qhull cannot triangulate them, e.g. fewer than five): point
    p is nearer sample j than sample v iff (s_j - s_v) . p > (|s_j|^2 - |s_v|^2) / 2. Samples that all lie
    on one sphere or in one plane are degenerate inputs; qhull's triangulation of them still holds every
    pair of samples whose cells share a face, which is all the test needs (tests/test_frame_distances.py)."""
    try:
        indptr, nbr = Delaunay(samples, qhull_options="Qbb Qc Qz Q12").vertex_neighbor_vertices
    except (QhullError, ValueError):
        return None
    degree = np.diff(indptr)
    src = np.repeat(np.arange(len(samples)), degree)
    normal = samples[nbr] - samples[src]
    length = np.linalg.norm(normal, axis=1)
    sq = np.einsum("ij,ij->i", samples, samples)
    slot = np.arange(len(nbr)) - np.repeat(indptr[:-1], degree)
    width = max(1, int(degree.max(initial=0)))
    table_n = np.zeros((len(samples), width, 3))
    table_o = np.full((len(samples), width), np.inf)
    table_n[src, slot] = normal / length[:, None]
    table_o[src, slot] = 0.5 * (sq[nbr] - sq[src]) / length
    return VoronoiCells(table_n, table_o, degree)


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
        d[ok] = np.minimum(d[ok], field.frame_distances(local, bound_m))
    d[~valid.all(axis=1)] = np.nan
    return d


def kernel(d: np.ndarray, sigma_m: float) -> np.ndarray:
    """eta = exp(-(d / sigma)^2 / 2); inf -> 0, NaN stays NaN."""
    eta = np.zeros(np.shape(d))
    near = ~np.isinf(d)
    eta[near] = np.exp(-0.5 * np.square(d[near] / sigma_m))
    return eta


def region_means(eta: np.ndarray, region: np.ndarray, n_regions: int) -> np.ndarray:
    """gamma (T, K): mean eta of the hand points of each region (points with region < 0 belong to none)."""
    onehot = np.zeros((len(region), n_regions))
    member = region >= 0
    onehot[np.flatnonzero(member), region[member]] = 1.0
    return (eta @ onehot) / onehot.sum(axis=0)
