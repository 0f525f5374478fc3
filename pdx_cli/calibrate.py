"""``pdx calibrate``: metric scale of a reconstructed mesh from aligned depth views."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say
from pipelines.calibration.cleaning import CleaningConfig
from pipelines.calibration.fit import FitConfig
from pipelines.calibration.step import CalibrateRequest, config_from_options, run_calibrate

_C = CleaningConfig()


@guarded
def calibrate(
    mesh: Path = typer.Option(..., "--mesh", help="Reconstructed object mesh (OBJ, PLY, STL, GLB), any scale."),
    depth: list[Path] = typer.Option(
        ...,
        "--depth",
        help="Aligned depth: 16-bit PNG (see --depth-scale) or .npy in metres. Repeat for several views.",
    ),
    mask: list[Path] = typer.Option(..., "--mask", help="Binary object mask PNG (non-zero = object), one per view."),
    intrinsics: list[Path] = typer.Option(
        ...,
        "--intrinsics",
        help="Camera intrinsics JSON (fx, fy, cx, cy, width, height, or K): one for all views or one per view.",
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Output calibrated-object artifact (.zarr)."),
    rgb: list[Path] = typer.Option([], "--rgb", help="Optional RGB image per view (recorded in the lineage)."),
    depth_scale: float = typer.Option(0.001, help="Metres per unit of a 16-bit depth PNG."),
    depth_quantisation: str = typer.Option(
        "nearest",
        help="How PNG depth was quantised: 'nearest' (rounded, as "
        "cameras deliver) or 'floor' (truncated; adds half a unit back).",
    ),
    method: str = typer.Option(
        "fit",
        help="'fit' (robust pose+scale fit, default), 'obb' (cleaned minimal box "
        "ratios) or 'seed' (the paper's box ratios as written).",
    ),
    erode_px: int = typer.Option(_C.erode_px, help="Erode the mask by this many pixels before use."),
    median_window: int = typer.Option(
        _C.median_window, help="Window (px) of the neighbourhood-median depth test; 0 disables."
    ),
    median_tol: float = typer.Option(_C.median_tol_m, help="Drop pixels this far (m) from their neighbourhood median."),
    sor_neighbors: int = typer.Option(_C.sor_neighbors, help="Statistical outlier removal: neighbours."),
    sor_std: float = typer.Option(_C.sor_std_ratio, help="Statistical outlier removal: std ratio."),
    cluster: bool = typer.Option(_C.cluster, help="Keep only the largest DBSCAN cluster."),
    min_points: int = typer.Option(_C.min_points, help="Fail when fewer points are left after clean-up."),
    trim: float = typer.Option(0.005, help="Quantile trimmed off each end of the box extents ('obb')."),
    seed: int = typer.Option(FitConfig().seed, help="Random seed of the fit (hypotheses, subsampling)."),
    export_mesh: Path | None = typer.Option(None, help="Also write the metric mesh (OBJ, PLY, STL, GLB)."),
    report: Path | None = typer.Option(
        None,
        help="Write view<i>.png per view into this folder: the fitted "
        "mesh outline over the RGB (or depth), to check the result by eye.",
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Estimate the metric scale kappa of a reconstructed mesh and write a calibrated-object artifact.

    Examples:

      pdx calibrate --mesh sample_data/object/mesh.obj --depth sample_data/object/view0/depth.png
      --mask sample_data/object/view0/mask.png --intrinsics sample_data/object/intrinsics.json -o object.zarr

      pdx calibrate --mesh m.obj --depth a.png --mask a_mask.png --depth b.png --mask b_mask.png
      --intrinsics K.json --method seed -o object_seed.zarr
    """
    cleaning = {
        "erode_px": erode_px,
        "median_window": median_window,
        "median_tol_m": median_tol,
        "sor_neighbors": sor_neighbors,
        "sor_std_ratio": sor_std,
        "cluster": cluster,
        "min_points": min_points,
    }
    config = config_from_options(method, trim, cleaning, {"seed": seed})
    req = CalibrateRequest(
        mesh=mesh,
        depth=tuple(depth),
        mask=tuple(mask),
        intrinsics=tuple(intrinsics),
        rgb=tuple(rgb),
        depth_scale=depth_scale,
        depth_quantisation=depth_quantisation,
        config=config,
    )
    outcome = run_calibrate(req, output, force=force, export_mesh=export_mesh, report=report, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and parameters); use --force to rebuild")
    c = outcome.calibration
    if c is None:
        return
    ratios = ", ".join(f"{r:.4g}" for r in c.ratios)
    say(
        f"kappa = {c.kappa:.6g} m per mesh unit ({c.method}, {len(c.clouds)} view(s), {c.seconds:.1f} s); "
        f"box ratios [{ratios}] -> {output}" + (f", report in {report}" if report else "")
    )
