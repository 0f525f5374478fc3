"""The seed's w/o Int. PC row: a stage 1 whose encoder reads the depth camera's scene cloud, a ProxiDex policy on
it, in training and in the loop; its bad inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import record_relocate

TINY = ["--preset", "tiny", "--epochs", "2", "--set", "vae.epochs=1", "--max-steps", "4"]


@pytest.fixture(scope="module")
def scene_stage1(tmp_path_factory) -> dict[str, Path]:
    """Two Relocate episodes with the scene cloud, their dataset, a stage 1 of the scene cloud (4 steps) and a
    ProxiDex + state policy on it (3 steps)."""
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium_robotics")
    from typer.testing import CliRunner

    from pdx_cli.main import app

    out = tmp_path_factory.mktemp("scene-s1")
    chain = record_relocate(out, hand_points=64, object_points=32, scene_cloud=True)
    s1, policy = out / "s1.zarr", out / "policy.zarr"
    runner = CliRunner()
    scene = ["--set", "cloud=scene_cloud"]
    r = runner.invoke(app, ["train", "stage1", str(chain["dataset"]), *TINY, *scene, "-o", str(s1)])
    assert r.exit_code == 0, r.output
    args = ["train", "stage2", str(chain["dataset"]), "--stage1", str(s1), "--preset", "tiny", "--epochs", "1"]
    r = runner.invoke(app, [*args, "--set", "policy.state_condition=true", "--max-steps", "3", "-o", str(policy)])
    assert r.exit_code == 0, r.output
    return {**chain, "stage1": s1, "policy": policy, "out": out}


def test_a_scene_cloud_stage1_encodes_the_scene_cloud_without_part_codes(scene_stage1: dict[str, Path]) -> None:
    """Its encoder reads xyz alone (no part code) through the scene cloud's own normaliser; the policy's latent
    table is that encoder over the dataset's scene clouds, while the geometry stays the interaction cloud's."""
    from pipelines.artifacts import SCENE_CLOUD, open_artifact
    from pipelines.learning.cloud_features import cloud_geometry
    from pipelines.learning.data import FrameStore, frame_keys
    from pipelines.learning.latents import frame_latents
    from pipelines.learning.model_io import load_policy, load_stage1

    stage1 = load_stage1(scene_stage1["stage1"])
    assert stage1.cfg.cloud == "scene_cloud" and stage1.encoder.points.code is None
    assert "scene_cloud" in stage1.normalizer.modes and stage1.normalizer.modes["scene_cloud"] == "limits"
    data = open_artifact(scene_stage1["dataset"])
    scene, state = data.read(SCENE_CLOUD), data.read("data/state")
    ends = data.read("meta/episode_ends")
    lat = frame_latents(stage1, FrameStore(data, keys=frame_keys("scene_cloud")), ends, torch.device("cpu"))
    with torch.no_grad():
        want = stage1.encode(torch.as_tensor(scene[:5], dtype=torch.float32), torch.as_tensor(state[:5]).float())
    torch.testing.assert_close(lat["z_obs"][:5], want, atol=1e-5, rtol=1e-5)
    cloud = torch.as_tensor(data.read("data/point_cloud", slice(0, 5)), dtype=torch.float32)
    torch.testing.assert_close(lat["geometry"][:5], cloud_geometry(cloud, stage1.point_part), equal_nan=True)
    policy = load_policy(scene_stage1["policy"])
    assert policy.cloud == "scene_cloud" and policy.reads_scene_cloud


def test_a_policy_on_a_scene_cloud_stage1_runs_in_the_loop(cli, scene_stage1: dict[str, Path]) -> None:
    """In the loop it sees the camera's scene cloud, tau_dyn is the clean e^dyn percentile (no object or hand
    points to move in a scene cloud), and the table labels it w/o Int. PC."""
    from pipelines.artifacts import open_artifact

    ev = scene_stage1["out"] / "ev.zarr"
    r = cli(
        "eval", "sim", str(scene_stage1["policy"]), "--task", "relocate", "--episodes", "1", "--seeds", "0",
        "--occlusion", "0.25", "--occlusion-episodes", "1", "--frames", "0", "-o", str(ev),
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    attrs = open_artifact(ev).attrs
    assert "w/o Int. PC" in attrs["label"]
    assert attrs["tau_dyn_rule"] == "percentile" and np.isfinite(attrs["tau_dyn"])


def test_scene_cloud_stage1_bad_inputs_are_one_line(cli, scene_stage1: dict[str, Path], tmp_path: Path) -> None:
    """A stage 1 of the scene cloud on a dataset without one, an unknown cloud, the geometry condition on a
    scene-cloud stage 1, and pdx eval (which replays the interaction cloud) on its policy: one line each,
    nothing at the output."""
    plain = record_relocate(tmp_path, hand_points=64, object_points=32)["dataset"]
    out = tmp_path / "s1.zarr"
    dataset = str(scene_stage1["dataset"])
    cases = [
        (["train", "stage1", str(plain), *TINY, "--set", "cloud=scene_cloud"], [str(plain), "--scene-cloud"]),
        (["train", "stage1", dataset, *TINY, "--set", "cloud=depth"], ["point_cloud, scene_cloud"]),
        (
            [
                "train", "stage2", str(scene_stage1["dataset"]), "--stage1", str(scene_stage1["stage1"]),
                "--preset", "tiny", "--set", "policy.geometry_condition=true", "--max-steps", "1",
            ],
            ["stage 1 of the scene cloud", "geometry_condition"],
        ),
        (
            ["eval", "offline", str(scene_stage1["policy"]), str(scene_stage1["dataset"])],
            ["scene cloud", "pdx eval sim"],
        ),
    ]  # fmt: skip
    for args, words in cases:
        r = cli(*args, "-o", str(out))
        assert r.exit_code == 2, (args, r.output)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert all(w in r.stderr for w in words), r.stderr
        assert not out.exists()
