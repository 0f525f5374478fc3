"""``pdx calibrate``: metric scale of a reconstructed mesh from aligned depth views."""

from __future__ import annotations

from pathlib import Path

from pdx_cli.common import guarded, say
from pdx_cli.options import command, output_options
from pipelines.calibration.step import CalibrateRequest, run_calibrate


def _calibrate(request: CalibrateRequest, output: Path, force: bool) -> None:
    outcome = run_calibrate(request, output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and parameters); use --force to rebuild")
    c = outcome.calibration
    if c is None:
        return
    ratios = ", ".join(f"{r:.4g}" for r in c.ratios)
    say(
        f"kappa = {c.kappa:.6g} m per mesh unit ({c.method}, {len(c.clouds)} view(s), {c.seconds:.1f} s); "
        f"box ratios [{ratios}] -> {output}" + (f", report in {request.report}" if request.report else "")
    )


# the options come from CalibrateRequest's declared fields (pipelines/step_params.py), then -o and --force
calibrate = guarded(
    command(
        CalibrateRequest,
        output_options("Output calibrated-object artifact (.zarr)."),
        _calibrate,
        """Estimate the metric scale kappa of a reconstructed mesh and write a calibrated-object artifact.

    Examples:

      pdx calibrate --mesh sample_data/object/mesh.obj --depth sample_data/object/view0/depth.png
      --mask sample_data/object/view0/mask.png --intrinsics sample_data/object/intrinsics.json -o object.zarr

      pdx calibrate --mesh m.obj --depth a.png --mask a_mask.png --depth b.png --mask b_mask.png
      --intrinsics K.json --method seed -o object_seed.zarr
    """,
    )
)
