"""The ``calibrate`` step: input files -> ``calibrated-object`` artifact (and optionally a mesh file)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipelines.artifacts import (
    CALIBRATED_OBJECT,
    ArtifactWriter,
    file_input,
    plan_output,
    replace_atomic,
)
from pipelines.calibration.calibrated_object import REMOVAL_REASONS, load_calibrated_object
from pipelines.calibration.cleaning import CleaningConfig
from pipelines.calibration.fit import FitConfig
from pipelines.calibration.inputs import MESH_SUFFIXES, load_intrinsics, load_mesh, load_view
from pipelines.calibration.method import METHODS, Calibration, CalibrationConfig, Progress, calibrate
from pipelines.calibration.report import check_report_folder, write_calibration_report
from pipelines.errors import PdxError, input_error
from pipelines.geometry.mesh import Mesh
from pipelines.step_params import INPUT, OUTPUT, param, recipe_params

EXPORT_SUFFIXES = (".obj", ".ply", ".stl", ".glb")


@dataclass(frozen=True)
class CalibrateRequest:
    """Everything the calibrate step is asked to do, declared once (:mod:`pipelines.step_params`: the CLI
    options, the pipeline-file keys and the recipe come from here). Paths are as the user gave them.

    depth[i], mask[i] (and rgb[i] when given) form view i; ``intrinsics`` holds one file for all
    views or one per view.
    """

    mesh: Path = param(
        help="Reconstructed object mesh (OBJ, PLY, STL, GLB), any scale.", relative_to=INPUT, recipe=False
    )
    depth: tuple[Path, ...] = param(
        help="Aligned depth: 16-bit PNG (see --depth-scale) or .npy in metres. Repeat for several views.",
        relative_to=INPUT,
        recipe=False,
    )
    mask: tuple[Path, ...] = param(
        help="Binary object mask PNG (non-zero = object), one per view.", relative_to=INPUT, recipe=False
    )
    intrinsics: tuple[Path, ...] = param(
        help="Camera intrinsics JSON (fx, fy, cx, cy, width, height, or K): one for all views or one per view.",
        relative_to=INPUT,
        recipe=False,
    )
    rgb: tuple[Path, ...] = param(
        (), help="Optional RGB image per view (recorded in the lineage).", relative_to=INPUT, recipe=False
    )
    depth_scale: float = param(0.001, help="Metres per unit of a 16-bit depth PNG.")
    depth_quantisation: str = param(
        "nearest",
        help="How PNG depth was quantised: 'nearest' (rounded, as cameras deliver) or 'floor' "
        "(truncated; adds half a unit back).",
    )
    method: str = param(
        "fit",
        help="'fit' (robust pose+scale fit, default), 'obb' (cleaned minimal box ratios) or 'seed' "
        "(the paper's box ratios as written).",
    )
    trim: float = param(0.005, help="Quantile trimmed off each end of the box extents ('obb').")
    cleaning: CleaningConfig = param(
        default_factory=CleaningConfig, help="Clean-up of the depth views.", key="cleaning"
    )
    fit: FitConfig = param(default_factory=FitConfig, help="The robust fit.", key="fit")
    export_mesh: Path | None = param(
        None, help="Also write the metric mesh (OBJ, PLY, STL, GLB).", relative_to=OUTPUT, recipe=False
    )
    report: Path | None = param(
        None,
        help="Write view<i>.png per view into this folder: the fitted mesh outline over the RGB (or depth), "
        "to check the result by eye.",
        relative_to=OUTPUT,
        recipe=False,
    )

    @property
    def config(self) -> CalibrationConfig:
        return CalibrationConfig(method=self.method, cleaning=self.cleaning, fit=self.fit, trim=self.trim)

    def params(self) -> dict[str, Any]:
        """The full parameters recorded in the artifact (inputs are recorded with digests separately)."""
        return {"views": len(self.depth), **recipe_params(self)}

    def check_shape(self) -> None:
        if not self.depth:
            raise PdxError("--depth: at least one depth image is needed")
        if len(self.mask) != len(self.depth):
            raise PdxError(f"--mask: {len(self.mask)} masks for {len(self.depth)} depth images (give one per view)")
        if len(self.intrinsics) not in (1, len(self.depth)):
            raise PdxError(f"--intrinsics: give one file for all views or one per view, got {len(self.intrinsics)}")
        if self.rgb and len(self.rgb) != len(self.depth):
            raise PdxError(f"--rgb: {len(self.rgb)} images for {len(self.depth)} depth images (give one per view)")
        if self.config.method not in METHODS:
            raise PdxError(f"--method: unknown method '{self.config.method}' (use {', '.join(METHODS)})")


@dataclass(frozen=True)
class StepOutcome:
    path: Path
    up_to_date: bool
    calibration: Calibration | None = None


def _export_mesh(mesh: Mesh, path: Path, force: bool) -> None:
    """Write the metric mesh atomically (temporary sibling, then rename)."""
    if path.exists() and not force:
        raise input_error(path, "exists; use --force to replace it")
    replace_atomic(path, lambda tmp: trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(str(tmp)))


def run_calibrate(
    req: CalibrateRequest, out: Path, force: bool = False, progress: Progress | None = None
) -> StepOutcome:
    """Run the calibrate step; does nothing when ``out`` is up to date (unless ``force``).

    ``req.export_mesh`` also writes the metric mesh as a file; ``req.report`` writes one overlay PNG per
    view into that folder. Both are checked before any work is done.
    """
    req.check_shape()
    export_mesh, report = req.export_mesh, req.report
    if export_mesh is not None and export_mesh.suffix.lower() not in EXPORT_SUFFIXES:
        raise input_error(
            export_mesh, f"--export-mesh: unsupported format '{export_mesh.suffix}' (use {', '.join(EXPORT_SUFFIXES)})"
        )
    if req.mesh.suffix.lower() not in MESH_SUFFIXES:
        raise input_error(req.mesh, f"unsupported mesh format '{req.mesh.suffix}' (use {', '.join(MESH_SUFFIXES)})")
    inputs = [file_input("mesh", req.mesh)]
    for i, d in enumerate(req.depth):
        inputs.append(file_input(f"depth[{i}]", d))
        inputs.append(file_input(f"mask[{i}]", req.mask[i]))
        if req.rgb:
            inputs.append(file_input(f"rgb[{i}]", req.rgb[i]))
    inputs += [file_input(f"intrinsics[{i}]", p) for i, p in enumerate(req.intrinsics)]
    plan = plan_output(out, CALIBRATED_OBJECT, req.params(), inputs, force)
    need_export = export_mesh is not None and (force or not export_mesh.exists())
    need_report = report is not None and (force or not report.exists())
    if plan.up_to_date:
        if need_export:
            _export_mesh(load_calibrated_object(out).mesh_m, export_mesh, force=False)
        if not need_report:
            return StepOutcome(path=out, up_to_date=True)
    else:
        if export_mesh is not None and export_mesh.exists() and not force:
            raise input_error(export_mesh, "--export-mesh: exists; use --force to replace it")
        if report is not None:
            check_report_folder(report, force)

    mesh = load_mesh(req.mesh)
    intrinsics = [load_intrinsics(p) for p in req.intrinsics]
    views = []
    for i, d in enumerate(req.depth):
        k = i if len(intrinsics) > 1 else 0
        views.append(
            load_view(
                d,
                req.mask[i],
                intrinsics[k],
                req.intrinsics[k],
                req.rgb[i] if req.rgb else None,
                req.depth_scale,
                req.depth_quantisation,
            )
        )
    calib = calibrate(mesh, views, req.config, progress, [str(d) for d in req.depth])
    if not plan.up_to_date:
        with ArtifactWriter(plan) as w:
            write_calibration(w, calib, [str(d) for d in req.depth])
        if export_mesh is not None:
            _export_mesh(calib.mesh_m, export_mesh, force=True)
    if report is not None:
        write_calibration_report(calib, views, report, force=True)
    return StepOutcome(path=out, up_to_date=plan.up_to_date, calibration=calib)


def write_calibration(w: ArtifactWriter, calib: Calibration, view_names: list[str]) -> None:
    """Fill a ``calibrated-object`` artifact (layout: docs/artifacts.md)."""
    w.array("vertices", calib.mesh_m.vertices.astype(np.float64), units="m", frame="object")
    w.array("faces", calib.mesh_m.faces.astype(np.int32))
    w.array("ratios", calib.ratios)
    w.array("extents_rgbd", calib.extents_rgbd, units="m")
    w.array("extents_mesh", calib.extents_mesh, units="mesh")
    w.array("views/kappa", calib.view_kappas)
    kept = [c.points for c in calib.clouds]
    removed = [c.removed for c in calib.clouds]
    w.array("views/points_kept", np.concatenate(kept).astype(np.float32), units="m", frame="camera")
    w.array("views/points_kept_view", np.concatenate([np.full(len(p), i, np.uint16) for i, p in enumerate(kept)]))
    w.array(
        "views/points_removed", np.concatenate(removed).astype(np.float32).reshape(-1, 3), units="m", frame="camera"
    )
    w.array("views/points_removed_view", np.concatenate([np.full(len(p), i, np.uint16) for i, p in enumerate(removed)]))
    w.array("views/points_removed_reason", np.concatenate([c.removed_reason for c in calib.clouds]))
    if calib.pose_cam_obj is not None:
        w.array("views/pose_cam_obj", calib.pose_cam_obj, units="m", frame="camera")
    w.group_attrs(
        "views",
        names=view_names,
        removal_reasons=list(REMOVAL_REASONS),
        masked_pixels=[c.masked_pixels for c in calib.clouds],
    )
    attrs: dict[str, Any] = {"kappa": calib.kappa, "method": calib.method}
    if calib.fit is not None:
        attrs["fit_render_score_m"] = calib.fit.render_scores
        attrs["fit_hypotheses"] = calib.fit.hypotheses
    w.attrs(**attrs)
