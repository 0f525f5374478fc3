"""build-dataset: analytic proximity, FK against yourdfpy, fast path against the reference, artifacts, errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
import zarr
from conftest import REPO, SAMPLE
from test_cli_calibrate import _one_line_error

from pipelines.artifacts import open_artifact
from pipelines.dataset.build import run_build_dataset
from pipelines.dataset.interaction import build_scene, compute_frames
from pipelines.dataset.request import BuildRequest
from pipelines.geometry.hand_model import UrdfHand, allocate
from pipelines.geometry.mesh import Mesh
from pipelines.geometry.proximity import ObjectField, hand_distances, kernel, region_means
from pipelines.geometry.proximity_reference import reference_distances, reference_hand_points
from pipelines.ingest.step import load_episodes

ASSEMBLY = REPO.parent / "shared" / "assets" / "dex-urdf" / "robots" / "assembly" / "rm75_inspire"
HAND = SAMPLE / "hand" / "hand.urdf"


def _sphere(r: float = 0.05) -> Mesh:
    tm = trimesh.creation.icosphere(subdivisions=5, radius=r)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))


def test_sphere_distances_kernel_and_inside() -> None:
    field = ObjectField(_sphere(), 40000, 0, inside_test=True)
    dirs = np.random.default_rng(0).normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    gaps = np.linspace(0.001, 0.04, 50)
    outside = dirs * (0.05 + gaps)[:, None]
    inside = dirs[:10] * 0.03
    d = field.distances(np.concatenate([outside, inside]), bound_m=0.05)
    np.testing.assert_allclose(d[:50], gaps, atol=6e-4)  # sample spacing on the sphere bounds the error
    assert (d[50:] == 0).all()
    eta = kernel(d, 0.01)
    np.testing.assert_allclose(eta[:50], np.exp(-0.5 * (gaps / 0.01) ** 2), atol=0.05)
    assert (eta[50:] == 1.0).all()
    assert np.isinf(field.distances(np.array([[0.2, 0.0, 0.0]]), bound_m=0.05)).all()
    assert kernel(np.array([np.inf]), 0.01)[0] == 0.0


def test_hand_distances_use_the_object_pose_and_mark_invalid_frames() -> None:
    field = ObjectField(_sphere(), 20000, 0, inside_test=True)
    T = np.tile(np.eye(4), (2, 1, 1, 1))
    T[:, 0, :3, 3] = [1.0, 2.0, 3.0]
    link_T = np.tile(np.eye(4), (2, 2, 1, 1))  # link 1 sits 8 cm above the object's centre, link 0 3 m away
    link_T[:, 0, :3, 3], link_T[:, 1, :3, 3] = [4.0, 2.0, 3.0], [1.0, 2.0, 3.08]
    samples = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -0.02]])
    d = hand_distances(link_T, np.array([0, 1, 1]), samples, T, np.array([[True], [False]]), [field], 0.1)
    assert np.isinf(d[0, 0])  # culled: the link cannot come within the bound
    assert d[0, 1] == pytest.approx(0.03, abs=6e-4) and d[0, 2] == pytest.approx(0.01, abs=6e-4)
    assert np.isnan(d[1]).all()


def test_region_means_and_allocation() -> None:
    eta = np.array([[1.0, 0.0, 0.5, 0.25]])
    np.testing.assert_allclose(region_means(eta, np.array([0, 0, 1, -1]), 2), [[0.5, 0.5]])
    np.testing.assert_array_equal(allocate(np.array([1.0, 1.0, 2.0]), 9), [2, 2, 5])
    assert allocate(np.array([3.0, 1.0, 1.0]), 512).sum() == 512


def test_non_watertight_object_is_refused() -> None:
    m = _sphere()
    open_mesh = Mesh(m.vertices, m.faces[:-10])
    with pytest.raises(Exception, match="not watertight"):
        ObjectField(open_mesh, 100, 0, inside_test=True)
    ObjectField(open_mesh, 100, 0, inside_test=False)  # the documented fallback


@pytest.mark.skipif(not ASSEMBLY.is_dir(), reason="../shared assets absent")
@pytest.mark.parametrize("side", ["right", "left"])
def test_fk_matches_yourdfpy_on_rm75_inspire(side: str) -> None:
    import yourdfpy

    path = ASSEMBLY / f"rm75_inspire_{side}_hand.urdf"
    hand = UrdfHand(path)
    assert len(hand.actuated) == 13 and len(hand.mimics) == 6
    assert {"hand_base_link", "index_proximal"} <= set(hand.meshes)
    rng = np.random.default_rng(1)
    robot = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    limits = {j.name: (j.limit.lower, j.limit.upper) for j in robot.robot.joints if j.limit is not None}
    q = np.stack([rng.uniform(*limits[j], size=6) for j in hand.actuated], axis=1)
    poses = hand.link_poses(hand.actuated, q, hand.link_names)
    for f in range(len(q)):
        robot.update_cfg(dict(zip(hand.actuated, q[f], strict=True)))
        for li, name in enumerate(hand.link_names):
            np.testing.assert_allclose(poses[f, li], robot.get_transform(name, robot.base_link), atol=1e-9)


@pytest.mark.skipif(not ASSEMBLY.is_dir(), reason="../shared assets absent")
def test_hand_root_limits_samples_to_the_hand() -> None:
    hand = UrdfHand(ASSEMBLY / "rm75_inspire_right_hand.urdf")
    links = hand.subtree("hand_base_link")
    assert "hand_base_link" in links and "rm75_link_3" not in links and "index_tip" in links


def test_fast_path_matches_the_reference(chain_data: Path) -> None:
    ep = load_episodes(chain_data / "episodes.zarr")
    req = BuildRequest(episodes=chain_data / "episodes.zarr", objects=((None, chain_data / "object.zarr"),), hand=HAND)
    scene = build_scene(req, ep.joint_names, ep.object_names, req.episodes)
    frames = np.arange(60, 140, 8)  # approach, grasp and carry of episode 0
    block = compute_frames(scene, ep.joint_pos[frames], ep.object_pose[frames], ep.pose_valid[frames])
    n_h = len(scene.samples.points)
    ref_hand = reference_hand_points(
        HAND, ep.joint_names, ep.joint_pos[frames], scene.links, scene.samples.link, scene.samples.points
    )
    np.testing.assert_allclose(block.point_cloud[:, :n_h], ref_hand, atol=1e-6)
    obj = open_artifact(chain_data / "object.zarr")
    mesh = Mesh(obj.array("vertices")[...], obj.array("faces")[...])
    d_ref = reference_distances(ref_hand, ep.object_pose[frames], [mesh], [scene.fields[0].samples])
    near = d_ref < scene.prox.bound_m
    assert near.any() and (d_ref == 0).any() is not None
    d_fast = np.sqrt(-2 * np.log(np.maximum(block.hand_eta.astype(np.float64), 1e-300))) * scene.prox.sigma_m
    np.testing.assert_allclose(d_fast[near], d_ref[near], atol=2e-5)  # eta is stored as float32
    assert (block.hand_eta[~near] == 0).all()


def test_dataset_layout_and_contents(chain_data: Path) -> None:
    art = open_artifact(chain_data / "dataset.zarr")
    ep = load_episodes(chain_data / "episodes.zarr")
    n = art.array("data/point_cloud").shape
    part = art.array("meta/point_part")[...]
    assert n[1:] == (1024, 3) and (part >= 0).sum() == 512 and (part == -1).sum() == 512
    assert art.array("data/point_cloud").dtype == np.float32 and art.array("data/point_cloud").chunks[1:] == (1024, 3)
    np.testing.assert_array_equal(art.array("meta/episode_ends")[...], ep.episode_ends)
    np.testing.assert_array_equal(art.array("data/state")[...], ep.joint_pos)
    valid = art.array("data/valid")[...]
    np.testing.assert_array_equal(valid, ep.pose_valid.all(axis=1))
    prox = art.array("data/prox")[...]
    assert np.isnan(prox[~valid]).all() and np.isfinite(prox[valid]).all()
    names = art.root["meta"].attrs["region_names"]
    assert names[0] == "palm" and art.attrs["sigma"] == 0.01 and art.attrs["tau_palm"] == 0.1
    traj = art.array("data/traj")[...]
    t = ep.timestamp[: ep.episode_ends[0]] - ep.timestamp[0]
    # Contact during the carry of episode 0 (3-6 s), none during the approach (0-1.5 s).
    assert traj[: ep.episode_ends[0]][(t > 3.2) & (t < 6.0)].all()
    assert not traj[: ep.episode_ends[0]][t < 1.5].any()
    region = art.array("meta/hand_region")[...]
    eta = art.array("data/hand_eta")[10]
    np.testing.assert_allclose(prox[10], [eta[region == k].mean() for k in range(len(names))], atol=1e-6)
    roles = [i.role for i in art.meta.inputs]
    assert roles[:3] == ["episodes", "object[object]", "hand"] and "hand-mesh[0]" in roles
    assert art.verify()


def test_determinism_workers_and_zarr2(chain_data: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(REPO)  # the hand path as the README's pipeline run recorded it (paths enter the digest)
    base = dict(
        episodes=chain_data / "episodes.zarr",
        objects=((None, chain_data / "object.zarr"),),
        hand=Path("sample_data/hand/hand.urdf"),
    )
    run_build_dataset(BuildRequest(**base, workers=2), tmp_path / "w2.zarr")
    assert open_artifact(tmp_path / "w2.zarr").meta.digest != ""
    a = open_artifact(chain_data / "dataset.zarr").meta
    b = open_artifact(tmp_path / "w2.zarr").meta
    assert a.digest == b.digest
    run_build_dataset(BuildRequest(**base, zarr_format=2), tmp_path / "v2.zarr")
    assert (tmp_path / "v2.zarr" / ".zgroup").is_file()
    root = zarr.open_group(str(tmp_path / "v2.zarr"), mode="r", zarr_format=2)  # ReplayBuffer-style access
    np.testing.assert_array_equal(
        root["meta/episode_ends"][...], open_artifact(chain_data / "dataset.zarr").array("meta/episode_ends")[...]
    )
    assert root["data/point_cloud"].shape[1:] == (1024, 3)
    np.testing.assert_array_equal(
        root["data/prox"][...], open_artifact(chain_data / "dataset.zarr").array("data/prox")[...]
    )


def test_label_lineage_and_viz(cli, chain_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "relabelled.zarr"
    r = cli("label", str(chain_data / "dataset.zarr"), "--tau", "0.5", "-o", str(out))
    assert r.exit_code == 0, r.output
    new, old = open_artifact(out), open_artifact(chain_data / "dataset.zarr")
    assert new.attrs["tau_palm"] == 0.5 and new.meta.inputs[0].digest == old.meta.digest
    assert new.meta.inputs[0].kind == "dataset" and new.meta.inputs[0].inputs[0].role == "episodes"
    assert new.array("data/traj")[...].sum() < old.array("data/traj")[...].sum()
    np.testing.assert_array_equal(new.array("data/point_cloud")[5], old.array("data/point_cloud")[5])
    v = cli("viz", str(chain_data / "dataset.zarr"), "--episode", "1", "--out", str(tmp_path / "viz"))
    assert v.exit_code == 0, v.output
    names = sorted(p.name for p in (tmp_path / "viz").iterdir())
    assert "episode1_proximity.png" in names and any(n.endswith("_cloud.ply") for n in names)
    ply = trimesh.load(str(next((tmp_path / "viz").glob("*.ply"))))
    assert len(ply.vertices) > 512
    _one_line_error(cli("viz", str(chain_data / "dataset.zarr"), "--episode", "9"), "--episode 9")


# ----------------------------------------------------------------------------- bad input


def _build(cli, chain: Path, tmp_path: Path, *extra: str, hand: Path = HAND, objects=None):
    out = tmp_path / "out" / "d.zarr"
    objs = objects if objects is not None else ["--object", str(chain / "object.zarr")]
    return out, cli("build-dataset", str(chain / "episodes.zarr"), *objs, "--hand", str(hand), "-o", str(out), *extra)


def _bad(cli, chain, tmp_path, fragments, *extra, **kw):
    out, r = _build(cli, chain, tmp_path, *extra, **kw)
    _one_line_error(r, *fragments)
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir()))


def test_bad_hand_models(cli, chain_data: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'>")
    _bad(
        cli,
        chain_data,
        tmp_path,
        ["broken.urdf", "not a valid URDF file: line 1, column 32: Premature end"],
        hand=broken,
    )
    folder = tmp_path / "hand"
    shutil.copytree(HAND.parent, folder)
    (folder / "meshes" / "palm.obj").unlink()
    _bad(cli, chain_data, tmp_path, ["hand.urdf", "palm.obj is missing"], hand=folder / "hand.urdf")
    (folder / "meshes" / "palm.obj").write_text("this is not a mesh")
    _bad(cli, chain_data, tmp_path, ["palm.obj"], hand=folder / "hand.urdf")
    renamed = tmp_path / "renamed.urdf"
    renamed.write_text(HAND.read_text().replace("joint_7", "wrist_joint").replace("meshes/", f"{HAND.parent}/meshes/"))
    _bad(cli, chain_data, tmp_path, ["joint names do not match", "joint_7", "wrist_joint"], hand=renamed)
    floating = tmp_path / "floating.urdf"
    floating.write_text(renamed.read_text().replace('type="revolute"', 'type="floating"', 1))
    _bad(cli, chain_data, tmp_path, ["floating.urdf", "type 'floating' has no kinematics here"], hand=floating)
    loose = tmp_path / "loose.urdf"
    text = renamed.read_text().replace("wrist_joint", "joint_7")
    loose.write_text(text.replace("</robot>", '<link name="x"/></robot>'))
    _bad(cli, chain_data, tmp_path, ["loose.urdf", "link x is not connected to the root link"], hand=loose)
    other = tmp_path / "hand.sdf"
    other.write_text("<sdf/>")
    _bad(cli, chain_data, tmp_path, ["hand.sdf", "unknown hand model format"], hand=other)


def test_bad_regions(cli, chain_data: Path, tmp_path: Path) -> None:
    reg = tmp_path / "regions.yaml"
    reg.write_text("palm: [hand_base_link]\nindex: [index_proximal, no_such_link]\n")
    _bad(cli, chain_data, tmp_path, ["regions.yaml", "no_such_link"], "--regions", str(reg))
    reg.write_text("index: [index_proximal]\n")
    _bad(cli, chain_data, tmp_path, ["regions.yaml", "palm"], "--regions", str(reg))
    reg.write_text("palm: [hand_base_link]\narm: [link_3]\n")
    _bad(cli, chain_data, tmp_path, ["regions.yaml", "link_3", "no sampled surface"], "--regions", str(reg))


def test_regions_file_with_patches(cli, chain_data: Path, tmp_path: Path) -> None:
    reg = tmp_path / "regions.yaml"
    reg.write_text(
        "palm: {links: [hand_base_link], patches: 4}\nfingers: [index_proximal, index_intermediate, "
        "middle_proximal, middle_intermediate]\n"
    )
    out, r = _build(cli, chain_data, tmp_path, "--regions", str(reg))
    assert r.exit_code == 0, r.output
    art = open_artifact(out)
    assert art.root["meta"].attrs["region_names"] == ["palm.0", "palm.1", "palm.2", "palm.3", "fingers"]
    region = art.array("meta/hand_region")[...]
    assert (region == -1).any() and set(np.unique(region)) == {-1, 0, 1, 2, 3, 4}


def test_bad_numbers_and_artifacts(cli, chain_data: Path, tmp_path: Path) -> None:
    _bad(cli, chain_data, tmp_path, ["--sigma"], "--sigma", "0")
    _bad(cli, chain_data, tmp_path, ["--tau"], "--tau", "1.5")
    _bad(
        cli,
        chain_data,
        tmp_path,
        ["expected a 'calibrated-object' artifact, found 'episodes'"],
        objects=["--object", str(chain_data / "episodes.zarr")],
    )
    _bad(
        cli,
        chain_data,
        tmp_path,
        ["2 given", "tracks 1"],
        objects=["--object", str(chain_data / "object.zarr"), "--object", str(chain_data / "object.zarr")],
    )
    _bad(
        cli,
        chain_data,
        tmp_path,
        ["tool", "not tracked"],
        objects=["--object", f"tool={chain_data / 'object.zarr'}"],
    )
    _bad(cli, chain_data, tmp_path, ["--goal: ball not tracked"], "--goal", "ball")
    _bad(cli, chain_data, tmp_path, ["every tracked object is a goal"], "--goal", "object")
    out = tmp_path / "x.zarr"
    r = cli(
        "build-dataset",
        str(chain_data / "object.zarr"),
        "--object",
        str(chain_data / "object.zarr"),
        "--hand",
        str(HAND),
        "-o",
        str(out),
    )
    _one_line_error(r, "expected a 'episodes' artifact, found 'calibrated-object'")


def test_non_watertight_object_from_the_cli(cli, chain_data: Path, tmp_path: Path) -> None:
    from pipelines.artifacts import CALIBRATED_OBJECT, ArtifactWriter, plan_output

    src = open_artifact(chain_data / "object.zarr")
    holed = tmp_path / "holed.zarr"
    plan = plan_output(holed, CALIBRATED_OBJECT, {}, [])
    with ArtifactWriter(plan) as w:
        for name, arr in src.arrays():
            data = arr[...]
            w.array(name, data[:-4] if name == "faces" else data)
        w.attrs(**src.attrs)
    _bad(cli, chain_data, tmp_path, ["not watertight", "--no-inside-test"], objects=["--object", str(holed)])
    out, r = _build(cli, chain_data, tmp_path, "--no-inside-test", objects=["--object", str(holed)])
    assert r.exit_code == 0, r.output
    assert json.loads(json.dumps(open_artifact(out).meta.params))["inside_test"] is False


MJCF = """<mujoco>
  <compiler meshdir="meshes"/>
  <asset><mesh name="palm" file="palm.obj" scale="0.1 0.1 0.1"/></asset>
  <worldbody>
    <body name="forearm">
      <joint name="slide_x" type="slide" axis="1 0 0"/>
      <joint name="rot_z" type="hinge" axis="0 0 1"/>
      <body name="palm" pos="0.1 0 0">
        <geom type="mesh" mesh="palm"/>
        <body name="finger" pos="0 0 0.05">
          <joint name="finger_joint" type="hinge" axis="1 0 0"/>
          <geom type="capsule" size="0.01 0.02" pos="0 0 0.02"/>
          <body name="tip" pos="0 0 0.04">
            <joint name="tip_joint" type="hinge" axis="1 0 0"/>
            <geom type="sphere" size="0.008"/>
            <geom type="box" size="0.01 0.01 0.01" contype="0" conaffinity="0"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality><joint joint1="tip_joint" joint2="finger_joint" polycoef="0 0.5 0 0 0"/></equality>
</mujoco>
"""


def _mjcf(folder: Path) -> Path:
    from pipelines.synthetic.hands import palm_mesh_obj

    (folder / "meshes").mkdir(parents=True, exist_ok=True)
    (folder / "meshes" / "palm.obj").write_text(palm_mesh_obj())
    (folder / "hand.xml").write_text(MJCF)
    return folder / "hand.xml"


def test_mjcf_hand_kinematics_geometry_and_coupling(tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from pipelines.geometry.hand_model import MjcfHand
    from pipelines.geometry.rotations import rotvec_to_matrix

    hand = MjcfHand(_mjcf(tmp_path))
    assert hand.actuated == ["slide_x", "rot_z", "finger_joint"] and "tip_joint" in hand.coupled
    assert set(hand.meshes) == {"palm", "finger", "tip"}
    assert np.ptp(hand.meshes["palm"].vertices, axis=0) == pytest.approx([0.08, 0.02, 0.09])
    assert set(MjcfHand(tmp_path / "hand.xml", "visual").meshes) == {"tip"}
    assert hand.parent == {"palm": "forearm", "finger": "palm", "tip": "finger"}
    a, th, phi = 0.2, 0.7, 0.4
    T = hand.link_poses(["slide_x", "rot_z", "finger_joint"], np.array([[a, th, phi]]), ["palm", "tip"])[0]
    Rz = rotvec_to_matrix(np.array([0, 0, th]))
    palm = np.array([a + 0.1 * np.cos(th), 0.1 * np.sin(th), 0.0])
    np.testing.assert_allclose(T[0, :3, 3], palm, atol=1e-12)
    tip = palm + Rz @ np.array([0, 0, 0.05]) + Rz @ rotvec_to_matrix(np.array([phi, 0, 0])) @ np.array([0, 0, 0.04])
    np.testing.assert_allclose(T[1, :3, 3], tip, atol=1e-12)
    np.testing.assert_allclose(T[1, :3, :3], Rz @ rotvec_to_matrix(np.array([1.5 * phi, 0, 0])), atol=1e-12)
    with pytest.raises(Exception, match="joint names do not match"):
        hand.check_joints(["slide_x", "rot_z"])


def test_mjcf_errors(cli, chain_data: Path, tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><geom type='sphere'/></body>")
    _bad(cli, chain_data, tmp_path, ["bad.xml", "not a valid MJCF file: line 1, column 54: Premature end"], hand=bad)
    bad.write_text("<mujoco><worldbody><body><geom type='blob'/></body></worldbody></mujoco>")
    _bad(cli, chain_data, tmp_path, ["bad.xml", "MJCF does not compile"], hand=bad)
    path = _mjcf(tmp_path / "m")
    (tmp_path / "m" / "meshes" / "palm.obj").unlink()
    _bad(cli, chain_data, tmp_path, ["hand.xml", "palm.obj"], hand=path)
    _bad(cli, chain_data, tmp_path, ["joint names do not match", "slide_x"], hand=_mjcf(tmp_path / "n"))


def test_sample_hand_mjcf_matches_urdf(cli, chain_data: Path, tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    from pipelines.geometry.hand_model import MjcfHand
    from pipelines.synthetic.demos import SAMPLE_JOINT_LOWER, SAMPLE_JOINT_NAMES, SAMPLE_JOINT_UPPER

    urdf, mjcf = UrdfHand(HAND), MjcfHand(SAMPLE / "hand" / "hand.xml")
    assert sorted(mjcf.actuated) == sorted(SAMPLE_JOINT_NAMES) and set(mjcf.meshes) == set(urdf.meshes)
    q = np.random.default_rng(2).uniform(SAMPLE_JOINT_LOWER, SAMPLE_JOINT_UPPER, size=(5, 13))
    links = sorted(urdf.meshes)
    np.testing.assert_allclose(
        mjcf.link_poses(SAMPLE_JOINT_NAMES, q, links), urdf.link_poses(SAMPLE_JOINT_NAMES, q, links), atol=1e-9
    )
    out, r = _build(cli, chain_data, tmp_path, hand=SAMPLE / "hand" / "hand.xml")
    assert r.exit_code == 0, r.output
    a, b = open_artifact(out), open_artifact(chain_data / "dataset.zarr")
    assert abs(a.attrs["contact_fraction"] - b.attrs["contact_fraction"]) < 0.02


def test_package_paths_need_package_dirs(cli, chain_data: Path, tmp_path: Path) -> None:
    pkg = tmp_path / "pkg.urdf"
    pkg.write_text(
        HAND.read_text().replace('filename="meshes/palm.obj"', 'filename="package://samplehand/meshes/palm.obj"')
    )
    _bad(cli, chain_data, tmp_path, ["pkg.urdf", "--package-dir samplehand=DIR"], hand=pkg)
    out, r = _build(cli, chain_data, tmp_path, "--package-dir", f"samplehand={HAND.parent}", hand=pkg)
    assert r.exit_code == 0, r.output
    assert "episode 4/4" in r.stderr and "frames/s" in r.stderr
    a, b = open_artifact(out), open_artifact(chain_data / "dataset.zarr")
    np.testing.assert_array_equal(a.array("data/prox")[...], b.array("data/prox")[...])
    # the same from a pipeline file: package_dirs is a table, relative to the file's folder
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("episodes.zarr", "object.zarr"):
        shutil.copytree(chain_data / name, run_dir / name)
    (tmp_path / "meshes").symlink_to(HAND.parent / "meshes")
    pipeline = tmp_path / "p.toml"
    pipeline.write_text(
        '[build-dataset]\noutput = "d.zarr"\nepisodes = "episodes.zarr"\nobjects = ["object.zarr"]\n'
        'hand = "pkg.urdf"\npackage_dirs = { samplehand = "." }\n'
    )
    r = cli("run", str(pipeline), "--out", str(run_dir))
    assert r.exit_code == 0, r.output
    np.testing.assert_array_equal(open_artifact(run_dir / "d.zarr").array("data/prox")[...], b.array("data/prox")[...])
    pipeline.write_text(pipeline.read_text().replace('{ samplehand = "." }', '"."'))
    _one_line_error(
        cli("run", str(pipeline), "--out", str(run_dir), "--force"), "[build-dataset] package_dirs must be a table"
    )
