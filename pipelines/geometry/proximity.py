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
from pipelines.geometry.transforms import moved_by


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


FAR = -2  # the carried "nearest sample" of a point found beyond the bound
GROUP_FRAMES = 4  # frames per step of :meth:`ObjectField.frame_distances` (measured, docs/dataset.md)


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

    def frame_distances(
        self, points: np.ndarray, bound_m: float, candidates: np.ndarray | None = None, group: int = GROUP_FRAMES
    ) -> np.ndarray:
        """Distance (F, N) of object-frame points (F, N, 3), frames in time order, to the surface samples;
        inf beyond ``bound_m``, 0 inside. Only ``candidates`` (F, N; default all) are looked at: the others
        are inf, and their coordinates may be anything (culled by the caller).

        Points farther than the bound from the mesh's bounding box cannot be within it of any sample and
        points inside the mesh are at 0: neither is searched (exact culls). Each of the others keeps the
        sample found nearest in an earlier frame while it stays inside a ball known to lie in that sample's
        Voronoi cell, else is tested against the cell (:meth:`VoronoiCells.margin`, exact); the KD-tree
        takes only the points that left their cell. Frames are taken ``group`` at a time, each group
        starting from what the one before it found (fewer, larger array operations)."""
        F, N, _ = points.shape
        idx = np.arange(F * N) if candidates is None else np.flatnonzero(candidates)
        x = points.reshape(-1, 3)[idx]
        gap2, box = np.zeros(len(x)), np.ones(len(x), bool)
        for k in range(3):  # coordinate by coordinate: long inner loops (a (3,) broadcast makes them 3 long)
            below, above = self.lo[k] - x[:, k], x[:, k] - self.hi[k]
            gap = np.maximum(np.maximum(below, above), 0.0)
            gap2 += gap * gap
            box &= gap == 0.0
        keep = gap2 <= bound_m * bound_m
        d = np.full(F * N, np.inf)
        if self.scene is not None and box.any():
            test = np.flatnonzero(box)
            inside = test[self.scene.compute_occupancy(o3d.core.Tensor(x[test].astype(np.float32))).numpy() > 0.5]
            d[idx[inside]] = 0.0
            keep[inside] = False
        idx, x = idx[keep], x[keep]
        # per hand point, carried from group to group: the sample known nearest (-1: none) and a ball
        # (centre ``ref``, radius ``room``) inside that sample's Voronoi cell; while the point stays in the
        # ball the sample stays nearest (motion between frames at 30 Hz is millimetres); or FAR: no sample
        # within the bound while the point stays in a ball of its distance less the bound
        nearest = np.full(N, -1, np.int64)
        room = np.full(N, -np.inf)
        ref = np.zeros((N, 3))
        cuts = np.searchsorted(idx, np.arange(group, F, group) * N)
        for sel, xs in zip(np.split(idx, cuts), np.split(x, cuts), strict=True):
            if not len(sel):
                continue
            point = sel % N
            guess, r = nearest[point], room[point]
            step = xs - ref[point]
            kept = (r > 0) & (np.einsum("ij,ij->i", step, step) < r * r)
            r, centre = r.copy(), ref[point]
            test = np.flatnonzero(~kept & (guess >= 0))
            if len(test) and self.cells is not None:
                slack = self.cells.margin(xs[test], guess[test])
                kept[test] = slack >= 0
                r[test], centre[test] = slack, xs[test]
            ask = np.flatnonzero(~kept)
            if len(ask):
                workers = self.query_threads if len(ask) > 4096 else 1
                dq, iq = self.tree.query(xs[ask], k=1, workers=workers)
                far = dq > bound_m
                guess[ask] = np.where(far, FAR, iq)
                r[ask], centre[ask] = np.where(far, dq - bound_m, -np.inf), xs[ask]
            diff = xs - self.samples[np.maximum(guess, 0)]
            dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            d[sel] = np.where((dist <= bound_m) & (guess >= 0), dist, np.inf)
            # the state of the points of the group's last frame (each point once); the others keep theirs
            last = slice(np.searchsorted(sel, sel[-1] - sel[-1] % N), None)
            nearest[point[last]], room[point[last]], ref[point[last]] = guess[last], r[last], centre[last]
        return d.reshape(F, N)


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


def link_runs(link: np.ndarray) -> list[tuple[int, int]]:
    """The runs [a, b) of equal link index in ``link`` (N,) (each link's samples are one run)."""
    starts = np.flatnonzero(np.r_[True, link[1:] != link[:-1]])
    return list(zip(starts.tolist(), np.r_[starts[1:], len(link)].tolist(), strict=True))


def moved_points(link_T: np.ndarray, link: np.ndarray, points: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Samples ``points`` (N, 3), each in the frame of its ``link`` (N,), moved by the link poses ``link_T``
    (T, L, 4, 4): (T, N, 3), computed in float64 and written to ``out`` when given (a float32 cloud)."""
    out = np.empty((len(link_T), len(points), 3)) if out is None else out
    for a, b in link_runs(link):
        out[:, a:b] = moved_by(points[a:b], link_T[:, link[a]])
    return out


def hand_distances(
    link_T: np.ndarray,
    link: np.ndarray,
    points: np.ndarray,
    poses: np.ndarray,
    valid: np.ndarray,
    fields: list[ObjectField],
    bound_m: float,
) -> np.ndarray:
    """Effective distance (T, N) of hand samples to the nearest object (inf beyond the bound): ``points``
    (N, 3) in the frames of their ``link`` (N,), whose poses ``link_T`` (T, L, 4, 4) are in the base frame;
    object poses ``poses`` (T, O, 4, 4), base frame.

    A link whose samples' bounding sphere stays farther than the bound from an object's bounding box in a
    frame cannot come within it: its samples are not moved into that object's frame nor searched (an
    exact cull). Frames whose pose of any object is invalid get NaN (proximity is unknown there)."""
    T, N = len(link_T), len(points)
    runs = link_runs(link)
    centre = np.stack([(points[a:b].min(axis=0) + points[a:b].max(axis=0)) / 2 for a, b in runs])
    radius = np.array([np.linalg.norm(points[a:b] - c, axis=1).max() for (a, b), c in zip(runs, centre, strict=True)])
    run_link = link[[a for a, _ in runs]]
    d = np.full((T, N), np.inf)
    for o, field in enumerate(fields):
        ok = np.flatnonzero(valid[:, o])
        if not len(ok):
            continue
        inv = np.linalg.inv(poses[ok, o])  # base -> object frame
        obj_T = np.matmul(inv[:, None], link_T[ok][:, run_link])  # (F, R, 4, 4): each run's link in the object frame
        c = np.einsum("frij,rj->fri", obj_T[..., :3, :3], centre) + obj_T[..., :3, 3]
        gap = np.maximum(np.maximum(field.lo - c, c - field.hi), 0.0)
        near = np.einsum("fri,fri->fr", gap, gap) <= np.square(radius + bound_m)
        local = np.empty((len(ok), N, 3))
        candidates = np.zeros((len(ok), N), bool)
        for r, (a, b) in enumerate(runs):
            f = np.flatnonzero(near[:, r])
            if len(f):
                local[f, a:b] = moved_by(points[a:b], obj_T[f, r])
                candidates[f, a:b] = True
        d[ok] = np.minimum(d[ok], field.frame_distances(local, bound_m, candidates))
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
