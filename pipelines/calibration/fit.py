"""Robust pose-and-scale fit of a mesh to masked depth views (the default calibration method).

The posed mesh is ``x = s R v' + t`` in the camera frame (metres), where ``v'`` are the mesh
vertices centred on their bounding box and divided by its largest side ``L``; the metric scale of
the mesh is then ``kappa = s / L``. Two terms are minimised with a robust (soft-L1) loss:

- data: every observed point lies on the surface — the signed distance of the point to the
  posed mesh, in units of the depth noise ``sigma``;
- silhouette: every projected mesh sample falls inside the (eroded) mask — the pixel distance
  from the projection to the nearest mask pixel centre beyond ``slack_px``. A pixel is in the mask
  when its centre ray hits, so the true outline lies 0 to 1 px past the last mask pixel centre,
  0.5 px on average. The term is one-sided and the fit settles at its bound, so the default slack
  is that average (0.5 px; 1 px, the strict bound, measured +0.5 % more scale bias).

A final polish of all views together uses exact signed distances (the grid rounds edges).
The fit starts from several orientations (the 24 signed permutations aligning the principal axes
of cloud and mesh, plus random ones), refines the most promising, and keeps the hypothesis whose
ray-cast depth render best matches the observed depth and mask.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import trimesh
from scipy.ndimage import map_coordinates
from scipy.optimize import least_squares

from pipelines.calibration.inputs import View
from pipelines.geometry.mesh import Mesh
from pipelines.geometry.raycast import cast_pixels, mesh_scene
from pipelines.geometry.rotations import (
    principal_axes,
    proper_signed_permutations,
    random_rotations,
    rotvec_to_matrix,
)
from pipelines.step_params import param


@dataclass(frozen=True)
class FitConfig:
    """Settings of the robust fit. Point counts are per view."""

    random_orientations: int = param(16, help="Random start orientations of the coarse search.", on_cli=False)
    coarse_points: int = param(500, help="Cloud points used by the coarse stage.", on_cli=False)
    coarse_samples: int = param(250, help="Mesh samples of the coarse stage.", on_cli=False)
    coarse_iterations: int = param(25, help="Iterations of the coarse stage.", on_cli=False)
    refine_top: int = param(4, help="Best coarse hypotheses that are refined.", on_cli=False)
    fine_points: int = param(3000, help="Cloud points used by the fine stage.", on_cli=False)
    fine_samples: int = param(1500, help="Mesh samples of the fine stage.", on_cli=False)
    fine_iterations: int = param(100, help="Iterations of the fine stage.", on_cli=False)
    polish_points: int = param(1500, help="Cloud points used by the final polish.", on_cli=False)
    polish_iterations: int = param(20, help="Iterations of the final polish.", on_cli=False)
    sdf_resolution: int = param(56, help="Voxels per side of the mesh's signed-distance grid.", on_cli=False)
    slack_px: float = param(0.5, help="Silhouette slack, pixels.", on_cli=False)
    sigma_m: float = param(
        0.001, help="Depth noise floor, metres (the larger of this and sigma_rel's is used).", on_cli=False
    )
    sigma_rel: float = param(0.002, help="Depth noise as a share of the median depth.", on_cli=False)
    seed: int = param(0, help="Random seed of the fit (hypotheses, subsampling).")


@dataclass(frozen=True)
class Pose:
    """Posed normalised mesh in the camera frame: ``x = exp(log_s) R v' + t`` (metres)."""

    R: np.ndarray
    t: np.ndarray
    log_s: float


class MeshModel:
    """A mesh prepared for fitting: normalisation, signed-distance grid and surface samples."""

    def __init__(self, mesh: Mesh, resolution: int, n_samples: int, rng: np.random.Generator) -> None:
        lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
        self.centre = (lo + hi) / 2
        self.size = float((hi - lo).max())
        self.vertices = (mesh.vertices - self.centre) / self.size
        self.faces = mesh.faces
        tm = trimesh.Trimesh(self.vertices, self.faces, process=False)
        self.watertight = bool(tm.is_watertight)
        samples, _ = trimesh.sample.sample_surface(tm, n_samples, seed=int(rng.integers(2**31)))
        self.samples = np.asarray(samples, dtype=np.float64)
        self._scene = mesh_scene(self.vertices, self.faces)
        half = (self.vertices.max(axis=0) - self.vertices.min(axis=0)) / 2 + 0.15
        self.grid_lo = -half
        self.grid_step = 2 * half / (resolution - 1)
        axes = [np.linspace(-h, h, resolution) for h in half]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
        query = o3d.core.Tensor(grid)
        # An open mesh has no inside: unsigned distance then.
        distance = self._scene.compute_signed_distance if self.watertight else self._scene.compute_distance
        values = distance(query)
        self.grid = values.numpy().reshape((resolution,) * 3).astype(np.float64)

    def sdf_exact(self, y: np.ndarray) -> np.ndarray:
        """Exact signed distance (normalised units) of points ``y`` (N, 3) to the mesh (slower)."""
        distance = self._scene.compute_signed_distance if self.watertight else self._scene.compute_distance
        return distance(o3d.core.Tensor(y.astype(np.float32))).numpy().astype(np.float64)

    def sdf(self, y: np.ndarray) -> np.ndarray:
        """Signed distance (normalised units) of points ``y`` (N, 3) in the normalised mesh frame,
        interpolated in the grid (fast; edges are rounded by about a cell).

        Outside the grid the value at the nearest grid point plus the distance to it."""
        idx = (y - self.grid_lo) / self.grid_step
        hi = np.array(self.grid.shape) - 1
        clamped = np.clip(idx, 0, hi)
        value = map_coordinates(self.grid, clamped.T, order=1, mode="nearest")
        outside = np.linalg.norm((idx - clamped) * self.grid_step, axis=1)
        return value + outside

    def posed_scene(self, pose: Pose) -> o3d.t.geometry.RaycastingScene:
        """A ray-casting scene of the posed mesh (camera frame, metres)."""
        return mesh_scene(np.exp(pose.log_s) * self.vertices @ pose.R.T + pose.t, self.faces)


@dataclass
class ViewTerms:
    """What the residuals of one view need: observed points, mask distance field, intrinsics."""

    points: np.ndarray
    dist_out: np.ndarray
    view: View
    sigma: float

    @classmethod
    def build(cls, points: np.ndarray, view: View, n: int, rng: np.random.Generator, cfg: FitConfig) -> ViewTerms:
        pick = rng.choice(len(points), size=min(n, len(points)), replace=False)
        dist_out = cv2.distanceTransform((~view.mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        sigma = max(cfg.sigma_m, cfg.sigma_rel * float(np.median(points[:, 2])))
        return cls(points=points[np.sort(pick)], dist_out=dist_out.astype(np.float64), view=view, sigma=sigma)

    def residuals(
        self,
        R: np.ndarray,
        t: np.ndarray,
        log_s: float,
        sdf: Callable[[np.ndarray], np.ndarray],
        samples: np.ndarray,
        slack_px: float,
    ) -> np.ndarray:
        s = np.exp(log_s)
        y = (self.points - t) @ R / s
        r_data = s * sdf(y) / self.sigma
        x = s * samples @ R.T + t
        K = self.view.intrinsics
        z = np.maximum(x[:, 2], 1e-6)
        u = K.fx * x[:, 0] / z + K.cx
        v = K.fy * x[:, 1] / z + K.cy
        h, w = self.dist_out.shape
        uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
        d = map_coordinates(self.dist_out, np.stack([vc, uc]), order=1, mode="nearest")
        d = d + np.hypot(u - uc, v - vc) + np.where(x[:, 2] > 1e-6, 0.0, 1e3)
        r_sil = np.maximum(d - slack_px, 0.0)
        return np.concatenate([r_data, r_sil])


def _initial_poses(points: np.ndarray, model: MeshModel, cfg: FitConfig, rng: np.random.Generator) -> list[Pose]:
    """Starting hypotheses: principal axes aligned by each signed permutation, and random turns."""
    axes_c = principal_axes(points)
    axes_m = principal_axes(model.samples)
    ext_c = np.ptp((points - points.mean(0)) @ axes_c, axis=0)
    ext_m = np.ptp(model.samples @ axes_m, axis=0)
    s0 = float(np.sqrt(ext_c[0] * ext_c[1] / (ext_m[0] * ext_m[1])))
    centroid = points.mean(axis=0)
    ray = centroid / np.linalg.norm(centroid)
    rotations = [axes_c @ p @ axes_m.T for p in proper_signed_permutations()]
    rotations += random_rotations(cfg.random_orientations, rng)
    poses = []
    for R in rotations:
        depth_extent = s0 * np.ptp(model.samples @ R.T @ ray)
        poses.append(Pose(R=R, t=centroid + ray * depth_extent / 4, log_s=float(np.log(s0))))
    return poses


def _optimise(
    poses: list[Pose],
    terms: list[ViewTerms],
    sdf: Callable[[np.ndarray], np.ndarray],
    samples: np.ndarray,
    iterations: int,
    slack_px: float,
) -> tuple[list[Pose], float]:
    """Least-squares refinement of per-view poses with one shared scale; returns poses and cost."""
    base = [p.R for p in poses]
    x0 = [float(np.mean([p.log_s for p in poses]))]
    for p in poses:
        x0 += [0.0, 0.0, 0.0, *p.t]

    def unpack(x: np.ndarray) -> list[Pose]:
        out = []
        for i, R0 in enumerate(base):
            w = x[1 + 6 * i : 4 + 6 * i]
            t = x[4 + 6 * i : 7 + 6 * i]
            out.append(Pose(R=rotvec_to_matrix(w) @ R0, t=t, log_s=float(x[0])))
        return out

    def fun(x: np.ndarray) -> np.ndarray:
        return np.concatenate(
            [tm.residuals(p.R, p.t, p.log_s, sdf, samples, slack_px) for tm, p in zip(terms, unpack(x), strict=True)]
        )

    res = least_squares(
        fun,
        np.asarray(x0, dtype=np.float64),
        loss="soft_l1",
        f_scale=1.0,
        method="trf",
        x_scale="jac",
        max_nfev=iterations,
    )
    return unpack(res.x), float(res.cost)


def render_score(model: MeshModel, pose: Pose, view: View, sigma: float, stride: int = 1) -> float:
    """Mean per-pixel disagreement of the posed mesh's depth render with the observed view.

    Over pixels in the mask or hit by the render (inside the mask's box, grown by 20 %): where
    both have depth, ``min(|d_render - d_obs|, tau)``; where only one has the object, ``tau``
    (tau = 10 sigma). Pixels in the mask without valid depth count only if the render misses them.
    """
    tau = 10.0 * sigma
    vs, us = np.nonzero(view.mask)
    h, w = view.mask.shape
    mv, mu = int(0.2 * (np.ptp(vs) + 1)) + 2, int(0.2 * (np.ptp(us) + 1)) + 2
    v0, v1 = max(0, vs.min() - mv), min(h, vs.max() + mv + 1)
    u0, u1 = max(0, us.min() - mu), min(w, us.max() + mu + 1)
    vv, uu = np.mgrid[v0:v1:stride, u0:u1:stride]
    uu, vv = uu.ravel(), vv.ravel()
    d_render, _ = cast_pixels(model.posed_scene(pose), view.intrinsics, uu, vv)
    hit = np.isfinite(d_render)
    in_mask = view.mask[vv, uu]
    d_obs = view.depth_m[vv, uu]
    has_depth = in_mask & (d_obs > 0)
    err = np.zeros(len(uu))
    both = hit & has_depth
    err[both] = np.minimum(np.abs(d_render[both] - d_obs[both]), tau)
    err[hit ^ in_mask] = tau
    counted = hit | has_depth
    return float(err[counted].sum() / max(1, counted.sum()))


@dataclass(frozen=True)
class FitResult:
    """Fitted per-view poses with their shared scale, the fit cost and each view's render score.

    view_kappas: each view's own kappa, fitted alone before the joint polish.

    pose_cam_obj: (V, 4, 4) pose of the metric mesh (its own frame, scaled by kappa) in each camera.
    """

    poses: list[Pose]
    pose_cam_obj: np.ndarray
    kappa: float
    cost: float
    render_scores: list[float]
    hypotheses: int
    view_kappas: np.ndarray


def _metric_pose(model: MeshModel, p: Pose) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = p.R
    T[:3, 3] = p.t - np.exp(p.log_s) * p.R @ (model.centre / model.size)
    return T


def fit_views(mesh: Mesh, clouds: list[np.ndarray], views: list[View], cfg: FitConfig) -> FitResult:
    """Fit pose per view and one scale over all views; ``clouds`` are the cleaned points per view."""
    rng = np.random.default_rng(cfg.seed)
    model = MeshModel(mesh, cfg.sdf_resolution, cfg.fine_samples, rng)
    coarse_samples = model.samples[: cfg.coarse_samples]
    best: list[Pose] = []
    hypotheses = 0
    for points, view in zip(clouds, views, strict=True):
        coarse = ViewTerms.build(points, view, cfg.coarse_points, rng, cfg)
        fine = ViewTerms.build(points, view, cfg.fine_points, rng, cfg)
        starts = _initial_poses(points, model, cfg, rng)
        hypotheses += len(starts)
        scored = []
        for start in starts:
            (pose,), _ = _optimise([start], [coarse], model.sdf, coarse_samples, cfg.coarse_iterations, cfg.slack_px)
            scored.append((render_score(model, pose, view, coarse.sigma, stride=2), pose))
        scored.sort(key=lambda sp: sp[0])
        refined = []
        for _, pose in scored[: cfg.refine_top]:
            (pose,), _ = _optimise([pose], [fine], model.sdf, model.samples, cfg.fine_iterations, cfg.slack_px)
            refined.append((render_score(model, pose, view, fine.sigma), pose))
        best.append(min(refined, key=lambda sp: sp[0])[1])
    view_kappas = np.array([np.exp(p.log_s) / model.size for p in best])
    # Polish all views together (one shared scale) with exact distances: the grid rounds edges.
    terms = [ViewTerms.build(p, v, cfg.polish_points, rng, cfg) for p, v in zip(clouds, views, strict=True)]
    best, cost = _optimise(best, terms, model.sdf_exact, model.samples, cfg.polish_iterations, cfg.slack_px)
    scores = [render_score(model, p, v, t.sigma) for p, v, t in zip(best, views, terms, strict=True)]
    return FitResult(
        poses=best,
        pose_cam_obj=np.stack([_metric_pose(model, p) for p in best]),
        kappa=float(np.exp(best[0].log_s) / model.size),
        cost=cost,
        render_scores=scores,
        hypotheses=hypotheses,
        view_kappas=view_kappas,
    )
