"""`pdx ingest` against the sample recordings' ground truth, --append, pose folders, and bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLE
from test_cli_calibrate import _one_line_error

from pipelines.artifacts import open_artifact
from pipelines.geometry.transforms import rotation_angle
from pipelines.ingest.mcap_io import RecordingWriter
from pipelines.ingest.step import load_episodes
from pipelines.synthetic.demos import SAMPLE_JOINT_NAMES, Demonstration

DEMOS = SAMPLE / "demos"
EXTRINSICS = SAMPLE / "camera" / "extrinsics.json"
TRUTH = json.loads((DEMOS / "truth.json").read_text())
TRACKER_PERIOD = 0.1


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> Path:
    from typer.testing import CliRunner

    from pdx_cli.main import app

    out = tmp_path_factory.mktemp("ingest") / "episodes.zarr"
    recs = [str(DEMOS / t["file"]) for t in TRUTH]
    r = CliRunner().invoke(
        app, ["ingest", *recs, "--extrinsics", str(EXTRINSICS), "-o", str(out), "--val-fraction", "0.25"]
    )
    assert r.exit_code == 0, r.output
    assert "2 duplicate and 2 out-of-order" in r.stderr
    return out


def _episode(data, e: int) -> slice:
    start = 0 if e == 0 else int(data.episode_ends[e - 1])
    return slice(start, int(data.episode_ends[e]))


def test_ingested_streams_match_ground_truth(episodes: Path) -> None:
    data = load_episodes(episodes)
    assert data.joint_names == SAMPLE_JOINT_NAMES and data.object_names == ["object"]
    assert data.poses_frame.startswith("base (camera poses mapped")
    assert len(data.episode_ends) == 4
    for e, truth in enumerate(TRUTH):
        sl = _episode(data, e)
        demo = Demonstration(truth["index"], truth["start_s"])
        t = data.timestamp[sl] - truth["start_s"]
        assert np.all(np.diff(t) > 0) and abs(np.median(np.diff(t)) - 1 / 30) < 1e-3
        np.testing.assert_allclose(data.joint_pos[sl], demo.joint_pos(t), atol=0.01)
        np.testing.assert_allclose(data.action[sl], demo.action(t), atol=0.01)
        valid = data.pose_valid[sl, 0]
        want = demo.object_pose_base(t)
        got = data.object_pose[sl, 0]
        assert np.abs(got[valid, :3, 3] - want[valid, :3, 3]).max() < 2e-3
        assert rotation_angle(got[valid, :3, :3], want[valid, :3, :3]).max() < 0.01
        assert np.isnan(got[~valid]).all()
        # Frames are invalid exactly around the faults, and nowhere else away from the episode ends.
        far = (t > TRACKER_PERIOD * 1.5) & (t < t[-1] - TRACKER_PERIOD * 1.5)
        expect_invalid = np.zeros(len(t), bool)
        if truth["dropout_s"]:
            a, b = truth["dropout_s"]
            assert not valid[(t >= a) & (t < b)].any()
            far &= (t < a - TRACKER_PERIOD * 1.5) | (t > b + TRACKER_PERIOD * 1.5)
        if truth["outlier_s"]:
            near = np.abs(t - (truth["outlier_s"])) < TRACKER_PERIOD * 0.5
            assert near.any() and not valid[near].any()
            expect_invalid |= near
            far &= np.abs(t - truth["outlier_s"]) > TRACKER_PERIOD * 1.5
        assert valid[far].all(), (e, t[far & ~valid])


def test_counts_split_and_lineage(episodes: Path) -> None:
    art = open_artifact(episodes)
    assert art.attrs["pose_outliers"] == 1
    assert art.attrs["duplicates"] == 2 and art.attrs["non_monotonic"] == 2
    split = art.array("meta/split")[...]
    assert split.sum() == 1 and len(split) == 4
    roles = [i.role for i in art.meta.inputs]
    assert roles == ["recording[0]", "recording[1]", "recording[2]", "recording[3]", "extrinsics"]
    eps = art.root["meta"].attrs["episodes"]
    assert [Path(e["source"]).name for e in eps] == [t["file"] for t in TRUTH]
    assert all(e["digest"] == i.digest for e, i in zip(eps, art.meta.inputs, strict=False))
    assert art.verify()


def test_pose_folder_matches_the_topic(cli, tmp_path: Path) -> None:
    a, b = tmp_path / "topic.zarr", tmp_path / "folder.zarr"
    base = ["ingest", str(DEMOS / "demo0.mcap"), "--extrinsics", str(EXTRINSICS)]
    assert cli(*base, "-o", str(a)).exit_code == 0
    r = cli(*base, "--poses", f"object={DEMOS / 'demo0_poses'}", "-o", str(b))
    assert r.exit_code == 0, r.output
    pa, pb = load_episodes(a), load_episodes(b)
    np.testing.assert_array_equal(pa.pose_valid, pb.pose_valid)
    v = pa.pose_valid[:, 0]
    np.testing.assert_allclose(pa.object_pose[v], pb.object_pose[v], atol=1e-6)
    assert "poses[object]" in [i.role for i in open_artifact(b).meta.inputs]


def test_without_extrinsics_poses_stay_as_recorded(cli, tmp_path: Path) -> None:
    out = tmp_path / "cam.zarr"
    assert cli("ingest", str(DEMOS / "demo0.mcap"), "-o", str(out)).exit_code == 0
    data = load_episodes(out)
    assert data.poses_frame == "base (as recorded)"
    T_base_cam = np.array(json.loads(EXTRINSICS.read_text())["T_base_cam"])
    demo = Demonstration(0, TRUTH[0]["start_s"])
    v = data.pose_valid[:, 0]
    want = np.linalg.inv(T_base_cam) @ demo.object_pose_base(data.timestamp - TRUTH[0]["start_s"])
    assert np.abs(data.object_pose[v, 0, :3, 3] - want[v, :3, 3]).max() < 2e-3


def test_append_makes_a_new_artifact_and_keeps_the_old(cli, tmp_path: Path) -> None:
    first, second = tmp_path / "a.zarr", tmp_path / "b.zarr"
    recs = [str(DEMOS / f"demo{k}.mcap") for k in range(3)]
    assert cli("ingest", *recs, "--extrinsics", str(EXTRINSICS), "-o", str(first)).exit_code == 0
    before = open_artifact(first).meta.digest
    r = cli(
        "ingest", str(DEMOS / "demo3.mcap"), "--extrinsics", str(EXTRINSICS), "--append", str(first), "-o", str(second)
    )
    assert r.exit_code == 0, r.output
    assert open_artifact(first).meta.digest == before
    old, new = load_episodes(first), load_episodes(second)
    assert len(new.episode_ends) == 4
    np.testing.assert_array_equal(new.episode_ends[:3], old.episode_ends)
    np.testing.assert_array_equal(new.split[:3], old.split)
    assert 1 <= new.split.sum() <= 3
    np.testing.assert_array_equal(new.joint_pos[: old.episode_ends[-1]], old.joint_pos)
    rec = open_artifact(second).meta.inputs[0]
    assert rec.role == "append" and rec.kind == "episodes" and rec.digest == before
    assert [i.role for i in rec.inputs][:3] == ["recording[0]", "recording[1]", "recording[2]"]


def test_list_topics(cli) -> None:
    r = cli("ingest", str(DEMOS / "demo0.mcap"), "--list-topics")
    assert r.exit_code == 0
    assert "/joint_states" in r.stdout and "sensor_msgs/msg/JointState" in r.stdout and "Hz" in r.stdout


def test_rerun_is_up_to_date(cli, tmp_path: Path) -> None:
    out = tmp_path / "e.zarr"
    args = ("ingest", str(DEMOS / "demo0.mcap"), "-o", str(out))
    assert cli(*args).exit_code == 0
    again = cli(*args)
    assert again.exit_code == 0 and "up to date" in again.stderr


def test_config_file_sets_options(cli, tmp_path: Path) -> None:
    cfg = tmp_path / "ingest.yaml"
    cfg.write_text("rate: 15\nobject_topic:\n  can: /object_pose\n")
    out = tmp_path / "e.zarr"
    r = cli("ingest", str(DEMOS / "demo0.mcap"), "--config", str(cfg), "-o", str(out))
    assert r.exit_code == 0, r.output
    data = load_episodes(out)
    assert data.object_names == ["can"]
    assert abs(np.median(np.diff(data.timestamp)) - 1 / 15) < 1e-6  # float64 UNIX seconds: 0.24 us steps
    cfg.write_text("ratee: 15\n")
    _one_line_error(
        cli("ingest", str(DEMOS / "demo0.mcap"), "--config", str(cfg), "-o", str(out), "--force"),
        "ingest.yaml",
        "ratee",
    )


# ----------------------------------------------------------------------------- bad input


def _write(
    path: Path, n: int = 60, names_change: bool = False, nan_at: int | None = None, action_type: str = "joint"
) -> Path:
    with RecordingWriter(path) as w:
        for i in range(n):
            t = 100.0 + i / 30
            names = SAMPLE_JOINT_NAMES[:3] if not (names_change and i == n // 2) else ["a", "b", "c"]
            q = np.full(3, 0.01 * i)
            if nan_at == i:
                q[1] = np.nan
            w.joint_state("/joint_states", t, names, q)
            if action_type == "joint":
                w.joint_state("/joint_commands", t, names, q)
            else:
                w.float_array("/joint_commands", t, q)
            if i % 3 == 0:
                w.pose("/object_pose", t + 0.005, np.array([0.1, 0.0, 0.3]), np.array([0.0, 0.0, 0.0, 1.0]))
    return path


def test_float_array_actions_take_joint_names(cli, tmp_path: Path) -> None:
    rec = _write(tmp_path / "f.mcap", action_type="float")
    out = tmp_path / "f.zarr"
    assert cli("ingest", str(rec), "-o", str(out)).exit_code == 0
    assert load_episodes(out).action_names == SAMPLE_JOINT_NAMES[:3]


def _ingest_error(cli, tmp_path: Path, args: list[str], *fragments: str) -> None:
    out = tmp_path / "out" / "e.zarr"
    _one_line_error(cli("ingest", *args, "-o", str(out)), *fragments)
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir()))


def test_truncated_mcap(cli, tmp_path: Path) -> None:
    data = (DEMOS / "demo0.mcap").read_bytes()
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[: len(data) // 2])
    _ingest_error(cli, tmp_path, [str(bad)], "cut.mcap", "truncated or corrupt MCAP", "messages were readable")
    bad.write_bytes(b"garbage" * 10)
    _ingest_error(cli, tmp_path, [str(bad)], "truncated or corrupt MCAP", "0 messages were readable")


def test_missing_topic_lists_what_is_there(cli, tmp_path: Path) -> None:
    _ingest_error(
        cli,
        tmp_path,
        [str(DEMOS / "demo0.mcap"), "--state-topic", "/nope"],
        "missing topic /nope",
        "/joint_states [sensor_msgs/msg/JointState]",
    )


def test_wrong_message_type(cli, tmp_path: Path) -> None:
    _ingest_error(
        cli,
        tmp_path,
        [str(DEMOS / "demo0.mcap"), "--state-topic", "/object_pose"],
        "topic /object_pose has type geometry_msgs/msg/PoseStamped",
        "expected sensor_msgs/msg/JointState",
    )


def test_changing_joint_names(cli, tmp_path: Path) -> None:
    _ingest_error(cli, tmp_path, [str(_write(tmp_path / "n.mcap", names_change=True))], "n.mcap", "joint names change")


def test_non_finite_values(cli, tmp_path: Path) -> None:
    _ingest_error(cli, tmp_path, [str(_write(tmp_path / "nan.mcap", nan_at=7))], "nan.mcap", "non-finite")


def test_too_short_and_no_valid_frames(cli, tmp_path: Path) -> None:
    rec = str(_write(tmp_path / "s.mcap"))
    _ingest_error(cli, tmp_path, [rec, "--min-frames", "1000"], "s.mcap", "fewer than the minimum")
    _ingest_error(cli, tmp_path, [rec, "--max-pose-gap", "0.01"], "s.mcap", "no valid pose frame")


def test_extrinsics_not_rigid(cli, tmp_path: Path) -> None:
    ext = tmp_path / "ext.json"
    ext.write_text(json.dumps({"T_base_cam": (np.eye(4) * 2).tolist()}))
    _ingest_error(
        cli, tmp_path, [str(DEMOS / "demo0.mcap"), "--extrinsics", str(ext)], "ext.json", "not a rigid transform"
    )
    txt = tmp_path / "ext.txt"
    txt.write_text("1 0 0\n0 1 0\n")
    _ingest_error(cli, tmp_path, [str(DEMOS / "demo0.mcap"), "--extrinsics", str(txt)], "ext.txt", "4x4")


@pytest.mark.parametrize(
    "spoil,fragment",
    [
        ("missing", "no time for pose file"),
        ("missing_file", "no such pose file"),
        ("unparsable", "unparsable pose file"),
        ("not4x4", "not a 4x4 matrix"),
        ("empty", "no pose files"),
    ],
)
def test_bad_pose_folders(cli, tmp_path: Path, spoil: str, fragment: str) -> None:
    folder = tmp_path / "poses"
    shutil.copytree(DEMOS / "demo0_poses", folder)
    files = sorted((folder / "ob_in_cam").glob("*.txt"))
    if spoil == "missing":
        (folder / "timestamps.txt").write_text("\n".join((folder / "timestamps.txt").read_text().splitlines()[:-1]))
    elif spoil == "missing_file":
        files[5].unlink()
    elif spoil == "unparsable":
        files[3].write_text("1 0 0 x\n")
    elif spoil == "not4x4":
        files[3].write_text("1 0 0\n0 1 0\n0 0 1\n")
    else:
        for f in files:
            f.unlink()
    _ingest_error(cli, tmp_path, [str(DEMOS / "demo0.mcap"), "--poses", f"object={folder}"], fragment)


def test_option_errors(cli, tmp_path: Path) -> None:
    _ingest_error(cli, tmp_path, [str(DEMOS / "demo0.mcap"), "--poses", "object"], "NAME=VALUE")
    _ingest_error(
        cli,
        tmp_path,
        [str(DEMOS / "demo0.mcap"), str(DEMOS / "demo1.mcap"), "--poses", f"object={DEMOS / 'demo0_poses'}"],
        "one recording per call",
    )
    _ingest_error(cli, tmp_path, [str(tmp_path / "none.mcap")], "no such file")
