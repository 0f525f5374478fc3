"""Pen's trained expert: the batched simulations against the environment, PPO's artifact and its continuation,
the shipped policy in the loop, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from fuzz import PER_READER, Reader, inspectors, run_cases
from typer.testing import CliRunner

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")

from pdx_cli.main import app  # noqa: E402
from pipelines.artifacts import EXPERT_POLICY, open_artifact  # noqa: E402
from pipelines.sim.expert_policy import (  # noqa: E402
    PPOConfig,
    TrainExpertRequest,
    load_expert_policy,
    train_expert,
    write_expert,
)
from pipelines.sim.experts import SHIPPED_PEN_POLICY, PenExpert  # noqa: E402
from pipelines.sim.pen_batch import PenBatch, pen_reward  # noqa: E402
from pipelines.sim.record import expert_rollout  # noqa: E402
from pipelines.sim.robot import SimRobot  # noqa: E402
from pipelines.sim.tasks import make_env, task_spec  # noqa: E402

TINY = PPOConfig(segment=8, eval_every=1, eval_episodes=2, minibatch=16)


def test_batched_pen_is_the_environment_step_for_step() -> None:
    """Two batched simulations with the goals of two environment seeds, driven by the same random actions as
    the environment: the same observations, dense rewards and successes at every step."""
    from gymnasium_robotics.utils.rotations import quat2euler

    envs = [make_env(task_spec("pen")).unwrapped for _ in range(2)]
    batch = PenBatch(2, threads=2)
    try:
        goals = []
        for seed, env in zip((3, 8), envs, strict=True):
            env.reset(seed=seed)
            goals.append(quat2euler(env.model.body_quat[env.target_obj_body_id])[:2])
        obs = batch.reset(np.array(goals))
        np.testing.assert_allclose(obs, [e._get_obs() for e in envs], atol=1e-9)
        rng = np.random.default_rng(0)
        for _ in range(30):
            a = rng.uniform(-1, 1, (2, 24))
            obs = batch.step(a)
            reward, achieved = pen_reward(obs)
            for i, env in enumerate(envs):
                o, r, _, _, info = env.step(a[i])
                np.testing.assert_allclose(obs[i], o, atol=1e-9)
                assert reward[i] == pytest.approx(r, abs=1e-9) and achieved[i] == info["success"]
    finally:
        batch.close()
        for env in envs:
            env.close()


def test_a_short_training_writes_its_artifact_and_continues_from_it(tmp_path: Path) -> None:
    """Two PPO iterations on 4 simulations: the artifact holds the policy, the critic and a row per iteration;
    the loaded policy acts as the trained one; a continuation at learning rate 0 is the policy it started from;
    the same request again is up to date."""
    out = tmp_path / "pen-expert.zarr"
    req = TrainExpertRequest("pen", iterations=2, envs=4, threads=1)
    write_expert(out, req, TINY, force=False)
    art = open_artifact(out, EXPERT_POLICY)
    np.testing.assert_array_equal(art.array("metrics/iteration")[...], [1.0, 2.0])
    assert np.all(
        (art.array("metrics/eval_success_steps")[...] >= 0) & (art.array("metrics/eval_success_steps")[...] <= 1)
    )
    policy = load_expert_policy(out)
    obs = np.random.default_rng(1).normal(size=(5, 45))
    trained, _, _ = train_expert(req, TINY)
    with torch.no_grad():
        np.testing.assert_allclose(
            policy.mean(torch.as_tensor(obs, dtype=torch.float32)),
            trained.mean(torch.as_tensor(obs, dtype=torch.float32)),
            atol=1e-6,
        )
    still = TrainExpertRequest("pen", iterations=1, envs=4, threads=1, init=out)
    continued, _, _ = train_expert(still, PPOConfig(**{**TINY.__dict__, "lr": 0.0}))
    for k, v in policy.state_dict().items():
        np.testing.assert_allclose(continued.state_dict()[k], v, atol=1e-7, err_msg=k)
    assert write_expert(out, req, TINY, force=False).up_to_date


def test_the_shipped_pen_expert_solves_fresh_seeds() -> None:
    """The policy pdx ships, run as a feedback law on environment seeds it was not evaluated on in training
    (its measured 100-seed success is in docs/sim.md): 9 of 10 or more by the steps rule."""
    assert SHIPPED_PEN_POLICY.exists()
    spec = task_spec("pen")
    robot, expert = SimRobot(spec), PenExpert()
    try:
        solved = [expert_rollout(robot, expert, seed).success("steps", spec) for seed in range(300, 310)]
    finally:
        robot.close()
    assert sum(solved) >= 9, solved


def test_bad_expert_inputs_are_one_line(tmp_path: Path) -> None:
    runner = CliRunner()
    cases = [
        (["sim", "train-expert", "door", "-o", "x.zarr"], "task 'door' has no trained expert (tasks with one: pen)"),
        (["sim", "train-expert", "juggle", "-o", "x.zarr"], "unknown task 'juggle'"),
        (["sim", "train-expert", "pen", "--iterations", "0", "-o", "x.zarr"], "--iterations must be 1 or more, got 0"),
        (
            ["sim", "record", "door", "-n", "1", "--expert-policy", str(SHIPPED_PEN_POLICY), "-o", "x.zarr"],
            "--expert-policy: task 'door' has a scripted expert (trained: pen)",
        ),
        (["sim", "record", "pen", "-n", "1", "--expert-policy", "missing.zarr", "-o", "x.zarr"], "missing.zarr"),
    ]
    for argv, says in cases:
        argv = [str(tmp_path / a) if a in ("x.zarr", "missing.zarr") else a for a in argv]
        r = runner.invoke(app, argv)
        assert r.exit_code == 2 and says in r.stderr and r.stderr.count("\n") == 1, (argv, r.stderr)
        assert not (tmp_path / "x.zarr").exists()


def test_damaged_expert_policies_are_one_line_for_every_reader(tmp_path: Path) -> None:
    """The fuzzer of tests/fuzz.py on the expert-policy kind: pdx inspect, a recording with it, a training that
    continues from it."""
    art = tmp_path / "expert.zarr"
    shutil.copytree(SHIPPED_PEN_POLICY, art)
    init = ["sim", "train-expert", "pen", "--iterations", "1", "--envs", "2", "--init"]
    readers = [
        *inspectors(),
        Reader("sim-record", lambda a, o: ["sim", "record", "pen", "-n", "1", "--expert-policy", str(a), "-o", str(o)]),
        Reader("train-expert", lambda a, o: [*init, str(a), "-o", str(o)]),
    ]
    failures = run_cases(art, readers, tmp_path / "scratch", PER_READER)
    assert not failures, "\n".join(failures)
