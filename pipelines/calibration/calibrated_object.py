"""The ``calibrated-object`` artifact's reading and its simulator-geometry writer (layout: docs/artifacts.md).

Kept apart from the calibration methods so that the readers of the artifact (build-dataset, the closed
loop) import neither open3d nor trimesh."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.artifacts import CALIBRATED_OBJECT, Artifact, ArtifactWriter, open_artifact
from pipelines.geometry.mesh import Mesh

# Why a pixel was dropped; stored with the removed points in the artifact.
REMOVAL_REASONS = ("mask-erosion", "neighbourhood-median", "statistical-outlier", "minor-cluster")

KNOWN_GEOMETRY = "known-geometry"


def write_known_geometry(w: ArtifactWriter, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Fill a ``calibrated-object`` artifact from a mesh already in metres (a simulator's own geometry):
    κ = 1, method ``known-geometry``, no views."""
    extents = np.sort(vertices.max(axis=0) - vertices.min(axis=0))
    w.array("vertices", vertices.astype(np.float64), units="m", frame="object")
    w.array("faces", faces.astype(np.int32))
    w.array("ratios", np.ones(3))
    w.array("extents_rgbd", extents, units="m")
    w.array("extents_mesh", extents, units="mesh")
    w.array("views/kappa", np.zeros(0))
    w.array("views/points_kept", np.zeros((0, 3), np.float32), units="m", frame="camera")
    w.array("views/points_kept_view", np.zeros(0, np.uint16))
    w.array("views/points_removed", np.zeros((0, 3), np.float32), units="m", frame="camera")
    w.array("views/points_removed_view", np.zeros(0, np.uint16))
    w.array("views/points_removed_reason", np.zeros(0, np.uint8))
    w.group_attrs("views", names=[], removal_reasons=list(REMOVAL_REASONS), masked_pixels=[])
    w.attrs(kappa=1.0, method=KNOWN_GEOMETRY)


@dataclass(frozen=True)
class CalibratedObject:
    """A metric object mesh read from a ``calibrated-object`` artifact."""

    mesh_m: Mesh
    kappa: float
    artifact: Artifact


def load_calibrated_object(path: Path | str) -> CalibratedObject:
    """Open a ``calibrated-object`` artifact (kind and version checked) and read its mesh."""
    art = open_artifact(path, CALIBRATED_OBJECT)
    mesh = Mesh(
        vertices=np.asarray(art.array("vertices")[...], np.float64), faces=np.asarray(art.array("faces")[...], np.int64)
    )
    return CalibratedObject(mesh_m=mesh, kappa=float(art.attrs["kappa"]), artifact=art)
