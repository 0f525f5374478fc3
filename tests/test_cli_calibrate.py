"""`pdx calibrate`, `pdx inspect` and `pdx run` from the command line, and every bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from conftest import REPO, SAMPLE, calibrate_args

from pipelines.artifacts import open_artifact
from pipelines.calibration.calibrated_object import load_calibrated_object


def _one_line_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("pdx: error: ")
    assert "Traceback" not in result.output
    for f in fragments:
        assert f in lines[0], lines[0]


def test_calibrate_sample_data_within_one_percent(cli, tmp_path: Path) -> None:
    out = tmp_path / "object.zarr"
    view = SAMPLE / "object" / "view0"
    r = cli(
        "calibrate",
        "--mesh",
        str(SAMPLE / "object" / "mesh.obj"),
        "--depth",
        str(view / "depth.png"),
        "--mask",
        str(view / "mask.png"),
        "--rgb",
        str(view / "rgb.png"),
        "--intrinsics",
        str(SAMPLE / "object" / "intrinsics.json"),
        "-o",
        str(out),
        "--export-mesh",
        str(tmp_path / "metric.ply"),
    )
    assert r.exit_code == 0, r.output
    truth = json.loads((SAMPLE / "object" / "truth.json").read_text())["kappa"]
    obj = load_calibrated_object(out)
    assert obj.kappa == pytest.approx(truth, rel=0.01)
    assert "kappa = " in r.stderr
    import trimesh

    exported = trimesh.load(str(tmp_path / "metric.ply"), process=False)
    np.testing.assert_allclose(np.asarray(exported.vertices), obj.mesh_m.vertices, rtol=1e-6, atol=1e-9)

    j = cli("inspect", str(out), "--json")
    assert j.exit_code == 0
    doc = json.loads(j.stdout)
    assert doc["pdx"]["kind"] == "calibrated-object" and doc["pdx"]["schema_version"] == 1
    assert doc["pdx"]["params"]["method"] == "fit"
    roles = {i["role"]: i for i in doc["pdx"]["inputs"]}
    assert set(roles) == {"mesh", "depth[0]", "mask[0]", "rgb[0]", "intrinsics[0]"}
    assert all(i["digest"].startswith("sha256:") for i in roles.values())
    assert doc["attrs"]["kappa"] == pytest.approx(obj.kappa)
    arrays = {a["name"]: a for a in doc["arrays"]}
    assert arrays["vertices"]["dtype"] == "float64" and arrays["vertices"]["attrs"]["units"] == "m"
    assert arrays["faces"]["shape"][1] == 3
    assert cli("inspect", str(out), "--verify").exit_code == 0


def test_rerun_is_up_to_date_and_force_rebuilds(cli, box_view, tmp_path: Path) -> None:
    out = tmp_path / "o.zarr"
    args = calibrate_args(box_view, out, "--method", "obb")
    assert cli(*args).exit_code == 0
    created = load_calibrated_object(out).artifact.meta
    again = cli(*args)
    assert again.exit_code == 0 and "up to date" in again.stderr
    assert load_calibrated_object(out).artifact.meta.created == created.created
    changed = cli(*calibrate_args(box_view, out, "--method", "seed"))
    _one_line_error(changed, str(out), "--force")
    assert cli(*calibrate_args(box_view, out, "--method", "seed", "--force")).exit_code == 0
    meta = load_calibrated_object(out).artifact.meta
    assert meta.params["method"] == "seed" and meta.digest != created.digest


def test_two_views_from_the_cli(cli, tmp_path: Path) -> None:
    from conftest import write_view_files

    a = write_view_files(tmp_path / "a", "cylinder", kappa=2.0, seed=11)
    b = write_view_files(tmp_path / "b", "cylinder", kappa=2.0, seed=12)
    out = tmp_path / "o.zarr"
    r = cli(
        "calibrate",
        "--mesh",
        str(a["mesh"]),
        "--depth",
        str(a["depth"]),
        "--mask",
        str(a["mask"]),
        "--depth",
        str(b["depth"]),
        "--mask",
        str(b["mask"]),
        "--intrinsics",
        str(a["intrinsics"]),
        "-o",
        str(out),
        "--method",
        "obb",
    )
    assert r.exit_code == 0, r.output
    art = load_calibrated_object(out).artifact
    assert art.array("views/kappa").shape == (2,)
    assert set(np.unique(art.array("views/points_kept_view")[...])) == {0, 1}


def _rewrite_png(path: Path, img: np.ndarray) -> None:
    cv2.imwrite(str(path), img)


def _bad_empty_mask(p):
    _rewrite_png(p["mask"], np.zeros((240, 320), np.uint8))
    return ["mask", "empty"]


def _bad_mask_size(p):
    _rewrite_png(p["mask"], np.full((100, 120), 255, np.uint8))
    return ["mask.png", "120x100", "320x240"]


def _bad_zero_depth(p):
    _rewrite_png(p["depth"], np.zeros((240, 320), np.uint16))
    return ["depth.png", "zero everywhere"]


def _bad_nonfinite_depth(p):
    npy = p["depth"].with_suffix(".npy")
    np.save(npy, np.full((240, 320), np.nan))
    p["depth"] = npy
    return ["depth.npy", "no finite values"]


def _bad_depth_8bit(p):
    _rewrite_png(p["depth"], np.full((240, 320), 7, np.uint8))
    return ["depth.png", "16-bit"]


def _bad_intrinsics_keys(p):
    p["intrinsics"].write_text(json.dumps({"fx": 300, "fy": 300, "width": 320, "height": 240}))
    return ["K.json", "cx, cy"]


def _bad_intrinsics_size(p):
    k = json.loads(p["intrinsics"].read_text())
    p["intrinsics"].write_text(json.dumps({**k, "width": 640, "height": 480, "cx": 320, "cy": 240}))
    return ["K.json", "640x480", "320x240"]


def _bad_intrinsics_json(p):
    p["intrinsics"].write_text("{fx: 3")
    return ["K.json", "not valid JSON"]


def _bad_mesh_flat(p):
    p["mesh"].write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    return ["mesh.obj", "degenerate"]


def _bad_mesh_zero(p):
    p["mesh"].write_text("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\n")
    return ["mesh.obj", "degenerate"]


def _bad_mesh_no_faces(p):
    p["mesh"].write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    return ["mesh.obj", "no faces"]


def _bad_mesh_garbage(p):
    ply = p["mesh"].with_suffix(".ply")
    ply.write_bytes(b"\x00\x01garbage")
    p["mesh"] = ply
    return ["mesh.ply", "cannot read mesh"]


def _bad_mesh_format(p):
    other = p["mesh"].with_suffix(".xyz")
    shutil.copy(p["mesh"], other)
    p["mesh"] = other
    return ["mesh.xyz", "unsupported mesh format"]


def _bad_unreadable_mask(p):
    p["mask"].write_bytes(b"not a png")
    return ["mask.png", "cannot read image"]


def _bad_missing_file(p):
    p["depth"] = p["depth"].with_name("nope.png")
    return ["nope.png", "no such file"]


def _bad_too_few_points(p):
    m = np.zeros((240, 320), np.uint8)
    m[120:124, 160:164] = 255
    _rewrite_png(p["mask"], m)
    return ["depth.png", "points left after outlier removal", "--min-points"]


def _bad_no_depth_in_mask(p):
    d = cv2.imread(str(p["depth"]), cv2.IMREAD_UNCHANGED)
    d[cv2.imread(str(p["mask"]), cv2.IMREAD_UNCHANGED) > 0] = 0
    _rewrite_png(p["depth"], d)
    return ["depth.png", "no valid depth inside the mask"]


BAD = [
    _bad_empty_mask,
    _bad_mask_size,
    _bad_zero_depth,
    _bad_nonfinite_depth,
    _bad_depth_8bit,
    _bad_intrinsics_keys,
    _bad_intrinsics_size,
    _bad_intrinsics_json,
    _bad_mesh_flat,
    _bad_mesh_zero,
    _bad_mesh_no_faces,
    _bad_mesh_garbage,
    _bad_mesh_format,
    _bad_unreadable_mask,
    _bad_missing_file,
    _bad_too_few_points,
    _bad_no_depth_in_mask,
]


@pytest.mark.parametrize("spoil", BAD, ids=[f.__name__[5:] for f in BAD])
def test_bad_input_is_one_line_and_leaves_no_artifact(cli, box_view, tmp_path: Path, spoil) -> None:
    fragments = spoil(box_view)
    out = tmp_path / "out" / "o.zarr"
    _one_line_error(cli(*calibrate_args(box_view, out)), *fragments)
    assert not out.exists()
    assert not (out.parent.exists() and any(out.parent.iterdir()))


def test_existing_output_without_force(cli, box_view, tmp_path: Path) -> None:
    out = tmp_path / "o.zarr"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    _one_line_error(cli(*calibrate_args(box_view, out)), str(out), "not a pdx artifact")
    _one_line_error(cli(*calibrate_args(box_view, out, "--force")), "not a pdx artifact")
    assert (out / "notes.txt").read_text() == "mine"


def test_bad_options(cli, box_view, tmp_path: Path) -> None:
    out = tmp_path / "o.zarr"
    _one_line_error(cli(*calibrate_args(box_view, out, "--method", "magic")), "--method", "magic")
    _one_line_error(cli(*calibrate_args(box_view, out, "--depth-quantisation", "ceil")), "quantisation")
    _one_line_error(cli(*calibrate_args(box_view, out, "--mask", str(box_view["mask"]))), "2 masks for 1 depth")
    _one_line_error(cli(*calibrate_args(box_view, out, "--export-mesh", str(tmp_path / "m.txt"))), "m.txt")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "keep.txt").write_text("mine")
    _one_line_error(cli(*calibrate_args(box_view, out, "--report", str(taken))), "taken", "not a pdx report")
    _one_line_error(cli(*calibrate_args(box_view, out, "--report", str(taken), "--force")), "not a pdx report")
    assert (taken / "keep.txt").read_text() == "mine"
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "view0.png").write_bytes(b"")
    _one_line_error(cli(*calibrate_args(box_view, out, "--report", str(earlier))), "earlier", "--force")
    assert not out.exists()


def test_inspect_errors(cli, tmp_path: Path) -> None:
    _one_line_error(cli("inspect", str(tmp_path / "none.zarr")), "no such artifact")
    (tmp_path / "plain").mkdir()
    _one_line_error(cli("inspect", str(tmp_path / "plain")), "not a Zarr group")


def _test_a_stale_step_is_rebuilt_alone(cli, out: Path, tmp_path: Path, monkeypatch) -> None:
    """An artifact from another pdx version: the single command refuses and says so, ``pdx run``
    rebuilds that step alone (its content, hence every downstream recipe, comes out the same)."""
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    monkeypatch.chdir(REPO)  # the pipeline file as the README names it: the same input paths
    root = zarr.open_group(str(copy / "object.zarr"), mode="r+")
    root.attrs["pdx"] = {**root.attrs["pdx"], "pdx_version": "0.0.0"}
    shown = cli("inspect", str(copy / "object.zarr"))
    assert shown.exit_code == 0 and "by pdx 0.0.0" in shown.stdout
    rerun = cli("run", "sample_data/pipeline.toml", "--out", str(copy))
    assert rerun.exit_code == 0, rerun.output
    steps = [ln for ln in rerun.stderr.splitlines() if ln.startswith("[") and "viz" not in ln]
    assert steps[0].startswith("[calibrate]") and "stale (made by pdx 0.0.0, this is pdx" in steps[0]
    assert steps[0].endswith("rebuilding")
    assert "[calibrate] written" in steps[1] and all("up to date" in ln for ln in steps[2:]) and len(steps) == 7, steps
    assert open_artifact(copy / "object.zarr").meta.pdx_version != "0.0.0"


def test_run_pipeline_and_its_errors(cli, chain_outputs: Path, tmp_path: Path, monkeypatch) -> None:
    out = chain_outputs  # the session's run of the sample pipeline
    assert (out / "object.zarr").is_dir() and (out / "object_metric.obj").is_file()
    report = cv2.imread(str(out / "calibration_report" / "view0.png"))
    assert report is not None and report.shape == (480, 640, 3)
    again = cli("run", str(SAMPLE / "pipeline.toml"), "--out", str(out))
    assert again.exit_code == 0, again.output
    assert "calibrated-object" in again.stdout and "lineage" in again.stdout
    steps = [ln for ln in again.stderr.splitlines() if ln.startswith("[") and "viz" not in ln]
    assert len(steps) == 6 and all("up to date" in ln for ln in steps), steps
    assert again.stderr.strip().endswith("eval_report/report.md")
    bad = tmp_path / "bad.toml"
    _test_a_stale_step_is_rebuilt_alone(cli, out, tmp_path, monkeypatch)
    bad.write_text("[calibrate]\nmesh = 'm.obj'\nsurprise = 1\n")
    _one_line_error(cli("run", str(bad), "--out", str(out)), "bad.toml", "surprise")
    bad.write_text("[calibrat]\n")
    _one_line_error(cli("run", str(bad), "--out", str(out)), "unknown steps calibrat")
    bad.write_text("[calibrate\n")
    _one_line_error(cli("run", str(bad), "--out", str(out)), "not valid TOML")
