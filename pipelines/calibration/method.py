"""Metric-scale calibration of a reconstructed object mesh from RGB-D views (seed App. A.2): the methods
(``fit``, ``obb``, ``seed``) from cleaned views to a scale kappa and a metric mesh."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pipelines.calibration.cleaning import SEED_CLEANING, CleanCloud, CleaningConfig, clean_view
from pipelines.calibration.fit import FitConfig, FitResult, fit_views
from pipelines.calibration.inputs import View
from pipelines.errors import PdxError
from pipelines.geometry.boxes import obb_extents_minimal, obb_extents_pca, sorted_ratios
from pipelines.geometry.mesh import Mesh

METHODS = ("fit", "obb", "seed")


@dataclass(frozen=True)
class CalibrationConfig:
    """How to calibrate.

    method: ``fit`` (default; robust pose-and-scale fit), ``obb`` (cleaned cloud, minimal oriented
        box, trimmed extents, sorted-axis ratios) or ``seed`` (the paper's procedure as written:
        statistical outlier removal, PCA oriented boxes, sorted-axis ratios).
    trim: quantile trimmed from each end of the cloud's extents (``obb``).
    """

    method: str = "fit"
    cleaning: CleaningConfig = field(default_factory=CleaningConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    trim: float = 0.005

    def effective_cleaning(self) -> CleaningConfig:
        """The seed method uses only statistical outlier removal (keeping its neighbours/ratio/min points)."""
        if self.method != "seed":
            return self.cleaning
        c = self.cleaning
        return CleaningConfig(
            **{
                **SEED_CLEANING.__dict__,
                "sor_neighbors": c.sor_neighbors,
                "sor_std_ratio": c.sor_std_ratio,
                "min_points": c.min_points,
            }
        )


@dataclass(frozen=True)
class Calibration:
    """The result: kappa (metres per mesh unit), the metric mesh and per-view diagnostics.

    ratios / extents are the sorted-axis box quantities of the chosen method's cleaned cloud
    (for ``fit`` they are diagnostics only; kappa comes from the fit).
    """

    kappa: float
    method: str
    mesh_m: Mesh
    ratios: np.ndarray
    extents_rgbd: np.ndarray
    extents_mesh: np.ndarray
    view_kappas: np.ndarray
    clouds: list[CleanCloud]
    fit: FitResult | None
    pose_cam_obj: np.ndarray | None
    seconds: float


Progress = Callable[[str], None]


def calibrate(
    mesh: Mesh,
    views: list[View],
    config: CalibrationConfig,
    progress: Progress | None = None,
    view_paths: list[str] | None = None,
) -> Calibration:
    """Estimate the metric scale of ``mesh`` from ``views`` and return the calibrated mesh.

    Several views are fused: the fit shares one scale across all views (each view has its own
    pose); the box methods take the median of the per-view kappa.
    """
    if config.method not in METHODS:
        raise PdxError(f"unknown calibration method '{config.method}' (use {', '.join(METHODS)})")
    say = progress or (lambda _msg: None)
    names = view_paths or [v.name for v in views]
    start = time.perf_counter()
    cleaning = config.effective_cleaning()
    clouds = []
    for view, name in zip(views, names, strict=True):
        cloud = clean_view(view, cleaning)
        if len(cloud.points) < cleaning.min_points:
            raise PdxError(
                f"{name}: only {len(cloud.points)} points left after outlier removal "
                f"(need {cleaning.min_points}; see --min-points)"
            )
        say(f"{name}: {cloud.masked_pixels} mask pixels, {len(cloud.points)} points kept, {len(cloud.removed)} removed")
        clouds.append(cloud)

    if config.method == "seed":
        ext_mesh = obb_extents_pca(mesh.vertices)
        per_view = [obb_extents_pca(c.points) for c in clouds]
    else:
        ext_mesh = obb_extents_minimal(mesh.vertices)
        per_view = [obb_extents_minimal(c.points, config.trim) for c in clouds]
    view_ratios = [sorted_ratios(e, ext_mesh) for e in per_view]
    ratios = np.median(np.stack(view_ratios), axis=0)
    ext_rgbd = np.median(np.stack([np.sort(e) for e in per_view]), axis=0)
    fit = None
    pose = None
    if config.method == "fit":
        say(f"fitting pose and scale ({len(views)} view{'s' if len(views) > 1 else ''})")
        fit_inputs = [dataclasses.replace(v, mask=c.support_mask) for v, c in zip(views, clouds, strict=True)]
        fit = fit_views(mesh, [c.points for c in clouds], fit_inputs, config.fit)
        kappa = fit.kappa
        view_kappas = fit.view_kappas
        pose = fit.pose_cam_obj
    else:
        view_kappas = np.array([float(np.median(r)) for r in view_ratios])
        kappa = float(np.median(view_kappas))
    if not np.isfinite(kappa) or kappa <= 0:
        raise PdxError(f"calibration failed: scale estimate {kappa} is not a positive number")
    mesh_m = Mesh(vertices=mesh.vertices * kappa, faces=mesh.faces)
    return Calibration(
        kappa=kappa,
        method=config.method,
        mesh_m=mesh_m,
        ratios=ratios,
        extents_rgbd=ext_rgbd,
        extents_mesh=np.sort(ext_mesh),
        view_kappas=view_kappas,
        clouds=clouds,
        fit=fit,
        pose_cam_obj=pose,
        seconds=time.perf_counter() - start,
    )
