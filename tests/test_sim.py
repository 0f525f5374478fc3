"""pdx sim: the servo and IK, the Relocate expert, recording through the real-data path, the closed loop."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import record_relocate
from fuzz import PER_READER, eval_table, inspectors, rerun_viz, run_cases
from typer.testing import CliRunner

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")

from pdx_cli.main import app  # noqa: E402
from pipelines.artifacts import SIM_EVALUATION, open_artifact  # noqa: E402
from pipelines.dataset.interaction import compute_frames  # noqa: E402
from pipelines.errors import PdxError  # noqa: E402
from pipelines.evaluation.closed_loop import SimEvalConfig, _check_robot, evaluate_sim, scene_from_dataset  # noqa: E402
from pipelines.ingest.step import load_episodes  # noqa: E402
from pipelines.sim.experts import EXPERTS, DoorExpert, HammerExpert  # noqa: E402
from pipelines.sim.record import RecordRequest, expert_rollout, run_record, solves_under_half  # noqa: E402
from pipelines.sim.robot import SimRobot  # noqa: E402
from pipelines.sim.servo import servo_ctrl  # noqa: E402
from pipelines.sim.tasks import task_spec  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _tiny_stage2(dataset: Path, stage1: Path, out: Path, *options: str) -> list[str]:
    """``pdx train stage2`` of the tiny preset for 3 steps."""
    tiny = ["--preset", "tiny", "--epochs", "1", "--max-steps", "3"]
    return ["train", "stage2", str(dataset), "--stage1", str(stage1), *tiny, *options, "-o", str(out)]


@pytest.fixture(scope="session")
def sim_chain(tmp_path_factory) -> dict[str, Path]:
    """Two recorded Relocate episodes, their dataset and a briefly trained tiny policy."""
    out = tmp_path_factory.mktemp("sim")
    chain = record_relocate(out, hand_points=128, object_points=64)
    dataset = chain["dataset"]
    runner = CliRunner()
    for args in (
        [
            "train",
            "stage1",
            str(dataset),
            "--preset",
            "tiny",
            "--epochs",
            "1",
            "--max-steps",
            "3",
            "-o",
            str(out / "stage1.zarr"),
        ],
        _tiny_stage2(dataset, out / "stage1.zarr", out / "policy.zarr"),
    ):
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
    return {**chain, "policy": out / "policy.zarr", "out": out}


def test_an_expert_is_refused_once_its_tries_show_it_solves_under_half() -> None:
    """The one-sided binomial test at 5 %: an expert that solved half would solve 0 of 5 with probability 1/32."""
    assert not solves_under_half(0, 4) and solves_under_half(0, 5)  # 1/16, then 1/32
    assert not solves_under_half(2, 5)  # 1/2: an expert at 55 % does this four times in ten
    assert not solves_under_half(15, 40) and solves_under_half(14, 40)  # 0.077 against 0.040
    assert not solves_under_half(25, 50)


def test_a_recording_whose_expert_keeps_failing_is_refused_and_writes_nothing(monkeypatch, tmp_path: Path) -> None:
    import pipelines.sim.record as record

    def failing(robot, req, say):
        for seed in range(req.seed, req.seed + 100):
            yield seed, SimpleNamespace(success=lambda rule, spec: False)

    monkeypatch.setattr(record, "_rollouts", failing)
    out = tmp_path / "rel.zarr"
    with pytest.raises(PdxError, match="the expert solved only 0 of 5 episodes, under half of its tries"):
        run_record(RecordRequest(task="relocate", episodes=3), out)
    assert not out.exists()


def test_servo_ctrl_inverts_the_actuator_law() -> None:
    rng = np.random.default_rng(0)
    q_des, q, qd, bias_f = rng.normal(size=(4, 6))
    gain, bias = np.full(6, 500.0), np.full(6, -200.0)
    kp, kd = np.full(6, 800.0), np.full(6, 80.0)
    ctrl = servo_ctrl(q_des, q, qd, bias_f, gain, bias, kp, kd)
    applied = gain * ctrl + bias * q
    np.testing.assert_allclose(applied, (200.0 + kp) * (q_des - q) - kd * qd + bias_f)


def test_ik_reaches_a_reachable_point() -> None:
    robot = SimRobot(task_spec("relocate"))
    try:
        robot.reset(0)
        site = robot.site_id("S_grasp")
        target = robot.data.site_xpos[site] + np.array([0.05, 0.04, -0.03])
        q = robot.reach(site, target)
        robot.scratch.qpos[:] = robot.data.qpos
        robot.scratch.qpos[robot.qadr[robot.arm]] = q
        robot.mujoco.mj_kinematics(robot.model, robot.scratch)
        assert np.linalg.norm(robot.scratch.site_xpos[site] - target) < 1e-3
    finally:
        robot.close()


def test_ik_brings_a_point_held_in_a_body_to_a_target() -> None:
    """The IK of a point fixed in a body's frame (a tool held in the palm) puts it where known joint values
    put it, and a site's IK is the IK of its point in its body."""
    robot = SimRobot(task_spec("hammer"))
    try:
        robot.reset(0)
        m, mj, s = robot.model, robot.mujoco, robot.scratch
        palm = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "palm")
        point, joints = np.array([0.02, -0.05, 0.1]), ("ARRx", "ARRy", "WRJ1", "WRJ0")
        adr = [robot.qadr[robot.joint_names.index(j)] for j in joints]

        def held(q: np.ndarray) -> np.ndarray:
            s.qpos[:] = robot.data.qpos
            s.qpos[adr] = q
            mj.mj_kinematics(m, s)
            return s.xpos[palm] + s.xmat[palm].reshape(3, 3) @ point

        target = held(np.array([0.1, -0.15, -0.2, 0.3]))
        assert np.linalg.norm(held(robot.reach_point(palm, point, target, joints)) - target) < 1e-3
        site = robot.site_id("S_grasp")
        by_site = robot.reach(site, target, joints)
        by_point = robot.reach_point(int(m.site_bodyid[site]), m.site_pos[site], target, joints)
        np.testing.assert_allclose(by_site, by_point)
    finally:
        robot.close()


def test_recording_is_what_ingest_would_write(sim_chain: dict[str, Path]) -> None:
    ep = load_episodes(sim_chain["episodes"])
    assert ep.joint_names == ep.action_names and ep.joint_names[:6] == ["ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz"]
    assert ep.object_names == ["Object", "target"] and ep.pose_valid.all()
    assert list(ep.episode_ends) == [200, 400] and sorted(ep.split) == [0, 1]
    np.testing.assert_allclose(np.diff(ep.timestamp[:200]), 0.01)
    ball = ep.object_pose[:, 0, :3, 3]
    assert abs(ball[0, 2] - 0.035) < 0.01  # resting on the table (as the tracker measures it: 3 mm error)
    assert ball[150:200, 2].min() > 0.1  # carried up towards the target
    art = open_artifact(sim_chain["episodes"])
    assert art.attrs["expert_success"] == 1.0 and art.attrs["task"] == "relocate"
    obj = open_artifact(sim_chain["Object"])
    assert obj.attrs["method"] == "known-geometry" and obj.attrs["kappa"] == 1.0
    radius = np.linalg.norm(obj.array("vertices")[...], axis=1)
    np.testing.assert_allclose(radius, 0.035, rtol=1e-6)  # the ball's sphere geom, metres
    goal = ep.object_pose[:, 1, :3, 3]
    assert np.ptp(goal[:200], axis=0).max() < 1e-12  # the target stands still in an episode
    assert not np.allclose(goal[0], goal[200])  # and moves between episodes (reset draws it)
    assert 0.15 <= goal[0, 2] <= 0.35
    target = open_artifact(sim_chain["target"])
    np.testing.assert_allclose(np.linalg.norm(target.array("vertices")[...], axis=1), 0.07, rtol=1e-6)


def test_a_recording_holds_the_tracked_poses_and_exact_ones_on_request(tmp_path: Path) -> None:
    """The default recording's object poses are what the loop's tracker reports at each frame; ``interpolate``
    holds the tracker's 10 Hz samples interpolated by ingest's synchronisation (millimetres off the truth);
    ``--exact-poses`` records the simulator's; goals are exact in all three."""
    import dataclasses

    from pipelines.sim.tracker import TRACKER_STREAM, LoopTracker, TrackerModel

    exact = run_record(
        RecordRequest("relocate", episodes=1, val_fraction=0.0, tracker=TrackerModel(exact=True)),
        tmp_path / "exact.zarr",
        tmp_path / "assets",
    )
    smooth = TrackerModel(recording="interpolate")
    run_record(
        RecordRequest("relocate", episodes=1, val_fraction=0.0, tracker=smooth), tmp_path / "tracked.zarr", exact.assets
    )
    run_record(RecordRequest("relocate", episodes=1, val_fraction=0.0), tmp_path / "causal.zarr", exact.assets)
    a, b, c = (load_episodes(tmp_path / f"{name}.zarr") for name in ("exact", "tracked", "causal"))
    np.testing.assert_array_equal(a.joint_pos, b.joint_pos)  # the same episode
    np.testing.assert_array_equal(a.object_pose[:, 1], b.object_pose[:, 1])  # the goal: known, not tracked
    err = (b.object_pose[:, 0, :3, 3] - a.object_pose[:, 0, :3, 3])[b.pose_valid[:, 0]]
    assert b.pose_valid[:, 0].mean() > 0.95 and 0.001 < err.std() < 0.004 and np.abs(err).max() < 0.03
    assert open_artifact(tmp_path / "tracked.zarr").meta.params["tracker"]["rate_hz"] == 10.0
    # the default: frame by frame what the loop's tracker of that seed reports for the true poses
    default = dataclasses.replace(smooth, recording="causal")
    assert open_artifact(tmp_path / "causal.zarr").meta.params["tracker"] == dataclasses.asdict(default)
    seed, T, dt = int(a.episodes[0]["seed"]), len(a.joint_pos), float(np.diff(a.timestamp[:2])[0])
    loop = LoopTracker(default, np.array([True, False]), dt, T, np.random.default_rng([seed, TRACKER_STREAM]))
    seen = np.stack([loop.observe(t, a.object_pose[t])[0] for t in range(T)])
    np.testing.assert_allclose(c.object_pose, seen, atol=1e-9)


def test_goal_points_enter_the_cloud_not_the_proximity(sim_chain: dict[str, Path]) -> None:
    dataset = open_artifact(sim_chain["dataset"])
    assert list(dataset.root["meta"].attrs["goal_names"]) == ["target"]
    part = dataset.array("meta/point_part")[...]
    assert (part == -2).sum() == 64  # the goal's samples, own part code
    scene = scene_from_dataset(dataset, "relocate")
    ep = load_episodes(sim_chain["episodes"])
    q, poses = ep.joint_pos[:1], ep.object_pose[:1].copy()
    base = compute_frames(scene, q, poses, np.ones((1, 2), bool))
    cloud = dataset.array("data/point_cloud")[0]
    np.testing.assert_allclose(cloud[part == -2].mean(0), ep.object_pose[0, 1, :3, 3], atol=0.01)
    # the goal moved onto the hand: its points move, the proximity does not change
    palm = base.point_cloud[0, :128].mean(0)
    poses[0, 1, :3, 3] = palm
    moved = compute_frames(scene, q, poses, np.ones((1, 2), bool))
    assert np.abs(moved.point_cloud[0, part == -2] - base.point_cloud[0, part == -2]).max() > 0.05
    np.testing.assert_array_equal(moved.prox, base.prox)


def test_replayed_episode_rebuilds_the_dataset_cloud(sim_chain: dict[str, Path]) -> None:
    """The simulator is deterministic and the loop's cloud is build-dataset's: replaying the recorded
    actions from the recorded seed reproduces the stored joint positions and clouds."""
    dataset = open_artifact(sim_chain["dataset"])
    scene = scene_from_dataset(dataset, "relocate")
    ep = load_episodes(sim_chain["episodes"])
    robot = SimRobot(task_spec("relocate"))
    try:
        obs = robot.reset(int(ep.episodes[0]["seed"]))
        for t in (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10):
            np.testing.assert_allclose(obs.joint_pos, ep.joint_pos[t], atol=1e-9)
            # the recorded object poses are the tracker's: rebuilt from them, the cloud is the dataset's
            block = compute_frames(scene, obs.joint_pos[None], ep.object_pose[t][None], np.ones((1, 2), bool))
            np.testing.assert_allclose(block.point_cloud[0], dataset.array("data/point_cloud")[t], atol=1e-6)
            robot.step(ep.action[t])
            obs = robot.observe()
    finally:
        robot.close()


def test_damaged_sim_evaluations_are_one_line_for_every_reader(sim_chain: dict[str, Path], tmp_path: Path) -> None:
    """The fuzzer of tests/fuzz.py on the one kind the README chain does not make (one kept rollout, so that
    the rerun view has frames to rebuild)."""
    cfg = SimEvalConfig(task="relocate", episodes=1, seeds=[0], occlusion_s=[0.25], occlusion_episodes=1, frames=1)
    art = tmp_path / "sim_eval.zarr"
    evaluate_sim(sim_chain["policy"], art, cfg)
    failures = run_cases(art, [*inspectors(), *eval_table(), *rerun_viz()], tmp_path / "scratch", PER_READER)
    assert not failures, "\n".join(failures)


def test_batched_closed_loop_gives_each_episode_its_sequential_result(
    sim_chain: dict[str, Path], tmp_path: Path
) -> None:
    """Episodes stepped in lockstep (one batched policy call per frame, a partial last batch) end as they
    do one at a time: the same successes, goal steps and Dream fractions, the kept rollout's joints within
    float noise, the occlusion runs alike."""
    cfg = SimEvalConfig(task="relocate", episodes=3, seeds=[0], occlusion_s=[0.25], occlusion_episodes=2, frames=1)
    alone = evaluate_sim(sim_chain["policy"], tmp_path / "alone.zarr", dataclasses.replace(cfg, batch=1))
    batched = evaluate_sim(sim_chain["policy"], tmp_path / "batched.zarr", dataclasses.replace(cfg, batch=2))
    assert alone.headline["batch"] == 1 and batched.headline["batch"] == 2
    a, b = open_artifact(tmp_path / "alone.zarr"), open_artifact(tmp_path / "batched.zarr")
    for name in ("episodes/success", "episodes/goal_steps", "episodes/env_seed", "occlusion/success"):
        np.testing.assert_array_equal(a.read(name), b.read(name), err_msg=name)
    np.testing.assert_allclose(a.read("episodes/dream_fraction"), b.read("episodes/dream_fraction"), atol=1e-6)
    np.testing.assert_allclose(a.read("rollouts/joint_pos"), b.read("rollouts/joint_pos"), atol=1e-4)
    np.testing.assert_allclose(a.read("rollouts/action"), b.read("rollouts/action"), atol=1e-4)


def test_closed_loop_evaluation_artifact(sim_chain: dict[str, Path]) -> None:
    # more occlusion episodes than --episodes: the first seed's next environments
    cfg = SimEvalConfig(task="relocate", episodes=2, seeds=[0, 1], occlusion_s=[0.25], occlusion_episodes=3, frames=0)
    out = sim_chain["out"] / "eval.zarr"
    outcome = evaluate_sim(sim_chain["policy"], out, cfg)
    art = open_artifact(out, SIM_EVALUATION)
    assert art.array("episodes/success").shape == (2, 2) and art.array("occlusion/success").shape == (1, 2, 3)
    seeds = art.array("episodes/env_seed")[...]
    assert len(np.unique(seeds)) == 4 and seeds.min() >= 100_000  # never a recorded seed
    h = outcome.headline
    assert h["success_rule"] == "steps" and 0.0 <= h["success_mean"] <= 1.0 and "success_mean_end" in h
    assert [r["dream"] for r in h["occlusion"]] == [False, True]
    # the default tau rule: the seed's 1 cm end-effector figure, floored at the FDM's clean p99 error
    assert h["tau_dyn_rule"] == "ee-1cm-floor"
    assert h["tau_dyn"] == pytest.approx(max(h["tau_dyn_ee_1cm"], h["tau_dyn_percentile"]))
    assert evaluate_sim(sim_chain["policy"], out, cfg).up_to_date
    # no occlusion episodes: no occlusion rows (this was a NaN in the headline)
    none = dataclasses.replace(cfg, episodes=1, seeds=[0], occlusion_episodes=0)
    h = evaluate_sim(sim_chain["policy"], sim_chain["out"] / "eval0.zarr", none).headline
    occ = open_artifact(sim_chain["out"] / "eval0.zarr", SIM_EVALUATION).array("occlusion/success")
    assert h["occlusion"] == [] and occ.shape == (0, 2, 0)


def test_door_frame_round_trip_and_known_points() -> None:
    expert = DoorExpert()
    expert.hinge = np.array([0.3, 0.28, 0.3])
    np.testing.assert_allclose(expert.door_point(0.0, 0.5, 0.0, 0.1), [-0.2, 0.28, 0.4])  # the closed edge
    np.testing.assert_allclose(expert.door_point(np.pi / 2, 0.5, 0.0, 0.0), [0.3, -0.22, 0.3], atol=1e-12)
    p = np.array([0.1, -0.05, 0.45])
    for angle in (0.0, 0.7, 1.5):
        np.testing.assert_allclose(expert.door_point(angle, *expert.in_door_frame(angle, p)), p, atol=1e-12)


def test_door_expert_opens_the_door_and_records_both_bodies(tmp_path: Path) -> None:
    """One Door episode end to end: the expert solves it (both rules), the door and its latch are
    recorded as tracked objects with their meshes, and the hand file is the 4-joint forearm's."""
    spec = task_spec("door")
    robot = SimRobot(spec)
    try:
        roll = expert_rollout(robot, DoorExpert(), 0)
    finally:
        robot.close()
    assert roll.success("steps", spec) and roll.success("end", spec)
    episodes, assets = tmp_path / "door.zarr", tmp_path / "assets"
    rec = run_record(RecordRequest("door", episodes=1, val_fraction=0.0), episodes, assets)
    ep = load_episodes(episodes)
    assert ep.object_names == ["door", "latch"] and ep.joint_names[:4] == ["ARTz", "ARRx", "ARRy", "ARRz"]
    np.testing.assert_allclose(ep.joint_pos, roll.joint_pos)  # the same episode as the benchmark's
    hinge_turn = np.arccos(np.clip(ep.object_pose[-1, 0, 0, 0], -1, 1))  # door body's rotation about z
    assert hinge_turn > 1.35
    extent = np.ptp(open_artifact(rec.assets["door"]).array("vertices")[...], axis=0)
    assert extent[2] == pytest.approx(0.5, abs=1e-6)  # the panel is 0.5 m tall
    assert 'name="ARTz"' in rec.assets["hand"].read_text()


def test_hammer_expert_drives_the_nail_and_records_hammer_board_and_nail(tmp_path: Path) -> None:
    """One Hammer episode end to end: the expert drives the nail home (both rules; the nail slides the
    8.1 cm the goal needs), and the hammer, the board and the nail are tracked objects with their meshes."""
    spec = task_spec("hammer")
    robot = SimRobot(spec)
    try:
        roll = expert_rollout(robot, HammerExpert(), 5)
        mj, m = robot.mujoco, robot.model
        slide = robot.data.qpos[m.jnt_qposadr[mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "nail_dir")]]
    finally:
        robot.close()
    assert roll.success("steps", spec) and roll.success("end", spec) and slide > 0.081
    episodes, assets = tmp_path / "hammer.zarr", tmp_path / "assets"
    rec = run_record(RecordRequest("hammer", episodes=1, seed=5, val_fraction=0.0), episodes, assets)
    ep = load_episodes(episodes)
    assert ep.object_names == ["Object", "nail_board", "nail"] and ep.joint_names[:2] == ["ARRx", "ARRy"]
    np.testing.assert_allclose(ep.joint_pos, roll.joint_pos)
    lifted = ep.object_pose[:, 0, 2, 3].max() - ep.object_pose[0, 0, 2, 3]
    assert lifted > 0.05  # the hammer left the table
    extent = np.ptp(open_artifact(rec.assets["Object"]).array("vertices")[...], axis=0)
    assert extent[0] == pytest.approx(0.335, abs=1e-3)  # handle end to the head's far side
    assert 'name="ARRy"' in rec.assets["hand"].read_text()


def test_record_with_workers_is_the_one_process_recording(tmp_path: Path) -> None:
    """``--workers 2`` runs the episodes in two processes and writes what one process writes."""
    one, two = tmp_path / "one.zarr", tmp_path / "two.zarr"
    run_record(RecordRequest("hammer", episodes=3, val_fraction=0.0), one, tmp_path / "assets")
    outcome = run_record(RecordRequest("hammer", episodes=3, val_fraction=0.0, workers=2), two, tmp_path / "assets")
    assert outcome.kept == 3 and outcome.tries == 3
    a, b = load_episodes(one), load_episodes(two)
    for field in ("joint_pos", "action", "object_pose"):
        np.testing.assert_allclose(getattr(b, field), getattr(a, field), atol=1e-9)
    assert open_artifact(two).meta.params == open_artifact(one).meta.params  # the same recipe


def test_a_recording_that_loses_a_worker_names_the_seeds_and_writes_nothing(tmp_path: Path) -> None:
    import psutil

    out = tmp_path / "pen.zarr"
    pdx = str(Path(sys.executable).with_name("pdx"))
    # more episodes than two workers record before the kill (a Pen episode of its policy expert: under a second)
    cmd = [pdx, "sim", "record", "pen", "-n", "1000", "--workers", "2", "-o", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        workers: list[psutil.Process] = []
        deadline = time.monotonic() + 180
        while len(workers) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "the workers never started"
            kids = psutil.Process(proc.pid).children(recursive=True)
            workers = [k for k in kids if "spawn_main" in " ".join(k.cmdline())]
            time.sleep(0.2)
        time.sleep(3.0)  # both are recording
        workers[0].kill()
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2 and err.count("\n") == 1, err
    assert "a worker process died" in err and re.search(r"while these ran: seed \d+, seed \d+", err), err
    assert not out.exists()


def test_expert_success_is_measured_by_both_rules() -> None:
    from pipelines.sim.record import Rollout

    spec = task_spec("relocate")
    achieved = np.zeros(200, bool)
    achieved[150:190] = True  # held 40 steps, then dropped
    r = Rollout(np.zeros((200, 1)), np.zeros((200, 1)), np.zeros((200, 1, 4, 4)), achieved)
    assert r.success("steps", spec) and not r.success("end", spec)
    with pytest.raises(PdxError, match="--success must be one of steps, end"):
        r.success("sometimes", spec)


def test_noise_perturbs_what_is_executed_not_what_is_recorded() -> None:
    """DART-style recording: the perturbed arm shows in the joint positions; the recorded action is the
    expert's (from the same first state it is the noise-free one); noise 0 changes nothing."""
    spec = task_spec("relocate")
    robot = SimRobot(spec)
    try:
        expert = EXPERTS["relocate"]()
        clean, again = expert_rollout(robot, expert, 3), expert_rollout(robot, expert, 3, 0.0)
        assert np.array_equal(clean.joint_pos, again.joint_pos)
        noisy = expert_rollout(robot, expert, 3, 0.01)
        assert np.array_equal(noisy.action[0], clean.action[0])
        arm = robot.arm
        assert np.abs(noisy.joint_pos[60:, arm] - clean.joint_pos[60:, arm]).max() > 1e-3
        assert noisy.success("steps", spec)
    finally:
        robot.close()
    with pytest.raises(PdxError, match=r"--noise must be in \[0, 0.2\] rad, got 0.5"):
        RecordRequest(task="relocate", noise=0.5).check()
    with pytest.raises(PdxError, match="--workers must be 1 or more, got 0"):
        RecordRequest(task="hammer", workers=0).check()


def test_bad_inputs(cli, sim_chain: dict[str, Path], tmp_path: Path, monkeypatch) -> None:
    r = cli("sim", "record", "juggle", "-n", "1", "-o", str(tmp_path / "x.zarr"))
    assert r.exit_code == 2 and "unknown task 'juggle' (tasks: door, hammer, pen, relocate)" in r.stderr
    assert not (tmp_path / "x.zarr").exists()
    r = cli("eval", "sim", str(sim_chain["policy"]), "--task", "juggle", "-o", str(tmp_path / "e.zarr"))
    assert r.exit_code == 2 and "unknown task 'juggle'" in r.stderr
    r = cli(
        "eval",
        "sim",
        str(sim_chain["policy"]),
        "--task",
        "relocate",
        "--occlusion",
        "3",
        "-o",
        str(tmp_path / "e.zarr"),
    )
    assert r.exit_code == 2 and "shorter than the relocate episode (2 s)" in r.stderr
    assert not (tmp_path / "e.zarr").exists()
    args = ("eval", "sim", str(sim_chain["policy"]), "--task", "relocate", "--denoise-steps", "0")
    r = cli(*args, "-o", str(tmp_path / "e.zarr"))
    assert r.exit_code == 2 and "--denoise-steps must lie in 1..100, got 0" in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "e.zarr").exists()
    # tracker and occlusion options out of range: one line naming the option, nothing written
    for bad, says in (
        (("--tracker-rate", "0"), "--tracker-rate must be in (0, 100] Hz"),
        (("--tracker-dropout", "1"), "--tracker-dropout must be in [0, 1)"),
        (("--occlusion-mode", "blink"), "--occlusion-mode must be one of freeze, remove, drift"),
        (("--drift-speed", "-1"), "--drift-speed must be in [0, 1] m/s"),
        (("--occlusion-episodes", "1001"), "--occlusion-episodes must be in 0..1000"),
        (("--episodes", "0"), "--episodes must be in 1..1000"),
    ):
        r = cli("eval", "sim", str(sim_chain["policy"]), "--task", "relocate", *bad, "-o", str(tmp_path / "e.zarr"))
        assert r.exit_code == 2 and says in r.stderr and r.stderr.count("\n") == 1, (bad, r.stderr)
        assert not (tmp_path / "e.zarr").exists()
    r = cli("sim", "record", "relocate", "-n", "1", "--tracker-position-error", "0.5", "-o", str(tmp_path / "x.zarr"))
    assert r.exit_code == 2 and "--tracker-position-error must be in [0, 0.05] m" in r.stderr
    assert not (tmp_path / "x.zarr").exists()
    # a policy trained on another robot's joints
    dataset = open_artifact(sim_chain["dataset"])
    other = SimpleNamespace(joint_names=["j1", "j2"], spec=SimpleNamespace(name="relocate"))
    with pytest.raises(PdxError, match=r"other joints than task relocate has \(policy only: \['ARRx'"):
        _check_robot(open_artifact(sim_chain["policy"]), dataset, other)
    # the simulator extra missing
    monkeypatch.setitem(sys.modules, "gymnasium_robotics", None)
    r = cli("sim", "record", "relocate", "-n", "1", "-o", str(tmp_path / "y.zarr"))
    assert r.exit_code == 2 and "pip install 'pdx[sim]'" in r.stderr and r.stderr.count("\n") == 1


def test_rendering_unavailable_names_the_gl_backend(sim_chain: dict[str, Path], tmp_path: Path) -> None:
    env = {**os.environ, "MUJOCO_GL": "nonesuch"}
    pdx = Path(sys.executable).parent / "pdx"
    r = subprocess.run(
        [
            str(pdx),
            "eval",
            str(sim_chain["policy"]),
            "--sim",
            "relocate",
            "--episodes",
            "1",
            "--seeds",
            "0",
            "--frames",
            "1",
            "-o",
            str(tmp_path / "e.zarr"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        cwd=REPO,
    )
    assert r.returncode == 2, r.stderr
    assert "MUJOCO_GL=nonesuch" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "e.zarr").exists()


def test_compare_table_and_frame_strips(sim_chain: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    from pipelines.evaluation.compare import compare_sim

    twin = tmp_path / "twin.zarr"
    shutil.copytree(sim_chain["policy"], twin)
    cfg = SimEvalConfig(task="relocate", episodes=1, seeds=[0, 1], occlusion_s=[0.25], frames=1)
    lines: list[str] = []
    # two worker processes: each evaluation is the one a single process makes (the twins agree frame for frame)
    rows, files = compare_sim([sim_chain["policy"], twin], tmp_path / "table", cfg, progress=lines.append, workers=2)
    assert len(rows) == 1 and rows[0]["artifacts"] == 2 and rows[0]["variant"] == "proxidex"
    a, b = (open_artifact(tmp_path / "table" / f"{n}.zarr") for n in (sim_chain["policy"].name[:-5], "twin"))
    for key in ("success_per_seed", "goal_steps_mean", "dream_fraction", "occlusion"):
        assert a.attrs[key] == b.attrs[key], key
    assert any(line.startswith("twin: seed 1:") for line in lines), lines  # the workers' progress, by policy
    with pytest.raises(PdxError, match="dataset.zarr"):  # a worker's error reaches the caller
        compare_sim([sim_chain["dataset"], sim_chain["episodes"]], tmp_path / "bad", cfg, workers=2)
    with pytest.raises(PdxError, match="--workers must be 1 or more"):
        compare_sim([twin], tmp_path / "bad", cfg, workers=0)
    table = (tmp_path / "table" / "table.md").read_text()
    assert "| proxidex | 2 |" in table and "success" in table.splitlines()[0]
    assert files[1].suffix == ".png" and files[1].stat().st_size > 1000
    strip = tmp_path / "table" / "twin_frames" / "rollout_100000.png"
    assert strip.stat().st_size > 1000  # 8 rendered frames of the first rollout
    # the kept rollout frame by frame, as a rerun time line: its clouds rebuilt from the simulator state
    pytest.importorskip("rerun")
    from test_viz_rerun import _entities, _rows

    from pipelines.evaluation.closed_loop import read_rollouts
    from pipelines.viz.timeline import record

    (kept,) = read_rollouts(b)
    T = len(kept.joint_pos)
    assert kept.env_seed == 100000 and T == len(kept.dream) == len(kept.action) and kept.dt_s > 0
    assert kept.success == bool(b.read("episodes/success")[0, 0])
    assert int(kept.achieved.sum()) == int(b.read("episodes/goal_steps")[0, 0])
    outcome = record(tmp_path / "table" / "twin.zarr", tmp_path / "twin.rrd", None)
    assert outcome.frames == T
    got = _entities(tmp_path / "twin.rrd")
    for entity in ("world/cloud/hand", "world/cloud/Object", "world/cloud/target", "eval/dream", "eval/goal_achieved"):
        assert _rows(got[f"/rollout_100000/{entity}"]) == T, entity
    assert _rows(got["/rollout_100000/eval/e_dyn"]) == int(np.isfinite(kept.e_dyn).sum()) > 0


SIM_PIPELINE = """
[sim-record]
task = "relocate"
episodes = 2
val_fraction = 0.5
output = "relocate.zarr"

[build-dataset]
episodes = "relocate.zarr"
objects = { Object = "relocate-assets/Object.zarr", target = "relocate-assets/target.zarr" }
goals = ["target"]
hand_output = "relocate-assets/hand.xml"
hand_root = "palm"
tau = 0.05
hand_points = 128
object_points = 64
output = "dataset.zarr"

[train-stage1]
dataset = "dataset.zarr"
preset = "tiny"
set = { "optim.epochs" = 1, "optim.max_steps" = 2 }
output = "stage1.zarr"

[[train-stage2]]
dataset = "dataset.zarr"
stage1 = "stage1.zarr"
preset = "tiny"
set = { "optim.epochs" = 1, "optim.max_steps" = 2, "policy.state_condition" = true, "policy.geometry_condition" = true }
output = "proxidex.zarr"

[[train-stage2]]
dataset = "dataset.zarr"
variant = "lowdim"
preset = "tiny"
set = { "optim.epochs" = 1, "optim.max_steps" = 2 }
output = "lowdim.zarr"

[compare-sim]
task = "relocate"
policies = ["proxidex.zarr", "lowdim.zarr"]
episodes = 1
seeds = [0]
occlusion = [0.25]
occlusion_episodes = 1
frames = 0
output = "table"
"""


def test_a_table_of_evaluations_made_earlier_is_the_comparison_of_them(
    cli, sim_chain: dict[str, Path], tmp_path: Path
) -> None:
    from pipelines.evaluation.compare import compare_sim

    retrained = tmp_path / "policy-s1.zarr"  # a second training (another seed): a row of two
    r = cli(*_tiny_stage2(sim_chain["dataset"], sim_chain["out"] / "stage1.zarr", retrained, "--set", "optim.seed=1"))
    assert r.exit_code == 0, r.output
    cfg = SimEvalConfig(task="relocate", episodes=1, seeds=[0, 1], occlusion_s=[0.25], frames=0)
    rows, _ = compare_sim([sim_chain["policy"], retrained], tmp_path / "compared", cfg)
    assert rows[0]["artifacts"] == 2
    evals = [tmp_path / "compared" / p.name for p in (sim_chain["policy"], retrained)]
    r = cli("eval", "table", *map(str, evals), "-o", str(tmp_path / "table"))
    assert r.exit_code == 0, r.output
    assert "tabled 2 evaluations in 1 variants" in r.stderr
    assert (tmp_path / "table" / "table.md").read_text() == (tmp_path / "compared" / "table.md").read_text()

    evaluate_sim(sim_chain["policy"], tmp_path / "other.zarr", dataclasses.replace(cfg, occlusion_s=[0.5]))
    for args, message in (
        ([evals[0], evals[0]], f"{evals[0]}: is named twice: one training would count as two"),
        ([evals[1], tmp_path / "other.zarr"], "other.zarr: evaluated with occlusion_s = [0.5], "),
        ([evals[0], sim_chain["policy"]], "a 'policy' artifact, not an evaluation"),
        ([], "Missing argument"),
    ):
        r = cli("eval", "table", *map(str, args), "-o", str(tmp_path / "bad"))
        assert r.exit_code == 2 and message in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and not (tmp_path / "bad").exists()


def test_a_run_starts_the_end_to_end_trainings_first_and_each_evaluation_once_its_policy_is_trained(
    tmp_path: Path, monkeypatch
) -> None:
    """With jobs > 1 the trainings and the comparison's evaluations share one queue: a training that trains
    its own point encoder (dp3) first, a stage 2 after the stage 1 it reads, each evaluation after the
    training of its policy (one trained elsewhere at once); the results come back in the file's order."""
    from pipelines import run

    queued: list = []

    def fake_run_calls(calls, workers, say, threads=None):
        queued.extend(calls)
        return [c.name for c in calls]

    monkeypatch.setattr(run, "run_calls", fake_run_calls)
    trainings = [
        ("train-stage1", {"dataset": "d.zarr", "output": "stage1.zarr"}),
        ("train-stage2", {"dataset": "d.zarr", "stage1": "stage1.zarr", "output": "proxidex.zarr"}),
        ("train-stage2", {"dataset": "d.zarr", "variant": "lowdim", "output": "lowdim.zarr"}),
        ("train-stage2", {"dataset": "d.zarr", "variant": "dp3", "output": "dp3.zarr"}),
    ]
    file = tmp_path / "bench.toml"
    table = {"task": "relocate", "policies": ["proxidex.zarr", "dp3.zarr", "elsewhere.zarr"], "output": "table"}
    compared = run._compare_sim_plan(table, tmp_path, tmp_path / "out", file)
    results = run._train_at_once(trainings, tmp_path, tmp_path / "out", file, False, print, 2, compared)
    assert results == ["stage1", "proxidex", "lowdim", "dp3"]
    assert [(c.name, c.after) for c in queued] == [
        ("dp3", ()),
        ("stage1", ()),
        ("proxidex", ("stage1",)),
        ("lowdim", ()),
        ("eval proxidex", ("proxidex",)),
        ("eval dp3", ("dp3",)),
        ("eval elsewhere", ()),
    ]
    assert queued[-1].args[1] == tmp_path / "out" / "table" / "elsewhere.zarr"
    assert not (tmp_path / "out" / "table").exists()  # made by the first evaluation, not before


def test_a_pipeline_file_runs_the_closed_loop_benchmark(cli, tmp_path: Path) -> None:
    """sim-record -> build-dataset (goal marker, hand from the recording) -> stage 1 -> two [[train-stage2]]
    -> compare-sim, from one file; a second run finds every artifact up to date."""
    file = tmp_path / "bench.toml"
    file.write_text(SIM_PIPELINE)
    out = tmp_path / "out"
    r = cli("run", str(file), "--out", str(out))
    assert r.exit_code == 0, r.output
    table = (out / "table" / "table.md").read_text()
    assert "proxidex + state + geometry" in table and "lowdim + state + geometry" in table
    assert open_artifact(out / "lowdim.zarr").attrs["variant"] == "lowdim"
    # without an FDM Dream mode never starts: the Dream-on occlusion row is the Dream-off one, not run twice
    rows = open_artifact(out / "table" / "lowdim.zarr", SIM_EVALUATION).attrs["occlusion"]
    assert [r["dream"] for r in rows] == [False, True] and rows[0]["success"] == rows[1]["success"]
    assert open_artifact(out / "table" / "proxidex.zarr", SIM_EVALUATION).attrs["tau_dyn_rule"] == "ee-1cm-floor"
    again = cli("run", str(file), "--out", str(out))
    assert again.exit_code == 0 and again.output.count("up to date") >= 5

    # --jobs 2: stage 1 and lowdim at once, proxidex once stage 1 is written, each in its own process; the
    # same trainings
    def validation(name: str) -> dict[str, float]:
        return {k: v for k, v in open_artifact(out / f"{name}.zarr").attrs.items() if k.startswith("val_")}

    val = {name: validation(name) for name in ("stage1", "proxidex", "lowdim")}
    for name in val:
        shutil.rmtree(out / f"{name}.zarr")
    r = cli("run", str(file), "--out", str(out), "--jobs", "2")
    assert r.exit_code == 0, r.output
    assert "proxidex: epoch 1/1" in r.stderr and "lowdim: epoch 1/1" in r.stderr
    # proxidex needs stage 1: it starts once stage 1 is written (which of stage1 and lowdim prints first is a race)
    assert r.stderr.rindex("stage1: ") < r.stderr.index("proxidex: ")
    # each evaluation of the comparison runs in the same queue once its policy is trained; the compare step
    # then finds it made and writes the table
    assert r.stderr.rindex("proxidex: epoch") < r.stderr.index("eval proxidex: evaluating")
    assert (
        "eval lowdim: evaluating" in r.stderr
        and "lowdim + state + geometry" in (out / "table" / "table.md").read_text()
    )
    for name, v in val.items():
        assert v and validation(name) == pytest.approx(v, rel=1e-4, abs=1e-7), name
    for text, message in (
        ("[run]\njobs = 0\n" + SIM_PIPELINE, "[run] jobs must be a whole number, 1 or more, got 0"),
        ("[run]\nthreads = 2\n" + SIM_PIPELINE, "threads"),
        (
            SIM_PIPELINE.replace('output = "lowdim.zarr"', 'output = "proxidex.zarr"'),
            "two training tables write the same output proxidex.zarr",
        ),
    ):
        spoiled = tmp_path / "spoiled.toml"
        spoiled.write_text(text)
        r = cli("run", str(spoiled), "--out", str(tmp_path / "spoiled"))
        assert r.exit_code == 2 and message in r.stderr and "Traceback" not in r.output, r.output
    if importlib.util.find_spec("rerun") is not None:  # a sim evaluation with --frames 0 kept no rollout
        r = cli("viz", str(out / "table" / "lowdim.zarr"), "--rerun", str(tmp_path / "x.rrd"))
        assert r.exit_code == 2 and "lowdim.zarr: keeps no rollout frame by frame" in r.stderr, r.output
        assert not (tmp_path / "x.rrd").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text(SIM_PIPELINE.replace('hand_output = "relocate-assets/hand.xml"\n', ""))
    r = cli("run", str(bad), "--out", str(tmp_path / "bad"))
    assert r.exit_code == 2 and "needs one of 'hand'" in r.stderr


# benchmark files that add rows to another file's folder, and that file
ADDED_TO = {"hammer_stall": "hammer", "door_dp3": "door_spread", "pen_spread": "pen"}


@pytest.mark.parametrize(
    "stem",
    [
        "relocate",
        "door",
        "hammer",
        "pen",
        "relocate_spread",
        "door_spread",
        "relocate_dp3",
        "hammer_stall",
        "door_dp3",
        "pen_spread",
    ],
)
def test_each_benchmark_file_records_its_task_and_builds_with_its_tracked_bodies(stem: str, tmp_path: Path) -> None:
    """A benchmark file's recording is a valid request for its task, its dataset names every tracked body
    and goal marker of that task (and its goal markers as goals), and it compares in the same task."""
    from pipelines.parsing import parse_toml
    from pipelines.step_params import request_from_table

    file = Path(__file__).resolve().parent.parent / "benchmarks" / "sim" / f"{stem}.toml"
    name = stem.split("_")[0]
    spec = parse_toml(file)
    rec = {k: v for k, v in spec["sim-record"].items() if k != "output"}
    req = request_from_table(RecordRequest, rec, file.parent, tmp_path, file, "sim-record")
    task = req.check()
    assert task.name == name == spec["compare-sim"]["task"]
    build = spec["build-dataset"]
    assert sorted(build["objects"]) == sorted(task.tracked) and build.get("goals", []) == list(task.goals)
    assert build["episodes"] == spec["sim-record"]["output"]
    # every compared policy is a row's output, on a stage 1 of the file; the scene-cloud rows (dp3, w/o Int. PC)
    # have a recording with the scene cloud and no geometry condition
    stage1 = {r["output"]: r.get("set", {}) for r in spec["train-stage1"]}
    stage2 = {r["output"]: r for r in spec["train-stage2"]}
    assert set(spec["compare-sim"]["policies"]) == set(stage2)
    for row in stage2.values():
        s1 = stage1[row["stage1"]] if "stage1" in row else None
        scene = row.get("variant") == "dp3" or (s1 or {}).get("cloud") == "scene_cloud"
        assert not scene or (
            spec["sim-record"]["scene_cloud"] and not row.get("set", {}).get("policy.geometry_condition")
        )
    if stem in ADDED_TO:  # run into another file's folder: what it shares with that file is that file's, to the
        # letter, so `pdx run` reuses it by digest
        base = parse_toml(file.parent / f"{ADDED_TO[stem]}.toml")
        assert spec["sim-record"] == base["sim-record"] and spec["build-dataset"] == base["build-dataset"]
        for section in ("train-stage1", "train-stage2"):
            theirs = {r["output"]: r for r in base[section]}
            shared = [r for r in spec[section] if r["output"] in theirs]
            assert shared and all(r == theirs[r["output"]] for r in shared), section
    else:  # a file of the task's rows has the seed's w/o Int. PC
        assert (
            f"{name}-no-int-pc.zarr" in stage2
            and stage1[stage2[f"{name}-no-int-pc.zarr"]["stage1"]]["cloud"] == "scene_cloud"
        )


def test_sampling_planner_drives_a_slider_to_its_target_and_replans_on_schedule() -> None:
    """Predictive sampling on a 1-D slider under a position servo: the cost (distance to 0.3 m) brings it
    there, from the planner's own samples only, and a plan is made every ``replan_every`` steps."""
    import mujoco

    from pipelines.sim.sampling_mpc import SamplingConfig, SamplingPlanner

    model = mujoco.MjModel.from_xml_string(
        """<mujoco><option timestep="0.002"/><worldbody><body><joint name="x" type="slide" axis="1 0 0"
        damping="5"/><geom type="sphere" size="0.02" mass="0.1"/></body></worldbody><actuator>
        <position joint="x" kp="50" ctrlrange="-0.5 0.5"/></actuator></mujoco>"""
    )
    data = mujoco.MjData(model)
    plans = []

    def cost(qpos: np.ndarray) -> np.ndarray:
        plans.append(len(qpos))
        return np.abs(qpos[..., 0] - 0.3).sum(axis=1)

    config = SamplingConfig(samples=16, horizon=10, knots=2, sigma=0.5, replan_every=3)
    planner = SamplingPlanner(mujoco, model, 5, config)
    planner.reset(np.zeros(1))
    rng = np.random.default_rng(0)
    for _ in range(150):
        data.ctrl[:] = planner.plan(data, cost, rng)
        mujoco.mj_step(model, data, 5)
    assert abs(data.qpos[0] - 0.3) < 0.02
    assert len(plans) == 50 and set(plans) == {16}


def test_episode_search_backtracks_past_an_overshoot_and_its_controls_replay_the_episode() -> None:
    """The slider under a coarse planner (σ = half its range) overshoots 0.3 m past 0.33 m when planned closed
    loop; the search, told that past 0.33 m the episode is lost, returns to checkpoints until it finds
    controls that never pass it and hold the target, and those controls replay its states from the start."""
    import mujoco

    from pipelines.sim.sampling_mpc import SamplingConfig, SamplingPlanner, SearchConfig, search_episode

    model = mujoco.MjModel.from_xml_string(
        """<mujoco><option timestep="0.002"/><worldbody><body><joint name="x" type="slide" axis="1 0 0"
        damping="1"/><geom type="sphere" size="0.02" mass="0.1"/></body></worldbody><actuator>
        <position joint="x" kp="50" ctrlrange="-0.5 0.5"/></actuator></mujoco>"""
    )

    def step(d: object, u: np.ndarray) -> None:
        d.ctrl[:] = u
        mujoco.mj_step(model, d, 5)

    def cost(qpos: np.ndarray) -> np.ndarray:
        return np.abs(qpos[..., 0] - 0.3).sum(axis=1)

    def check(d: object) -> tuple[bool, bool]:
        return bool(abs(d.qpos[0] - 0.3) < 0.02), bool(d.qpos[0] > 0.33)

    def accept(achieved: np.ndarray) -> bool:
        return bool(achieved[-1] and achieved.sum() > 20)

    planner = SamplingPlanner(
        mujoco, model, 5, SamplingConfig(samples=8, horizon=6, knots=2, sigma=0.5, replan_every=3)
    )
    planner.reset(np.zeros(1))
    data, rng, closed_loop = mujoco.MjData(model), np.random.default_rng([0, 0]), []
    for _ in range(80):
        step(data, planner.plan(data, cost, rng))
        closed_loop.append(data.qpos[0])
    assert max(closed_loop) > 0.35  # what the search has to avoid

    start = mujoco.MjData(model)
    runs = []
    for _ in range(2):
        planner.reset(np.zeros(1))
        config = SearchConfig(segment=10, back=1, retries=2, budget=20)
        runs.append(
            search_episode(
                planner, start, 80, step, cost, check, accept, lambda k: np.random.default_rng([0, k]), config
            )
        )
    plan = runs[0]
    assert plan.kept and plan.returns > 0 and plan.simulated > 80
    assert plan.qpos[:, 0].max() <= 0.33 and abs(plan.qpos[-1, 0] - 0.3) < 0.02
    assert start.time == 0.0 and start.qpos[0] == 0.0  # the start state is left alone
    np.testing.assert_array_equal(runs[1].controls, plan.controls)  # reproducible from its seeds
    replay = mujoco.MjData(model)
    for t, u in enumerate(plan.controls):
        step(replay, u)
        np.testing.assert_allclose(replay.qpos, plan.qpos[t], rtol=0, atol=1e-12)


def test_pen_planner_replays_its_planned_episode_and_plans_closed_loop_once_perturbed() -> None:
    """Pen's planner expert plans its episode at reset (a small planner here, one episode's budget, for speed); the
    environment stepped with its controls reaches the planned states at every step, so it replays to the end;
    with noise on what is executed the states differ from the first step and it plans closed loop."""
    from pipelines.sim.experts import PenPlannerExpert
    from pipelines.sim.sampling_mpc import SamplingConfig, SearchConfig

    class SmallPen(PenPlannerExpert):
        CONFIG = SamplingConfig(samples=4, horizon=4, knots=2, sigma=0.3, replan_every=2)
        SEARCH = SearchConfig(budget=1.0)

    spec = task_spec("pen")
    robot, expert = SimRobot(spec), SmallPen()
    try:
        r = expert_rollout(robot, expert, 3)
        assert expert.replaying and expert.plan.simulated >= spec.episode_steps
        np.testing.assert_array_equal(r.action, expert.plan.controls)
        np.testing.assert_array_equal(r.achieved, expert.plan.achieved)
        noisy = expert_rollout(robot, expert, 3, noise=0.02)
        assert not expert.replaying
        assert not np.allclose(noisy.action[1:], expert.plan.controls[1:])
    finally:
        robot.close()
