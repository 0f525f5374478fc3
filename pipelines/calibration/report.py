"""A picture per view to check a calibration by eye: the fitted mesh outline over the image."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipelines.artifacts import replace_atomic
from pipelines.calibration.inputs import View
from pipelines.calibration.method import Calibration
from pipelines.errors import input_error
from pipelines.geometry.camera import project
from pipelines.geometry.raycast import render_depth

MASK_BGR = (0, 215, 255)  # yellow: the input mask's outline
MESH_BGR = (80, 220, 60)  # green: the fitted metric mesh's outline
POINTS_BGR = (255, 200, 0)  # cyan: points kept for the estimate


def _outline(img: np.ndarray, mask: np.ndarray, colour: tuple[int, int, int]) -> None:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, colour, 1, lineType=cv2.LINE_AA)


def view_overlay(calib: Calibration, view: View, index: int) -> np.ndarray:
    """BGR image: RGB (or a colour-mapped depth) with mask outline, kept points and the fitted outline."""
    if view.rgb is not None:
        img = cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR)
    else:
        d = view.depth_m
        valid = d > 0
        lo, hi = np.percentile(d[valid], [1, 99]) if valid.any() else (0.0, 1.0)
        norm = np.clip((d - lo) / max(hi - lo, 1e-9), 0, 1)
        img = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        img[~valid] = 0
    img = (0.6 * img).astype(np.uint8)
    pts = calib.clouds[index].points
    step = max(1, len(pts) // 3000)
    uv = np.round(project(pts[::step], view.intrinsics)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < img.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < img.shape[0])
    img[uv[inside, 1], uv[inside, 0]] = POINTS_BGR
    _outline(img, view.mask, MASK_BGR)
    if calib.pose_cam_obj is not None:
        T = calib.pose_cam_obj[index]
        v = calib.mesh_m.vertices @ T[:3, :3].T + T[:3, 3]
        _outline(img, np.isfinite(render_depth(v, calib.mesh_m.faces, view.intrinsics)[0]), MESH_BGR)
    text = f"kappa {calib.kappa:.5g} m/unit ({calib.method}), view {index}: {calib.view_kappas[index]:.5g}"
    cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    legend = "yellow: mask  cyan: points kept" + ("  green: fitted mesh" if calib.pose_cam_obj is not None else "")
    cv2.putText(img, legend, (8, img.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def check_report_folder(folder: Path, force: bool) -> None:
    """A report may replace only an earlier report (a folder of view*.png), and only with ``force``."""
    if not folder.exists():
        return
    if not (folder.is_dir() and all(p.name.startswith("view") and p.suffix == ".png" for p in folder.iterdir())):
        raise input_error(folder, "exists and is not a pdx report folder (only view*.png); choose another path")
    if not force:
        raise input_error(folder, "--report: exists; use --force to replace it")


def write_calibration_report(calib: Calibration, views: list[View], folder: Path, force: bool = False) -> list[Path]:
    """Write ``view<i>.png`` for every view into ``folder`` (built aside, renamed into place)."""
    check_report_folder(folder, force)
    folder.parent.mkdir(parents=True, exist_ok=True)
    names = [folder / f"view{i}.png" for i in range(len(views))]

    def build(tmp: Path) -> None:
        tmp.mkdir()
        for i, view in enumerate(views):
            if not cv2.imwrite(str(tmp / names[i].name), view_overlay(calib, view, i)):
                raise input_error(names[i], "could not write the report image")

    replace_atomic(folder, build)
    return names
