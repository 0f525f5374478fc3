"""Write sample_data/ deterministically: python scripts/make_sample_data.py [--out sample_data].

- object/: a can-shaped mesh at the wrong scale (normalised to a largest side of 1, as
  single-image reconstructions come), one depth + mask + RGB view rendered from the true-scale
  object with realistic sensor faults, the camera intrinsics, and the true kappa in truth.json;
- camera/extrinsics.json: the tracking camera's pose in the robot base frame (T_base_cam);
- demos/: four reach-grasp-lift-place demonstrations as ROS 2 MCAP (joint states and commands at
  30 Hz, object poses in the camera frame at 10 Hz, with timestamp jitter): demo1 has a 1 s pose
  dropout, demo2 an outlier pose, demo3 a duplicated and an out-of-order state message; demo0 is
  also written as a FoundationPose-style folder (demo0_poses/); truth.json describes all of it;
- hand/: the sample robot as URDF and as MJCF (a gantry carrying a five-finger hand, mimic or
  coupled joints, a palm mesh with a scale and primitive fingers);
- pipeline.toml for ``pdx run``.
Running it again rewrites the same files (byte for byte on one machine; across CPUs the last bits of
some floats may differ, so the test compares decoded values with a tolerance).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from pipelines.synthetic.demos import Demonstration, can_mesh
from pipelines.synthetic.hands import palm_mesh_obj, sample_hand_mjcf, sample_hand_urdf
from pipelines.synthetic.recordings import StreamFaults, write_demo_recording
from pipelines.synthetic.views import SensorModel, default_intrinsics, look_at, render_view

SEED = 20261212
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

[ingest]
output = "episodes.zarr"
recordings = ["demos/demo0.mcap", "demos/demo1.mcap", "demos/demo2.mcap", "demos/demo3.mcap"]
extrinsics = "camera/extrinsics.json"
val_fraction = 0.25

[build-dataset]
output = "dataset.zarr"
episodes = "episodes.zarr"
objects = ["object.zarr"]
hand = "hand/hand.urdf"

[viz]
dataset = "dataset.zarr"
episode = 1
output = "viz"

[train-stage1]
output = "stage1.zarr"
dataset = "dataset.zarr"
preset = "tiny"

[train-stage2]
output = "policy.zarr"
dataset = "dataset.zarr"
stage1 = "stage1.zarr"
preset = "tiny"
# also conditioned on the joint state and the cloud's part centroids (docs/training.md, deviation 9);
# 300 epochs: three training episodes need them to beat the repeat-last-action baseline (100 do not)
set = { "policy.state_condition" = true, "policy.geometry_condition" = true, "optim.epochs" = 300 }

# The sample episodes are 7.5 s long with contact at about 2.7 s: occlusions of 1, 2 and 3 s
# (the seed's 2, 4, 6 s scaled to the episode length).
[eval]
output = "eval.zarr"
policy = "policy.zarr"
dataset = "dataset.zarr"
occlusion = [1.0, 2.0, 3.0]
"""
DEMO_START_S = 1765500000.0
DEMO_FAULTS = (
    StreamFaults(),
    StreamFaults(dropout_s=(2.0, 3.0)),
    StreamFaults(outlier_s=4.0),
    StreamFaults(duplicate_state=True, out_of_order_state=True),
)


def camera_pose() -> np.ndarray:
    """T_base_cam: a camera 0.6 m to the side of the workspace, looking down at it."""
    return look_at(np.array([0.5, -0.6, 0.55]), np.array([0.5, 0.0, 0.05]))


def _matrix_text(T: np.ndarray) -> str:
    return "".join(" ".join(f"{x:.9f}" for x in row) + "\n" for row in T)


def write_demos(out: Path, rng: np.random.Generator) -> list[dict]:
    demos_dir, cam_dir = out / "demos", out / "camera"
    demos_dir.mkdir(parents=True, exist_ok=True)
    cam_dir.mkdir(parents=True, exist_ok=True)
    T_base_cam = camera_pose()
    (cam_dir / "extrinsics.json").write_text(json.dumps({"T_base_cam": T_base_cam.tolist()}, indent=2) + "\n")
    truth = []
    for k, faults in enumerate(DEMO_FAULTS):
        demo = Demonstration(index=k, start_s=DEMO_START_S + 100.0 * k)
        info = write_demo_recording(demos_dir / f"demo{k}.mcap", demo, T_base_cam, rng, faults)
        outlier = info["pose_times"][info["pose_outlier"]]
        truth.append(
            {
                "file": f"demo{k}.mcap",
                "index": k,
                "start_s": demo.start_s,
                "dropout_s": list(faults.dropout_s) if faults.dropout_s else None,
                "outlier_s": float(outlier[0]) if len(outlier) else None,
                "duplicate_state": faults.duplicate_state,
                "out_of_order_state": faults.out_of_order_state,
            }
        )
        if k == 0:
            folder = demos_dir / "demo0_poses" / "ob_in_cam"
            folder.mkdir(parents=True, exist_ok=True)
            lines = ["frame,time"]
            for j, (t, T) in enumerate(zip(info["pose_times"], info["poses_cam"], strict=True)):
                (folder / f"{j:06d}.txt").write_text(_matrix_text(T))
                lines.append(f"{j:06d},{demo.start_s + t:.9f}")
            (demos_dir / "demo0_poses" / "timestamps.txt").write_text("\n".join(lines) + "\n")
    (demos_dir / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    return truth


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
    (obj / "mesh.obj").write_text(
        trimesh.exchange.obj.export_obj(recon, include_normals=False, include_texture=False, header=None)
    )
    depth_units = np.clip(np.round(view.depth_m / DEPTH_SCALE), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(obj / "view0" / "depth.png"), depth_units)
    cv2.imwrite(str(obj / "view0" / "mask.png"), view.mask.astype(np.uint8) * 255)
    cv2.imwrite(str(obj / "view0" / "rgb.png"), cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
    (obj / "intrinsics.json").write_text(json.dumps(K.to_json(), indent=2) + "\n")
    truth = {"kappa": kappa, "depth_scale": DEPTH_SCALE, "seed": SEED}
    (obj / "truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    (out / "pipeline.toml").write_text(PIPELINE)
    write_demos(out, np.random.default_rng(SEED + 1))
    hand = out / "hand"
    (hand / "meshes").mkdir(parents=True, exist_ok=True)
    (hand / "meshes" / "palm.obj").write_text(palm_mesh_obj())
    (hand / "hand.urdf").write_text(sample_hand_urdf("meshes/palm.obj"))
    (hand / "hand.xml").write_text(sample_hand_mjcf("meshes/palm.obj"))
    return truth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "sample_data")
    args = parser.parse_args()
    truth = write(args.out)
    print(f"wrote {args.out} (true kappa {truth['kappa']:.6g} m per mesh unit)")


if __name__ == "__main__":
    main()
