"""Write sample_data/ deterministically: python scripts/make_sample_data.py [--out sample_data].

Today it holds one object for calibration: a can-shaped mesh at the wrong scale (normalised to a
largest side of 1, as single-image reconstructions come), one depth + mask + RGB view rendered
from the true-scale object with realistic sensor faults, the camera intrinsics, the true kappa in
truth.json, and pipeline.toml for ``pdx run``. Running it again rewrites identical files.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from pipelines.calibration.inputs import Mesh
from pipelines.synthetic import SensorModel, default_intrinsics, render_view

SEED = 20261212
CAN_RADIUS_M = 0.033
CAN_HEIGHT_M = 0.122
DEPTH_SCALE = 0.001

PIPELINE = """\
# pdx pipeline for the sample data (`pdx run sample_data/pipeline.toml --out runs/sample`).
# Input paths are relative to this file; outputs are relative to --out.

[calibrate]
output = "object.zarr"
export_mesh = "object_metric.obj"
report = "calibration_report"
mesh = "object/mesh.obj"
depth = ["object/view0/depth.png"]
mask = ["object/view0/mask.png"]
rgb = ["object/view0/rgb.png"]
intrinsics = ["object/intrinsics.json"]
depth_scale = 0.001
depth_quantisation = "nearest"
method = "fit"
"""


def can_mesh() -> Mesh:
    """A closed cylinder ('can') in metres, its axis along z, centred on its origin."""
    tm = trimesh.creation.cylinder(radius=CAN_RADIUS_M, height=CAN_HEIGHT_M, sections=48)
    return Mesh(vertices=np.asarray(tm.vertices, np.float64), faces=np.asarray(tm.faces, np.int64))


def pose_cam_can() -> np.ndarray:
    """The can stands on a table seen from above and in front: tilted 35 degrees, 0.5 m away."""
    a = np.deg2rad(-125.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (0.02, 0.01, 0.5)
    return T


def write(out: Path) -> dict[str, float]:
    rng = np.random.default_rng(SEED)
    true_mesh = can_mesh()
    kappa = float(np.ptp(true_mesh.vertices, axis=0).max())  # the reconstruction has a largest side of 1
    K = default_intrinsics()
    view = render_view(true_mesh, pose_cam_can(), K, SensorModel(), rng)

    obj = out / "object"
    (obj / "view0").mkdir(parents=True, exist_ok=True)
    recon = trimesh.Trimesh(true_mesh.vertices / kappa, true_mesh.faces, process=False)
    (obj / "mesh.obj").write_text(trimesh.exchange.obj.export_obj(recon, include_normals=False,
                                                                  include_texture=False, header=None))
    depth_units = np.clip(np.round(view.depth_m / DEPTH_SCALE), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(obj / "view0" / "depth.png"), depth_units)
    cv2.imwrite(str(obj / "view0" / "mask.png"), view.mask.astype(np.uint8) * 255)
    cv2.imwrite(str(obj / "view0" / "rgb.png"), cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
    (obj / "intrinsics.json").write_text(json.dumps(K.to_json(), indent=2) + "\n")
    truth = {"kappa": kappa, "depth_scale": DEPTH_SCALE, "seed": SEED}
    (obj / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    (out / "pipeline.toml").write_text(PIPELINE)
    return truth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "sample_data")
    args = parser.parse_args()
    truth = write(args.out)
    print(f"wrote {args.out} (true kappa {truth['kappa']:.6g} m per mesh unit)")


if __name__ == "__main__":
    main()
