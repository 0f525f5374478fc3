"""Test solids of known size (metres), centred on their origin."""

from __future__ import annotations

import numpy as np
import trimesh

from pipelines.geometry.mesh import Mesh

SHAPES = ("box", "cylinder", "cone", "torus", "capsule", "ellipsoid")


def shape_mesh(name: str, size_m: float = 0.1) -> Mesh:
    """A test solid whose largest dimension is about ``size_m`` metres, centred on its origin."""
    s = size_m
    if name == "box":
        tm = trimesh.creation.box(extents=(s, 0.6 * s, 0.35 * s))
    elif name == "cylinder":
        tm = trimesh.creation.cylinder(radius=0.3 * s, height=s, sections=64)
    elif name == "cone":
        tm = trimesh.creation.cone(radius=0.4 * s, height=0.8 * s, sections=64)
        tm.apply_translation((0, 0, -0.4 * s))
    elif name == "torus":
        tm = trimesh.creation.torus(major_radius=0.35 * s, minor_radius=0.15 * s, major_sections=64, minor_sections=32)
    elif name == "capsule":
        tm = trimesh.creation.capsule(height=0.6 * s, radius=0.2 * s, count=(32, 32))
    elif name == "ellipsoid":
        tm = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        tm.apply_scale((0.5 * s, 0.35 * s, 0.25 * s))
    else:
        raise ValueError(f"unknown shape '{name}' (one of {', '.join(SHAPES)})")
    return Mesh(vertices=np.asarray(tm.vertices, np.float64), faces=np.asarray(tm.faces, np.int64))
