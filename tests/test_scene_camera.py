"""The dp3 baseline: the depth camera's scene cloud (maths, recording, the loop) and DP3's architecture."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import record_relocate

from pipelines.errors import PdxError
from pipelines.geometry.point_sampling import farthest_point_indices
from pipelines.learning.normalizer import Normalizer, StreamingStats
from pipelines.learning.stage2 import Stage2Policy, stage2_preset
from pipelines.sim.scene_camera import (
    SceneCameraSetup,
    crop_and_sample,
    depth_to_world,
    fovy_intrinsics,
    free_camera_rotation,
    linear_depth,
    placement_angles,
)


@contextmanager
def _reset_robot(task: str, seed: int) -> Iterator:
    """A simulated robot of ``task`` reset to ``seed`` (the test skips without the simulator), closed after."""
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium_robotics")
    from pipelines.sim.robot import SimRobot
    from pipelines.sim.tasks import task_spec

    robot = SimRobot(task_spec(task))
    try:
        robot.reset(seed)
        yield robot
    finally:
        robot.close()


def test_a_flat_depth_image_back_projects_to_the_plane_it_shows() -> None:
    """A camera 1 m above the floor looking straight down (MuJoCo: along its -z): every pixel at depth 1 m
    lands on z = 0, the centre under the camera, the image's edge at tan(fovy / 2) beside it; pixels at the
    far plane are dropped."""
    K = fovy_intrinsics(45.0, 84)
    depth = np.ones((84, 84))
    depth[0, 0] = 50.0  # nothing there: the far plane
    points = depth_to_world(depth, K, np.array([0.0, 0.0, 1.0]), np.eye(3), far_m=49.0)
    assert len(points) == 84 * 84 - 1
    np.testing.assert_allclose(points[:, 2], 0.0, atol=1e-12)
    half = math.tan(math.radians(22.5)) * (83 / 2) / 42  # pixel centres reach half a pixel short of the edge
    np.testing.assert_allclose(np.abs(points[:, :2]).max(axis=0), [half, half], rtol=1e-9)
    # image row 0 is the top of the picture: MuJoCo's camera y points up, so row 0 lies at +y
    top = depth_to_world(
        np.pad(np.ones((1, 84)), ((0, 83), (0, 0)), constant_values=99.0), K, np.zeros(3), np.eye(3), 49.0
    )
    assert (top[:, 1] > 0).all()


def test_linear_depth_maps_the_buffer_onto_the_clip_planes() -> None:
    np.testing.assert_allclose(linear_depth(np.array([0.0, 1.0]), 0.01, 50.0), [0.01, 50.0])
    mid = linear_depth(np.array([0.5]), 0.01, 50.0)[0]
    assert 0.01 < mid < 0.03  # depth precision lies near the camera: half the buffer is within 2 cm


def test_crop_keeps_the_box_and_repeats_a_small_crop() -> None:
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (20000, 3))  # about 1,250 inside the box
    lo, hi = np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 0.5])
    cloud = crop_and_sample(points, lo, hi, 512)
    assert cloud.shape == (512, 3) and cloud.dtype == np.float32
    assert ((cloud >= lo - 1e-6) & (cloud <= hi + 1e-6)).all()
    assert len(np.unique(cloud, axis=0)) == 512
    # the crop's farthest-point sample from its first point (continuous points: no ties), in the crop's order
    inside = points[((points >= lo) & (points <= hi)).all(axis=1)]
    taken = np.sort(farthest_point_indices(inside[None], 512)[0])
    np.testing.assert_allclose(cloud, inside[taken], atol=1e-7)
    few = crop_and_sample(points[:3] * 0 + 0.1, lo, hi, 8)  # three equal points inside: repeated to 8
    assert few.shape == (8, 3)
    assert crop_and_sample(points, np.array([5.0, 5, 5]), np.array([6.0, 6, 6]), 512) is None


def test_a_placement_gives_the_free_cameras_angles_and_an_upright_rotation() -> None:
    """A camera 1 m out on +x looking back at the origin: azimuth 180 degrees, level; one above it looking down:
    elevation -90. Its rotation looks along its -z at the target with y up, and is a rotation."""
    np.testing.assert_allclose(placement_angles((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (180.0, 0.0, 1.0), atol=1e-12)
    az, el, dist = placement_angles((0.6, -0.5, 0.6), (0.0, 0.0, 0.1))
    R = free_camera_rotation(az, el)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(-R[:, 2] * dist, np.subtract((0.0, 0.0, 0.1), (0.6, -0.5, 0.6)), atol=1e-12)
    assert R[2, 1] > 0 and abs(R[2, 0]) < 1e-12  # up has a +z part, right stays horizontal
    assert placement_angles((0.0, 0.0, 1.0), (0.0, 0.0, 0.0))[1] == pytest.approx(-90.0)


def test_a_setup_round_trips_and_a_model_cameras_reads_as_before_placement() -> None:
    placed = SceneCameraSetup(
        "front-right", (-0.5, -0.4, 0.01), (0.5, 0.5, 0.6), position=(0.6, -0.5, 0.6), look_at=(0.0, 0.0, 0.1)
    )
    assert SceneCameraSetup.from_json(placed.to_json()) == placed
    named = SceneCameraSetup("fixed", (-0.5, -0.4, 0.01), (0.5, 0.5, 0.6))
    assert "position" not in named.to_json() and SceneCameraSetup.from_json(named.to_json()) == named


def test_a_placed_camera_sees_what_a_model_camera_at_its_pose_sees() -> None:
    """The relocate scene's spare camera moved to a placement renders the same cloud as the placed (free)
    camera: the free camera's view and the back-projection agree, in three poses; a placement without its
    look-at point is one line."""
    mujoco = pytest.importorskip("mujoco")
    from pipelines.sim.scene_camera import scene_setup

    with _reset_robot("relocate", 3) as robot:
        model, data = robot.model, robot.data
        spare = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "vil_camera")
        setup = replace(scene_setup(robot.spec), camera="vil_camera", position=None, look_at=None)
        for pos, at in (
            ((0.6, -0.5, 0.6), (0.0, 0.0, 0.1)),
            ((0.5, 0.6, 0.5), (0.05, -0.1, 0.1)),
            ((0.1, -0.2, 1.2), (0.0, 0.0, 0.1)),
        ):
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, free_camera_rotation(*placement_angles(pos, at)[:2]).ravel())
            model.cam_pos[spare], model.cam_quat[spare] = pos, quat
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            fixed = robot.scene_camera(setup).cloud()
            placed = robot.scene_camera(replace(setup, camera="placed", position=pos, look_at=at)).cloud()
            gap = np.linalg.norm(fixed[:, None] - placed[None], axis=2).min(axis=1)
            assert gap.max() < 1e-4, (pos, gap.max())
        with pytest.raises(PdxError, match="scene camera 'half': a placed camera needs both a position and a look-at"):
            robot.scene_camera(replace(setup, camera="half", position=(0.6, -0.5, 0.6)))
        with pytest.raises(PdxError, match="scene camera 'blind': its position is its look-at point"):
            robot.scene_camera(replace(setup, camera="blind", position=(0.1, 0.1, 0.1), look_at=(0.1, 0.1, 0.1)))


def _dp3_policy(preset: str, state_dim: int = 30, action_dim: int = 30) -> Stage2Policy:
    norm = Normalizer()
    for key, width in (("scene_cloud", 3), ("state", state_dim), ("action", action_dim)):
        stats = StreamingStats(width)
        stats.update(np.stack([-np.ones(width), np.ones(width)]))
        norm.fit(key, stats, "limits")
    with torch.device("meta"):  # the default preset's U-Net holds about 250 M weights: shapes only
        return Stage2Policy(stage2_preset(preset, "dp3"), action_dim, norm, state_dim=state_dim)


def test_dp3_at_the_default_preset_has_dp3s_layer_sizes() -> None:
    """DP3 as published (dp3.yaml, pointnet_extractor.py): per-point MLP 3 -> 64 -> 128 -> 256, LayerNorm and
    ReLU after each, max-pool, linear to 64 with LayerNorm; a 64-wide state MLP; 2 observation steps, a horizon of
    4 of which 3 actions run; a FiLM U-Net of (512, 1024, 2048) channels; x0 prediction; 10 DDIM steps; no stage
    1, no proximity, no gate."""
    policy = _dp3_policy("default")
    p = policy.cfg.policy
    assert (p.variant, p.obs_horizon, p.horizon, p.action_horizon) == ("dp3", 2, 4, 3)
    assert (p.prediction, p.inference_steps, p.train_steps) == ("sample", 10, 100)
    points = policy.encoder.points
    linears = [m for m in [points.xyz, *points.point_mlp] if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 64), (64, 128), (128, 256)]
    assert points.code is None  # xyz alone
    norms = [m.normalized_shape[0] for m in [*points.point_mlp, *points.final] if isinstance(m, torch.nn.LayerNorm)]
    assert norms == [64, 128, 256]
    assert sum(isinstance(m, torch.nn.ReLU) for m in points.point_mlp) == 2  # the third acts after the pool
    assert [type(m) for m in points.project] == [torch.nn.Linear, torch.nn.LayerNorm]
    assert (points.project[0].in_features, points.project[0].out_features) == (256, 64)
    state = [m for m in policy.encoder.state if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in state] == [(30, 64), (64, 64)]
    down = [blocks[0].second[0].out_channels for blocks in policy.denoiser.down]
    assert down == [512, 1024, 2048]
    film = policy.denoiser.down[0][0].film[1]
    assert film.in_features == 128 + 2 * (64 + 64)  # step embedding + 2 frames of [point, state] features
    assert policy.stage1 is None and not policy.variant.proximity and not policy.variant.gate
    # pdx's choice: it validates with its DDIM samples, every sample_every epochs (train_stage2's val_every)
    assert (policy.cfg.optim.val_every, stage2_preset("default").optim.val_every) == (10, 1)


def test_dp3_refuses_the_geometry_condition() -> None:
    with pytest.raises(PdxError, match="scene cloud, which has no parts"):
        norm = SimpleNamespace()
        cfg = stage2_preset("tiny", "dp3")
        cfg.policy.geometry_condition = True
        Stage2Policy(cfg, 30, norm, state_dim=30)


@pytest.fixture(scope="module")
def scene_chain(tmp_path_factory) -> dict[str, Path]:
    """Two Relocate episodes recorded with the scene cloud (exact object poses, to check the camera against), their
    dataset and a dp3 policy trained 3 steps."""
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium_robotics")
    from typer.testing import CliRunner

    from pdx_cli.main import app

    out = tmp_path_factory.mktemp("scene")
    chain = record_relocate(out, hand_points=64, object_points=32, scene_cloud=True, exact_poses=True)
    dataset = chain["dataset"]
    args = ["train", "stage2", str(dataset), "--variant", "dp3", "--preset", "tiny", "--epochs", "1"]
    r = CliRunner().invoke(app, [*args, "--max-steps", "3", "-o", str(out / "dp3.zarr")])
    assert r.exit_code == 0, r.output
    return {**chain, "policy": out / "dp3.zarr", "out": out}


def test_a_trained_dp3_policy_loads_back_and_plans_from_scene_clouds(scene_chain: dict[str, Path]) -> None:
    """The artifact holds the trained weights (load_policy gives the checkpoint's EMA weights bit for bit), and the
    runner plans T_a actions from 2 frames of ``scene_cloud`` and state; an interaction cloud alone is refused."""
    from pipelines.artifacts import SCENE_CLOUD, open_artifact
    from pipelines.learning.model_io import load_policy
    from pipelines.learning.policy import PolicyRunner

    path = scene_chain["policy"]
    art = open_artifact(path)
    assert art.attrs["variant"] == "dp3" and [i.role for i in art.meta.inputs] == ["dataset"]
    stored = torch.load(path.parent / f"{path.name}.ckpt", weights_only=False)["ema"]["model"]
    policy = load_policy(path)
    for key, value in policy.state_dict().items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, stored[key]), key
    data = open_artifact(scene_chain["dataset"])
    runner = PolicyRunner(policy)
    history = {"scene_cloud": data.read(SCENE_CLOUD, slice(0, 2)), "state": data.read("data/state", slice(0, 2))}
    actions = runner.predict_action_chunk(history)
    assert actions.shape == (3, data.read("data/action").shape[1]) and np.isfinite(actions).all()  # DP3 runs 3
    with pytest.raises(PdxError, match="observation history lacks 'scene_cloud'"):
        runner.predict_action_chunk(
            {"point_cloud": data.read("data/point_cloud", slice(0, 2)), "state": history["state"]}
        )


def test_a_recorded_scene_cloud_sees_the_ball_inside_the_workspace(scene_chain: dict[str, Path]) -> None:
    """The recording's scene cloud: one 512-point cloud per frame inside the task's workspace box, passed
    through to the dataset unchanged; at the first frame the ball (radius 3.5 cm) lies on the table in view,
    so the nearest scene points sit on its surface, and the goal sphere is in the cloud. The camera placed
    at the front right keeps the ball in view while the hand reaches for it (the model's cameras saw it on
    about a quarter of those frames)."""
    from pipelines.artifacts import SCENE_CLOUD, open_artifact
    from pipelines.sim.tasks import task_spec

    episodes, dataset = open_artifact(scene_chain["episodes"]), open_artifact(scene_chain["dataset"])
    cloud = episodes.read(SCENE_CLOUD)
    assert cloud.shape == (episodes.read("data/joint_pos").shape[0], 512, 3)
    lo, hi = task_spec("relocate").workspace
    assert ((cloud >= np.array(lo) - 1e-5) & (cloud <= np.array(hi) + 1e-5)).all()
    np.testing.assert_array_equal(dataset.read(SCENE_CLOUD), cloud)
    attrs = dataset.array(SCENE_CLOUD).attrs
    assert (attrs["camera"], attrs["position"], attrs["look_at"]) == ("front-right", [0.6, -0.5, 0.6], [0, 0, 0.1])
    poses = episodes.read("data/object_pose")
    nearest = np.sort(np.linalg.norm(cloud[0] - poses[0, 0, :3, 3], axis=1))[:5]
    assert nearest[0] > 0.025 and nearest[-1] < 0.05
    reaching = np.flatnonzero(poses[:, 0, 2, 3] < 0.04)  # the ball still on the table (its centre 3.5 cm up)
    on_ball = (np.linalg.norm(cloud[reaching] - poses[reaching, None, 0, :3, 3], axis=2) < 0.05).sum(axis=1)
    assert len(reaching) > 50 and (on_ball >= 3).mean() > 0.9, (on_ball >= 3).mean()
    # the goal: the target site (a 7 cm sphere, translucent in the scene) is drawn opaque for the depth camera,
    # its points on its surface
    assert dataset.array(SCENE_CLOUD).attrs["opaque_sites"] == ["target"]
    starts = np.r_[0, episodes.read("meta/episode_ends")[:-1]]
    for s in starts:
        target = episodes.read("data/object_pose")[s, 1, :3, 3]
        off = np.abs(np.linalg.norm(cloud[s] - target, axis=1) - 0.07)
        assert (off < 0.01).sum() >= 20, s
        # one depth sample at each pixel's centre, where the back-projection puts it: on the sphere to a
        # fraction of a millimetre (a multisampled render's off-centre samples: 1-2 mm)
        assert np.median(off[off < 0.02]) < 7e-4, (s, np.median(off[off < 0.02]))


def test_hammers_placed_camera_keeps_the_hammer_in_view_while_the_hand_grips_it() -> None:
    """Over the expert's grip and lift (every 4th of frames 40-120 of seed 0) the front-left camera shows at
    least 3 points within 5 cm of the hammer's centre on over 90 % of the frames; the model's `fixed` camera,
    whose view the closing hand blocks, on under half of them."""
    mujoco = pytest.importorskip("mujoco")
    from pipelines.sim.experts import EXPERTS
    from pipelines.sim.scene_camera import scene_setup

    with _reset_robot("hammer", 0) as robot:
        setup = scene_setup(robot.spec)
        assert setup.camera == "front-left" and setup.position is not None
        cameras = [
            robot.scene_camera(setup),
            robot.scene_camera(replace(setup, camera="fixed", position=None, look_at=None)),
        ]
        hammer = mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_BODY, "Object")
        expert = EXPERTS["hammer"]()
        expert.reset(robot)
        seen = []
        for t in range(120):
            if t >= 40 and t % 4 == 0:
                centre = robot.data.xpos[hammer]
                seen.append([(np.linalg.norm(c.cloud() - centre, axis=1) < 0.05).sum() >= 3 for c in cameras])
            robot.step(expert.act(robot))
        placed, fixed = np.mean(seen, axis=0)
        assert placed > 0.9 and fixed < 0.5, (placed, fixed)


def test_a_camera_that_sees_nothing_of_the_workspace_is_one_line() -> None:
    with _reset_robot("relocate", 0) as robot:
        camera = robot.scene_camera(SceneCameraSetup("fixed", (2.0, 2.0, 2.0), (3.0, 3.0, 3.0)))
        with pytest.raises(PdxError, match="scene camera 'fixed' sees no point inside the workspace box"):
            camera.cloud()
        with pytest.raises(PdxError, match="no such camera .cameras: fixed, vil_camera"):
            robot.scene_camera(SceneCameraSetup("top", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)))


def _points_on_capsule(points: np.ndarray, data, model, geom: int) -> int:
    """How many ``points`` lie on the capsule ``geom`` (within 5 mm of its radius, off its end caps)."""
    local = (points - data.geom_xpos[geom]) @ data.geom_xmat[geom].reshape(3, 3)
    radius, half = model.geom_size[geom][:2]
    on = (np.abs(local[:, 2]) < 0.8 * half) & (np.linalg.norm(local[:, :2], axis=1) < radius + 0.005)
    return int(on.sum())


def test_pens_translucent_pen_and_target_are_drawn_opaque_for_the_depth_render_only() -> None:
    """Pen's pen (alpha 0.6) and target pen (0.3): opaque for the depth camera, a solid object shows three
    times the points on its shaft; the model's colours are left as they were."""
    mujoco = pytest.importorskip("mujoco")
    from pipelines.sim.scene_camera import scene_setup

    with _reset_robot("pen", 0) as robot:
        model, data = robot.model, robot.data
        shafts = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("pen", "target")]
        before = model.geom_rgba[shafts, 3].copy()
        setup = scene_setup(robot.spec)
        assert setup.opaque_bodies == ("Object", "target")
        seen = [_points_on_capsule(robot.scene_camera(setup).cloud(), data, model, g) for g in shafts]
        unseen = [
            _points_on_capsule(robot.scene_camera(replace(setup, opaque_bodies=())).cloud(), data, model, g)
            for g in shafts
        ]
        assert np.allclose(model.geom_rgba[shafts, 3], before)
        assert seen[0] >= 40 and seen[1] >= 30, seen
        assert seen[0] > 2 * unseen[0] and seen[1] > unseen[1], (seen, unseen)
        with pytest.raises(PdxError, match="no body 'ghost' to draw opaque"):
            robot.scene_camera(replace(setup, opaque_bodies=("ghost",)))


def test_the_loop_shows_a_dp3_policy_its_scene_cloud_and_holds_it_through_an_occlusion(
    scene_chain: dict[str, Path],
) -> None:
    """In the loop a scene-cloud policy gets each robot's camera cloud (not the interaction cloud); an occlusion
    window from the contact onset holds the window's first cloud, and the camera's live cloud returns after."""
    from pipelines.artifacts import open_artifact
    from pipelines.dataset.interaction import scene_of_dataset
    from pipelines.evaluation.closed_loop import Occlusion, sim_rollouts
    from pipelines.sim.experts import EXPERTS
    from pipelines.sim.robot import SimRobot
    from pipelines.sim.tasks import task_spec
    from pipelines.sim.tracker import TrackerModel

    spec = task_spec("relocate")
    robots = [SimRobot(spec)]
    expert = EXPERTS["relocate"]()

    class ExpertController:  # drives the robot as the expert would, and keeps what the loop showed it
        seen: list[np.ndarray] = []

        def reset(self, episodes: list[int]) -> None:
            expert.reset(robots[0])

        def step_batch(self, clouds: np.ndarray, states: np.ndarray) -> list[SimpleNamespace]:
            self.seen.append(clouds[0].copy())
            return [SimpleNamespace(action=expert.act(robots[0]), mode="normal", e_dyn=np.nan, timings={"step": 0.0})]

    try:
        cameras = [robots[0].scene_camera()]
        ctrl = ExpertController()
        scene = scene_of_dataset(open_artifact(scene_chain["dataset"]))
        window = Occlusion(20)
        (ep,) = sim_rollouts(
            robots, scene, ctrl, [0], 0.05, TrackerModel(exact=True), np.array([True, False]), window, cameras=cameras
        )
    finally:
        robots[0].close()
    seen = np.stack(ctrl.seen)
    assert seen.shape == (spec.episode_steps, 512, 3) and ep.onset is not None
    t = ep.onset
    for k in range(t, t + 20):
        np.testing.assert_array_equal(seen[k], seen[t])
    assert not np.array_equal(seen[t + 20], seen[t]) and not np.array_equal(seen[t - 1], seen[t])


def test_dp3_bad_inputs_are_one_line(cli, scene_chain: dict[str, Path], tmp_path: Path) -> None:
    """dp3 on a dataset without a scene cloud, and a dp3 policy evaluated with such a dataset: one line each."""
    pytest.importorskip("mujoco")
    plain = record_relocate(tmp_path, hand_points=64, object_points=32)["dataset"]
    out = tmp_path / "dp3.zarr"
    r = cli("train", "stage2", str(plain), "--variant", "dp3", "--preset", "tiny", "--max-steps", "1", "-o", str(out))
    assert r.exit_code == 2 and not out.exists()
    assert len(r.stderr.strip().splitlines()) == 1
    assert (
        str(plain) in r.stderr
        and "reads the scene cloud (data/scene_cloud)" in r.stderr
        and "--scene-cloud" in r.stderr
    )
    ev = tmp_path / "ev.zarr"
    r = cli(
        "eval",
        "sim",
        str(scene_chain["policy"]),
        "--task",
        "relocate",
        "--episodes",
        "1",
        "--dataset",
        str(plain),
        "-o",
        str(ev),
    )
    assert r.exit_code == 2 and not ev.exists()
    assert len(r.stderr.strip().splitlines()) == 1
    assert str(plain) in r.stderr and "reads a scene cloud, but this dataset has none" in r.stderr
    r = cli("eval", "offline", str(scene_chain["policy"]), str(scene_chain["dataset"]), "-o", str(ev))
    assert r.exit_code == 2 and not ev.exists()
    assert len(r.stderr.strip().splitlines()) == 1 and "evaluate it in the loop (pdx eval sim)" in r.stderr
