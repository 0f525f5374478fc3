"""Analytic cases for the camera, rotation and box maths."""

from __future__ import annotations

import numpy as np
import pytest

from pipelines.geometry.boxes import obb_extents_minimal, obb_extents_pca, sorted_ratios
from pipelines.geometry.camera import Intrinsics, backproject, project
from pipelines.geometry.rotations import principal_axes, proper_signed_permutations, rotvec_to_matrix

K = Intrinsics(500.0, 400.0, 100.0, 80.0, 200, 160)


def test_backproject_known_pixel() -> None:
    depth = np.zeros((160, 200))
    depth[80, 150] = 2.0  # 50 px right of the principal point, 2 m away
    mask = np.ones_like(depth, bool)
    np.testing.assert_allclose(backproject(depth, mask, K), [[50 * 2.0 / 500.0, 0.0, 2.0]])


def test_project_inverts_backproject() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 2.0, size=(160, 200))
    mask = rng.random((160, 200)) > 0.5
    pts = backproject(depth, mask, K)
    v, u = np.nonzero(mask)
    np.testing.assert_allclose(project(pts, K), np.stack([u, v], 1), atol=1e-9)


def test_backproject_ignores_missing_and_unmasked() -> None:
    depth = np.array([[1.0, 0.0], [np.nan, 1.0]])
    mask = np.array([[True, True], [True, False]])
    assert len(backproject(depth, mask, Intrinsics(1, 1, 0, 0, 2, 2))) == 1


def test_signed_permutations_are_the_24_proper_ones() -> None:
    mats = proper_signed_permutations()
    assert len(mats) == 24
    assert len({m.tobytes() for m in mats}) == 24
    for m in mats:
        np.testing.assert_allclose(m @ m.T, np.eye(3))
        assert np.isclose(np.linalg.det(m), 1.0)


def test_rotvec_quarter_turn_about_z() -> None:
    R = rotvec_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(rotvec_to_matrix(np.zeros(3)), np.eye(3))


def test_principal_axes_of_an_elongated_cloud() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2000, 3)) * [5.0, 2.0, 0.5]
    axes = principal_axes(pts)
    assert abs(axes[0, 0]) > 0.99 and abs(axes[1, 1]) > 0.99
    assert np.isclose(np.linalg.det(axes), 1.0)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_box_extents_of_a_rotated_box_at_any_scale(scale: float) -> None:
    rng = np.random.default_rng(2)
    pts = (rng.uniform(-0.5, 0.5, size=(5000, 3)) * [4.0, 2.0, 1.0]) * scale
    corners = np.array([[x, y, z] for x in (-2, 2) for y in (-1, 1) for z in (-0.5, 0.5)]) * scale
    pts = np.concatenate([pts, corners]) @ rotvec_to_matrix(np.array([0.3, -0.5, 0.8])).T + 7.0 * scale
    np.testing.assert_allclose(np.sort(obb_extents_minimal(pts)), np.array([1.0, 2.0, 4.0]) * scale, rtol=1e-3)
    np.testing.assert_allclose(np.sort(obb_extents_pca(pts)), np.array([1.0, 2.0, 4.0]) * scale, rtol=2e-2)
    np.testing.assert_allclose(
        np.sort(obb_extents_minimal(pts, trim=0.01)), np.array([0.98, 1.96, 3.92]) * scale, rtol=2e-2
    )


def test_sorted_ratios_pair_axes_by_size() -> None:
    np.testing.assert_allclose(sorted_ratios(np.array([3.0, 1.0, 2.0]), np.array([20.0, 30.0, 10.0])), [0.1] * 3)


def test_box_extents_of_a_planar_cloud() -> None:
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-2, 2, 3000), rng.uniform(-1, 1, 3000), np.zeros(3000)])
    pts = np.concatenate([pts, [[-2, -1, 0], [2, 1, 0], [-2, 1, 0], [2, -1, 0]]])
    pts = pts @ rotvec_to_matrix(np.array([0.4, 0.2, -0.7])).T
    np.testing.assert_allclose(np.sort(obb_extents_minimal(pts)), [0.0, 2.0, 4.0], atol=1e-3)
    np.testing.assert_allclose(np.sort(obb_extents_pca(pts)), [0.0, 2.0, 4.0], atol=2e-2)
