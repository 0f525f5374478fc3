"""Calibration: analytic cases, robustness to sensor faults, fusion of views, the pose it finds."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pipelines.calibration.calibrated_object import REMOVAL_REASONS
from pipelines.calibration.cleaning import CleaningConfig, clean_view
from pipelines.calibration.inputs import View, load_depth
from pipelines.calibration.method import CalibrationConfig, calibrate
from pipelines.geometry.mesh import Mesh
from pipelines.synthetic.shapes import shape_mesh
from pipelines.synthetic.views import SensorModel, default_intrinsics, random_object_pose, render_view

K = default_intrinsics(320, 240, 300.0)
CLEAN_SENSOR = SensorModel(sigma_m=0.0, sigma_rel=0.0, missing=0.0, outliers=0.0, mask_dilate_px=0)


def _view(mesh_m: Mesh, pose: np.ndarray, sensor: SensorModel, seed: int = 0) -> View:
    v = render_view(mesh_m, pose, K, sensor, np.random.default_rng(seed))
    return View(v.depth_m, v.mask, K)


def _scaled(mesh_m: Mesh, kappa: float) -> Mesh:
    return Mesh(mesh_m.vertices / kappa, mesh_m.faces)


def _face_on(distance: float = 0.45) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = distance
    return T


NO_CLEANING = CleaningConfig(erode_px=0, median_window=0, sor_neighbors=0, cluster=False)


def _plate() -> Mesh:
    plate = shape_mesh("box", 0.16)
    return Mesh(plate.vertices * [1.0, 1.0, 0.1], plate.faces)


@pytest.mark.parametrize("method", ["seed", "obb"])
def test_box_ratio_methods_are_exact_for_a_plate_seen_face_on(method: str) -> None:
    # Sorted ratios: the thin axis is unobserved, but the median picks a well-observed one.
    # On a perfect (noise-free, exact-mask) view the clean-up steps would only eat the boundary.
    plate = _plate()
    config = CalibrationConfig(method=method, cleaning=NO_CLEANING, trim=0.0)
    c = calibrate(_scaled(plate, 0.04), [_view(plate, _face_on(), CLEAN_SENSOR)], config)
    # Pixel centres inside a side of w metres span between w - 2 pitches and w.
    pitch = (0.45 - 0.0028) / K.fx
    assert 0.04 * (1 - 2 * pitch / 0.096) <= c.kappa <= 0.04
    assert c.ratios[0] < 0.01  # the unobserved thin axis


def test_fit_is_exact_for_a_clean_plate() -> None:
    # An exact mask (not a pixel too large) needs no erosion: --erode-px 0.
    plate = _plate()
    config = CalibrationConfig(cleaning=CleaningConfig(erode_px=0))
    c = calibrate(_scaled(plate, 3.0), [_view(plate, _face_on(), CLEAN_SENSOR)], config)
    assert c.kappa == pytest.approx(3.0, rel=0.01)


def test_seed_method_is_fooled_by_boundary_pixels_and_fit_is_not() -> None:
    box = shape_mesh("box", 0.12)
    pose = random_object_pose(np.random.default_rng(4), 0.45)
    view = _view(box, pose, SensorModel(), seed=4)
    seed = calibrate(_scaled(box, 0.5), [view], CalibrationConfig(method="seed"))
    fit = calibrate(_scaled(box, 0.5), [view], CalibrationConfig(method="fit"))
    assert seed.kappa / 0.5 - 1 > 0.3
    assert fit.kappa == pytest.approx(0.5, rel=0.01)


def test_fit_on_a_sphere_any_scale() -> None:
    sphere = shape_mesh("ellipsoid", 0.1)
    sphere = Mesh(sphere.vertices * [1.0, 1 / 0.7, 1 / 0.5], sphere.faces)
    view = _view(sphere, random_object_pose(np.random.default_rng(5), 0.45), SensorModel(), seed=5)
    for kappa in (0.2, 9.0):
        c = calibrate(_scaled(sphere, kappa), [view], CalibrationConfig())
        assert c.kappa == pytest.approx(kappa, rel=0.01)


def test_fit_recovers_the_pose_up_to_symmetry() -> None:
    box = shape_mesh("box", 0.12)
    pose = random_object_pose(np.random.default_rng(6), 0.45)
    c = calibrate(_scaled(box, 0.3), [_view(box, pose, SensorModel(), seed=6)], CalibrationConfig())
    inside = np.random.default_rng(0).uniform(-0.5, 0.5, (4000, 3)) * [0.12, 0.072, 0.042]
    dense = np.concatenate([box.vertices, inside])
    truth = dense @ pose[:3, :3].T + pose[:3, 3]
    fitted_T = c.pose_cam_obj[0]
    fitted = (dense / 0.3 * c.kappa) @ fitted_T[:3, :3].T + fitted_T[:3, 3]
    # Box symmetries map the point set onto itself, so compare the sets (chamfer), not the points.
    chamfer = max(cKDTree(truth).query(fitted)[0].mean(), cKDTree(fitted).query(truth)[0].mean())
    assert chamfer < 0.004


def test_two_views_are_fused() -> None:
    can = shape_mesh("cylinder", 0.12)
    rng = np.random.default_rng(7)
    views = [_view(can, random_object_pose(rng, 0.45), SensorModel(), seed=s) for s in (1, 2)]
    c = calibrate(_scaled(can, 0.7), views, CalibrationConfig())
    assert c.kappa == pytest.approx(0.7, rel=0.01)
    assert c.pose_cam_obj.shape == (2, 4, 4)
    obb = calibrate(_scaled(can, 0.7), views, CalibrationConfig(method="obb"))
    assert obb.kappa == pytest.approx(float(np.median(obb.view_kappas)))


def test_cleaning_removes_background_pixels_of_a_too_large_mask() -> None:
    box = shape_mesh("box", 0.12)
    pose = random_object_pose(np.random.default_rng(8), 0.45)
    view = _view(box, pose, SensorModel(sigma_m=0.0, sigma_rel=0.0, missing=0.0, outliers=0.0, mask_dilate_px=2))
    far = box.vertices @ pose[:3, :3].T + pose[:3, 3]
    zmax = far[:, 2].max()
    raw = clean_view(view, CleaningConfig(erode_px=0, median_window=0, sor_neighbors=0, cluster=False))
    assert (raw.points[:, 2] > zmax + 0.1).any()  # the dilated mask reaches the wall behind
    cleaned = clean_view(view, CleaningConfig(erode_px=2))
    assert (cleaned.points[:, 2] <= zmax + 1e-3).all()
    counts = np.bincount(cleaned.removed_reason, minlength=len(REMOVAL_REASONS))
    assert counts[REMOVAL_REASONS.index("mask-erosion")] > 0
    assert len(cleaned.points) + len(cleaned.removed) == int((view.mask & (view.depth_m > 0)).sum())


def test_depth_quantisation(tmp_path: Path) -> None:
    png = tmp_path / "d.png"
    cv2.imwrite(str(png), np.array([[0, 500], [1000, 2]], np.uint16))
    np.testing.assert_allclose(load_depth(png, 0.001, "nearest"), [[0, 0.5], [1.0, 0.002]])
    np.testing.assert_allclose(load_depth(png, 0.001, "floor"), [[0, 0.5005], [1.0005, 0.0025]])
    np.testing.assert_allclose(load_depth(png, 0.0001, "nearest"), [[0, 0.05], [0.1, 0.0002]])
