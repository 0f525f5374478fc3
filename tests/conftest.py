"""Shared test helpers: small synthetic views written to disk, a CLI runner."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from pdx_cli.main import app
from pipelines.geometry.mesh import Mesh
from pipelines.synthetic import SensorModel, default_intrinsics, random_object_pose, render_view, shape_mesh

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"


def write_view_files(folder: Path, shape: str = "box", kappa: float = 0.25, seed: int = 3,
                     sensor: SensorModel | None = None, size_m: float = 0.12) -> dict[str, Path]:
    """Render a view of a test shape and write mesh (at scale 1/kappa), depth PNG, mask, intrinsics."""
    rng = np.random.default_rng(seed)
    mesh = shape_mesh(shape, size_m)
    K = default_intrinsics(320, 240, 300.0)
    view = render_view(mesh, random_object_pose(rng, 0.45), K, sensor or SensorModel(), rng)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {
        "mesh": folder / "mesh.obj",
        "depth": folder / "depth.png",
        "mask": folder / "mask.png",
        "intrinsics": folder / "K.json",
        "rgb": folder / "rgb.png",
    }
    trimesh.Trimesh(mesh.vertices / kappa, mesh.faces, process=False).export(str(paths["mesh"]))
    cv2.imwrite(str(paths["depth"]), np.round(view.depth_m * 1000).astype(np.uint16))
    cv2.imwrite(str(paths["mask"]), view.mask.astype(np.uint8) * 255)
    cv2.imwrite(str(paths["rgb"]), view.rgb)
    paths["intrinsics"].write_text(json.dumps(K.to_json()))
    return paths


def calibrate_args(p: dict[str, Path], out: Path, *extra: str) -> list[str]:
    return ["calibrate", "--mesh", str(p["mesh"]), "--depth", str(p["depth"]), "--mask", str(p["mask"]),
            "--intrinsics", str(p["intrinsics"]), "-o", str(out), *extra]


@pytest.fixture()
def cli():
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, list(args), catch_exceptions=False)

    return invoke


@pytest.fixture()
def box_view(tmp_path: Path) -> dict[str, Path]:
    return write_view_files(tmp_path / "box")


def unit_cube() -> Mesh:
    tm = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return Mesh(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64))


@pytest.fixture(scope="session")
def chain_outputs(tmp_path_factory) -> Path:
    """The sample pipeline run once per test session (calibrate, ingest, build-dataset, viz)."""
    out = tmp_path_factory.mktemp("chain")
    r = CliRunner().invoke(app, ["run", str(SAMPLE / "pipeline.toml"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out
