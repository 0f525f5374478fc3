"""Calibration accuracy sweep: error of each method per shape, and runtime per view.

Renders single synthetic views of meshes generated here (not in the repo): box, cylinder, cone,
torus, capsule and ellipsoid, 8-20 cm, random orientation, about 0.5 m from a 640x480 camera
with f = 600 px; depth noise 0.5 mm + 0.1 % of z, 2 % missing pixels, 3 % outlier pixels, the
mask a pixel too large, a 16-bit millimetre PNG round trip. The reconstruction handed to the
calibration is the true mesh divided by a true kappa drawn log-uniformly from 0.2 to 10.

    python benchmarks/calibration_sweep.py [--per-shape 5] [--seed 0] [--methods fit,obb,seed]

Prints one line per shape and method (mean and worst signed error in %, seconds per view), then
the worst error of each method and its ratio to the seed method's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pipelines.calibration.inputs import View
from pipelines.calibration.method import CalibrationConfig, calibrate
from pipelines.geometry.mesh import Mesh
from pipelines.synthetic.shapes import SHAPES, shape_mesh
from pipelines.synthetic.views import SensorModel, default_intrinsics, random_object_pose, render_view


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-shape", type=int, default=5, help="views (true scales) per shape")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", default="fit,obb,seed")
    parser.add_argument("--shapes", default=",".join(SHAPES))
    args = parser.parse_args()
    methods = args.methods.split(",")
    rng = np.random.default_rng(args.seed)
    K = default_intrinsics()
    errors: dict[tuple[str, str], list[float]] = {}
    seconds: dict[tuple[str, str], list[float]] = {}
    kappas = np.exp(np.linspace(np.log(0.2), np.log(10.0), args.per_shape)) if args.per_shape > 1 else [1.0]
    for shape in args.shapes.split(","):
        for kappa in kappas:
            size = float(rng.uniform(0.08, 0.20))
            mesh_m = shape_mesh(shape, size)
            synth = render_view(mesh_m, random_object_pose(rng, 0.5), K, SensorModel(), rng)
            depth = np.round(synth.depth_m * 1000.0) / 1000.0  # 16-bit millimetre PNG round trip
            view = View(depth, synth.mask, K)
            recon = Mesh(mesh_m.vertices / kappa, mesh_m.faces)
            for method in methods:
                t0 = time.perf_counter()
                result = calibrate(recon, [view], CalibrationConfig(method=method))
                seconds.setdefault((shape, method), []).append(time.perf_counter() - t0)
                errors.setdefault((shape, method), []).append(100.0 * (result.kappa / kappa - 1.0))
        for method in methods:
            e = np.array(errors[(shape, method)])
            worst = e[np.argmax(np.abs(e))]
            print(
                f"{shape:9s} {method:5s} mean {e.mean():+7.2f} %  worst {worst:+7.2f} %  "
                f"{np.mean(seconds[(shape, method)]):5.2f} s/view  (n={len(e)})",
                flush=True,
            )
    worst_by_method = {m: max(abs(e) for (s, mm), es in errors.items() if mm == m for e in es) for m in methods}
    for m in methods:
        ratio = f"  ({worst_by_method[m] / worst_by_method['seed']:.3f} x seed)" if "seed" in methods else ""
        times = [t for (s, mm), ts in seconds.items() if mm == m for t in ts]
        print(
            f"worst |error| {m:5s} {worst_by_method[m]:7.2f} %{ratio}  median {np.median(times):.2f} s/view "
            f"max {np.max(times):.2f} s/view"
        )


if __name__ == "__main__":
    main()
