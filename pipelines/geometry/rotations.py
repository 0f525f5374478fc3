"""Rotation helpers (radians, right-handed)."""

from __future__ import annotations

import itertools

import numpy as np


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) in radians to a 3x3 rotation matrix."""
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * kx + (1.0 - np.cos(theta)) * kx @ kx


def axis_rotations(axis: int, angles: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) by ``angles`` (...) rad about coordinate axis ``axis`` (0 x, 1 y, 2 z)."""
    c, s = np.cos(angles), np.sin(angles)
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    out = np.zeros(np.shape(angles) + (3, 3))
    out[..., axis, axis] = 1.0
    out[..., i, i], out[..., j, j] = c, c
    out[..., i, j], out[..., j, i] = -s, s
    return out


def proper_signed_permutations() -> list[np.ndarray]:
    """The 24 rotation matrices that map coordinate axes onto signed coordinate axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


def random_rotations(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` rotations drawn uniformly (unit quaternions from a normal distribution)."""
    out = []
    for q in rng.normal(size=(n, 4)):
        w, x, y, z = q / np.linalg.norm(q)
        out.append(
            np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                ]
            )
        )
    return out


def principal_axes(points: np.ndarray) -> np.ndarray:
    """Columns: principal axes of a point set, largest variance first, forming a rotation."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axes = vt.T
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return axes
