"""Evaluation: the Algorithm-1 controller, metrics on hand-computed cases, the report, --compare, bad inputs."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from test_cli_calibrate import _one_line_error

from pdx_cli.evaluate import legacy_argv
from pipelines.artifacts import open_artifact
from pipelines.dataset.build import relabel
from pipelines.dataset.interaction import end_effector_shift, hand_points_base, scene_of_dataset
from pipelines.evaluation.compare import compare, row_values
from pipelines.evaluation.controller import DREAM, NORMAL, DreamController, clean_e_dyn
from pipelines.evaluation.diagnostics import fdm_copy_ratio, ridge_probe_rms, successor_pairs
from pipelines.evaluation.metrics import arm_joint_count, binary_scores, first_exceed, onset, split_mse
from pipelines.evaluation.offline import EvalConfig, calibrate_tau_dyn, evaluate_offline, evaluation_label, occlude
from pipelines.learning.model_io import load_policy


def test_metrics_on_hand_computed_cases() -> None:
    pred = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 5.0]])
    true = np.array([[0.0, 2.0, 3.0], [1.0, 0.0, 3.0]])
    m = split_mse(pred, true, arm=1)
    assert m["all"] == pytest.approx((1 + 4 + 4) / 6) and m["arm"] == pytest.approx(0.5)
    assert m["hand"] == pytest.approx(8 / 4)
    s = binary_scores(np.array([1, 1, 0, 0, 1], bool), np.array([1, 0, 0, 1, 1], bool))
    assert s["accuracy"] == pytest.approx(0.6) and s["f1"] == pytest.approx(2 * 2 / (2 * 2 + 1 + 1))
    assert onset(np.array([0, 0, 1, 1])) == 2 and onset(np.zeros(3)) is None
    assert first_exceed(np.array([np.nan, 0.1, 0.3, 0.5]), 0.2) == 2 and first_exceed(np.zeros(3), 1) is None
    assert arm_joint_count(["joint_1", "joint_7", "thumb_yaw", "index_joint"]) == 2
    assert arm_joint_count(["shoulder", "elbow"]) == 2


def test_occlusion_freezes_or_removes_object_points() -> None:
    clouds = np.arange(5 * 4 * 3, dtype=np.float64).reshape(5, 4, 3)
    part = np.array([0, 1, -1, -1])
    valid = np.ones(5, bool)
    frozen, ok = occlude(clouds, valid, part, 2, 4, "freeze")
    assert np.array_equal(frozen[2:4, 2:], np.stack([clouds[1, 2:]] * 2))
    assert np.array_equal(frozen[:, :2], clouds[:, :2])
    assert ok.all() and np.array_equal(frozen[4], clouds[4])
    removed, ok = occlude(clouds, valid, part, 2, 4, "remove")
    assert np.isnan(removed[2:4, 2:]).all() and not ok[2:4].any() and ok[[0, 1, 4]].all()


def test_end_effector_shift_moves_the_palm_one_centimetre(chain_outputs: Path) -> None:
    scene = scene_of_dataset(open_artifact(chain_outputs / "dataset.zarr"))
    q = open_artifact(chain_outputs / "dataset.zarr").array("data/state")[0:200:20].astype(np.float64)
    moved_q, hand = end_effector_shift(scene, q, 0.01, np.random.default_rng(0))
    palm = np.isin(scene.regions.index, scene.regions.palm)
    before = hand_points_base(scene, q)
    np.testing.assert_allclose(hand, hand_points_base(scene, moved_q))  # the cloud follows the kinematics
    np.testing.assert_allclose(np.linalg.norm(hand[:, palm].mean(1) - before[:, palm].mean(1), axis=1), 0.01, rtol=0.02)
    assert not np.allclose(moved_q, q)


def test_ridge_probe_and_copy_baseline_on_known_cases() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 5))
    y = x[:, :3] * 0.1 + 0.02  # exactly linear: the probe recovers it
    rms, base = ridge_probe_rms(x[:300], y[:300], x[300:], y[300:])
    assert rms < 1e-3 < base
    frames = np.arange(10)
    assert list(successor_pairs(frames, [(0, 5), (5, 10)], np.ones(10, bool), 1)) == [0, 1, 2, 3, 5, 6, 7, 8]
    valid = np.ones(10, bool)
    valid[2] = False
    assert list(successor_pairs(frames, [(0, 10)], valid, 2)) == [3, 4, 5, 6, 7]


def test_fdm_copy_ratio_of_a_perfect_and_a_copying_model(policy) -> None:
    stage1 = policy.stage1
    z = torch.randn(50, stage1.cfg.encoder.latent)
    actions = np.zeros((50, stage1.fdm.action.in_features), np.float32)
    starts = np.arange(40)
    with torch.no_grad():
        fdm_e, copy_e = fdm_copy_ratio(stage1, z, actions, starts, 1)
        # a latent sequence that follows the FDM exactly: the FDM's error is 0, copying's is not
        chain = [z[0]]
        a = torch.zeros(1, stage1.fdm.horizon, actions.shape[1])
        a[:, 0] = stage1.normalizer.normalize("action", torch.zeros(actions.shape[1]))
        for _ in range(49):
            chain.append(stage1.fdm.predict(chain[-1][None], a, torch.ones(1, dtype=torch.long))[0])
        follow = torch.stack(chain)
        exact, copied = fdm_copy_ratio(stage1, follow, actions, starts, 3)
    assert fdm_e > 0 and copy_e > 0
    assert exact < 1e-8 < copied


@pytest.fixture(scope="module")
def policy(chain_outputs: Path):
    return load_policy(chain_outputs / "policy.zarr")


@pytest.fixture(scope="module")
def frames(chain_outputs: Path) -> dict[str, np.ndarray]:
    art = open_artifact(chain_outputs / "dataset.zarr")
    return {k: art.array(f"data/{k}")[100:140] for k in ("point_cloud", "state", "action")}


def test_controller_switches_exactly_at_tau_and_dreams_with_fdm_latents(policy, frames) -> None:
    clouds, states, actions = frames["point_cloud"], frames["state"], frames["action"]
    probe = DreamController(policy, float("inf"), dream=False)
    e = np.array([probe.step(clouds[t], states[t], executed=actions[t - 1] if t else None).e_dyn for t in range(12)])
    assert np.isnan(e[0]) and np.isfinite(e[1:]).all()
    # halfway between two measured values, so that no frame's e_dyn sits on tau (the controller's FDM call
    # batches the dreaming episodes' roll-out with the check, which moves e_dyn in its last float digits)
    tau = float(np.mean(np.sort(e[1:])[5:7]))
    ctrl = DreamController(policy, tau)
    for t in range(12):
        s = ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
        assert s.e_dyn == pytest.approx(e[t], rel=1e-5, abs=1e-6) or (np.isnan(e[t]) and np.isnan(s.e_dyn))
        expected = NORMAL if t == 0 or e[t] <= tau else DREAM
        assert s.mode == expected, (t, e[t], tau)
    # scripted: a frozen object while the hand moves is inconsistent with the dynamics -> Dream
    ctrl = DreamController(policy, 0.0)
    ctrl.step(clouds[0], states[0])
    z_before = ctrl._last_z_in.clone()
    s = ctrl.step(clouds[5], states[5], executed=actions[0])
    assert s.mode == DREAM
    with torch.inference_mode():
        expected_z = ctrl._fdm(z_before, actions[0][None])  # (1, D): the controller holds one episode
    assert torch.allclose(ctrl._last_z_in, expected_z, atol=1e-6)  # z^in is the FDM latent, not E(P)


def test_an_unseen_object_is_dream_mode_whatever_e_dyn_says(policy, frames, chain_outputs: Path) -> None:
    part = open_artifact(chain_outputs / "dataset.zarr").array("meta/point_part")[...]
    clouds, states, actions = frames["point_cloud"].copy(), frames["state"], frames["action"]
    clouds[2:4, part < 0] = np.nan  # the tracker lost the object for 2 frames
    ctrl = DreamController(policy, float("inf"))  # e_dyn never exceeds tau
    modes = [ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None).mode for t in range(6)]
    assert modes == [NORMAL, NORMAL, DREAM, DREAM, NORMAL, NORMAL]
    off = DreamController(policy, float("inf"), dream=False)  # w/o closed-loop: never dreams
    assert {off.step(clouds[t], states[t]).mode for t in range(6)} == {NORMAL}


def test_clean_e_dyn_in_one_batch_is_the_controllers_check(policy, frames) -> None:
    """tau_dyn's clean e^dyn, computed for all frames at once, is what a Dream-off controller measures frame
    by frame (the executed actions fed back)."""
    clouds, states, actions = frames["point_cloud"][:12], frames["state"][:12], frames["action"][:12]
    probe = DreamController(policy, float("inf"), dream=False)
    stepped = [probe.step(clouds[t], states[t], executed=actions[t - 1] if t else None).e_dyn for t in range(12)]
    batched = clean_e_dyn(policy, clouds, states, actions)
    assert np.isnan(batched[0]) and np.isnan(stepped[0]) and np.all(batched[1:] > 0)
    np.testing.assert_allclose(batched[1:], stepped[1:], rtol=1e-4, atol=1e-6)


def test_dream_mode_holds_the_geometry_of_the_last_trusted_frame(policy, frames, chain_outputs: Path) -> None:
    """In Dream mode the geometry condition comes from the last trusted frame (the part centroids held,
    the hand's centroid measured now), not from the corrupted cloud; without Dream it is the observation's."""
    from pipelines.learning.cloud_features import held_geometry, part_touches_hand

    part = torch.as_tensor(open_artifact(chain_outputs / "dataset.zarr").array("meta/point_part")[...])
    clouds, states, actions = frames["point_cloud"].copy(), frames["state"], frames["action"]
    ctrl = DreamController(policy, float("inf"))
    off = DreamController(policy, float("inf"), dream=False)
    clouds[3:6, part.numpy() < 0] = np.nan  # the tracker lost the objects: Dream mode whatever e_dyn says
    clouds[8:10, part.numpy() < 0] = np.nan  # and again, after two trusted frames
    seen = []
    for t in range(11):
        ctrl.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
        off.step(clouds[t], states[t], executed=actions[t - 1] if t else None)
        seen.append((ctrl.mode, ctrl._geometry[-1][0].clone(), off._geometry[-1][0].clone()))
    assert [m for m, _, _ in seen] == [NORMAL] * 3 + [DREAM] * 3 + [NORMAL] * 2 + [DREAM] * 2 + [NORMAL]
    c = torch.as_tensor(clouds)
    for last, dreamt in ((2, (3, 4, 5)), (7, (8, 9))):  # each Dream period holds its own last trusted frame
        trusted = policy.observation_geometry(c[last])
        parts = trusted[3:].reshape(-1, 3)
        touching = part_touches_hand(c[last], part, 0.02)
        for t in dreamt:
            hand_now = policy.observation_geometry(torch.nan_to_num(c[t]))[:3]
            expected = held_geometry(hand_now, parts + trusted[:3], parts, touching)
            torch.testing.assert_close(seen[t][1], expected)
            assert torch.isfinite(seen[t][1]).all() and torch.isnan(seen[t][2][3:]).all()  # w/o Dream: NaN observation
    assert not torch.allclose(policy.observation_geometry(c[2]), policy.observation_geometry(c[7]))
    for t in (0, 1, 2, 6, 7, 10):  # trusted frames: the observation itself
        torch.testing.assert_close(seen[t][1], policy.observation_geometry(c[t]))


def test_without_a_trained_fdm_there_is_no_dream_mode(chain_outputs: Path, frames) -> None:
    """w/o FDM (stage 1 trained with loss.forward = 0): its FDM is untrained, so no e^dyn, no Dream mode,
    an infinite tau_dyn, even for an unseen object, and the ablation's label says so."""
    policy = load_policy(chain_outputs / "policy.zarr")
    assert policy.has_fdm
    policy.stage1.cfg.loss.forward = 0.0
    assert not policy.has_fdm
    part = open_artifact(chain_outputs / "dataset.zarr").array("meta/point_part")[...]
    clouds = frames["point_cloud"].copy()
    clouds[2:4, part < 0] = np.nan
    ctrl = DreamController(policy, 0.0)  # with an FDM every frame would be Dream mode
    steps = [ctrl.step(clouds[t], frames["state"][t]) for t in range(5)]
    assert {s.mode for s in steps} == {NORMAL} and all(np.isnan(s.e_dyn) for s in steps)
    assert calibrate_tau_dyn(policy, {}, part, EvalConfig(), print).tau == float("inf")
    art = open_artifact(chain_outputs / "policy.zarr")
    spoiled = SimpleNamespace(attrs={**art.attrs, "stage1_config": {**art.attrs["stage1_config"], "loss.forward": 0}})
    assert evaluation_label(spoiled, EvalConfig()).endswith("w/o FDM")
    x0 = SimpleNamespace(attrs={**art.attrs, "config": {**art.attrs["config"], "policy.prediction": "sample"}})
    assert evaluation_label(x0, EvalConfig()) == evaluation_label(art, EvalConfig()) + " (x0)"  # its own row


def test_two_controllers_do_not_interfere(policy, frames) -> None:
    clouds, states = frames["point_cloud"], frames["state"]
    a, b, c = (
        DreamController(policy, 0.5, seed=1),
        DreamController(policy, 0.5, seed=1),
        DreamController(policy, 0.5, seed=1),
    )
    solo = [c.step(clouds[t], states[t]).action for t in range(10)]
    mixed = []
    for t in range(10):
        mixed.append(a.step(clouds[t], states[t]).action)
        b.step(clouds[9 - t], states[9 - t])  # another episode in between
    assert all(np.array_equal(x, y) for x, y in zip(solo, mixed, strict=True))
    a.reset()
    first = a.step(clouds[0], states[0])
    assert first.plan is not None and np.array_equal(first.action, solo[0])  # reset: same start again
    # per episode: its own noise (another first chunk), and the same noise when the episode runs again
    episode = [a.reset(episode=e) or a.step(clouds[0], states[0]).action for e in (100000, 100001, 100000)]
    assert not np.allclose(episode[0], episode[1]) and np.array_equal(episode[0], episode[2])


@pytest.fixture(scope="module")
def evaluated(chain_outputs: Path, tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("eval")
    out = root / "eval.zarr"
    outcome = evaluate_offline(
        chain_outputs / "policy.zarr",
        chain_outputs / "dataset.zarr",
        out,
        EvalConfig(occlusion_s=[1.0, 2.0]),
        report=root / "report",
    )
    return out, outcome.headline


def test_an_episode_without_contact_evaluates_with_null_occlusion_rows(chain_outputs: Path, tmp_path: Path) -> None:
    """A valid dataset whose episodes never reach contact (here: relabelled with tau 0.99) has no occlusion
    window: the rows say 0 episodes and hold null, the report says why, and nothing warns."""
    relabel(chain_outputs / "dataset.zarr", 0.99, tmp_path / "no_contact.zarr")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        outcome = evaluate_offline(
            chain_outputs / "policy.zarr",
            tmp_path / "no_contact.zarr",
            tmp_path / "e.zarr",
            EvalConfig(occlusion_s=[1.0]),
            report=tmp_path / "report",
        )
    rows = outcome.headline["occlusion"]
    assert [r["episodes"] for r in rows] == [0, 0] and all(r["deviation_during"] is None for r in rows)
    assert "have no occlusion window" in (tmp_path / "report" / "report.md").read_text()
    assert open_artifact(tmp_path / "e.zarr").array("occlusion/e_dyn_example").shape == (0,)


def test_evaluation_artifact_and_report(evaluated, chain_outputs: Path) -> None:
    out, h = evaluated
    art = open_artifact(out)
    assert art.meta.kind == "evaluation" and [i.role for i in art.meta.inputs] == ["policy", "dataset"]
    for key in ("controller_hz", "action_mse", "phase_accuracy", "tau_dyn"):
        assert isinstance(art.attrs[key], float) and np.isfinite(art.attrs[key]), key
    assert art.attrs["phase_accuracy"] > 0.8 and art.attrs["episodes"] == 1
    a = art.attrs
    assert a["tau_dyn_rule"] == "ee-1cm-floor" and a["tau_dyn"] == max(a["tau_dyn_ee_1cm"], a["tau_dyn_percentile"]) > 0
    for key in (
        "action_mse_hold",
        "fdm_copy_ratio",
        "fdm_copy_ratio_horizon",
        "idm_inference_mse",
        "idm_dream_mse",
        "latent_probe_rms_m",
        "latent_probe_baseline_m",
    ):
        assert art.attrs[key] is not None and art.attrs[key] > 0, key
    moving = int((~load_policy(chain_outputs / "policy.zarr").action_fixed).sum())
    assert art.attrs["action_features_scored"] == moving > 0
    # the sample chain's models do their jobs on the inference path: the policy beats repeating the last
    # action (measured 0.0044 against 0.0072; arm and hand each) and the FDM beats "nothing changes" (0.68)
    assert art.attrs["action_mse"] < 0.85 * art.attrs["action_mse_hold"]
    assert art.attrs["action_mse_arm"] < art.attrs["action_mse_hold_arm"]
    assert art.attrs["action_mse_hand"] < art.attrs["action_mse_hold_hand"]
    assert art.attrs["fdm_copy_ratio"] < 0.9 and art.attrs["fdm_copy_ratio_horizon"] < 0.9
    assert art.array("occlusion/deviation").shape[:2] == (2, 2)
    assert len(art.attrs["occlusion"]) == 4
    errors = art.array("chunks/error_chunk")[...]
    assert art.attrs["action_mse"] == pytest.approx(
        float(np.average(errors, weights=None)), rel=0.3
    )  # chunks of equal length but the last
    report = out.parent / "report"
    text = (report / "report.md").read_text()
    assert "Occlusion robustness" in text and f"{h['controller_hz']:.4g} Hz" in text
    for name in ("e_dyn.png", "occlusion.png", "p_int_attention.png"):
        png = report / name
        assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"]({name})" in text


def test_compare_table_equals_single_evaluations(evaluated, chain_outputs: Path, tmp_path: Path) -> None:
    out, h = evaluated
    twin = tmp_path / "twin.zarr"
    shutil.copytree(chain_outputs / "policy.zarr", twin)
    rows, files = compare(
        [chain_outputs / "policy.zarr", twin], None, tmp_path / "table", EvalConfig(occlusion_s=[1.0, 2.0])
    )
    assert len(rows) == 1 and rows[0]["artifacts"] == 2 and rows[0]["variant"] == "proxidex + state + geometry"
    single = row_values(dict(open_artifact(out).attrs))
    for key in ("action_mse", "phase_accuracy", "occlusion_deviation_dream", "idm_latent_mse"):
        assert rows[0][key] == pytest.approx(single[key], rel=1e-6), key
        assert rows[0][f"{key}_std"] == pytest.approx(0.0, abs=1e-9)
    assert "± " in (tmp_path / "table" / "table.md").read_text()
    assert (tmp_path / "table" / "table.csv").read_text().startswith("variant,artifacts,")
    assert (tmp_path / "table" / "table.png").stat().st_size > 5_000


def test_a_table_of_offline_evaluations_holds_one_dataset(evaluated, cli, tmp_path: Path) -> None:
    out, _ = evaluated
    r = cli("eval", "table", str(out), "-o", str(tmp_path / "table"))
    assert r.exit_code == 0, r.output
    single = row_values(dict(open_artifact(out).attrs))
    row = next(csv.DictReader((tmp_path / "table" / "table.csv").open()))
    assert float(row["action_mse"]) == pytest.approx(single["action_mse"], rel=1e-6)
    elsewhere = tmp_path / "elsewhere.zarr"  # the same evaluation, as if of another dataset
    shutil.copytree(out, elsewhere)
    meta = json.loads((elsewhere / "zarr.json").read_text())
    data = next(i for i in meta["attributes"]["pdx"]["inputs"] if i["role"] == "dataset")
    data["path"], data["digest"] = "other-dataset.zarr", "sha256:" + "0" * 64
    (elsewhere / "zarr.json").write_text(json.dumps(meta))
    r = cli("eval", "table", str(out), str(elsewhere), "-o", str(tmp_path / "bad"))
    assert r.exit_code == 2 and "elsewhere.zarr: evaluated on the dataset other-dataset.zarr" in r.stderr, r.stderr
    assert not (tmp_path / "bad").exists()


def test_eval_cli_and_bad_inputs(cli, chain_outputs: Path, tmp_path: Path) -> None:
    pol, ds = str(chain_outputs / "policy.zarr"), str(chain_outputs / "dataset.zarr")
    out = tmp_path / "e.zarr"
    r = cli("eval", "offline", pol, ds, "-o", str(out), "--occlusion", "1")
    assert r.exit_code == 0, r.output
    assert "controller" in r.stderr and (tmp_path / "e_report" / "report.md").is_file()
    info = json.loads(cli("inspect", str(out), "--json").stdout)
    assert {"controller_hz", "action_mse", "phase_accuracy", "tau_dyn"} <= set(info["attrs"])
    bad = str(tmp_path / "x.zarr")
    _one_line_error(cli("eval", "offline", ds, ds, "-o", bad), "expected a 'policy' artifact")
    _one_line_error(cli("eval", "offline", pol, str(chain_outputs / "stage1.zarr"), "-o", bad), "dataset")
    _one_line_error(cli("eval", "offline", pol, ds, "-o", bad, "--split", "test"), "unknown split 'test'")
    _one_line_error(cli("eval", "offline", pol, "-o", bad), "expected POLICY DATASET")
    _one_line_error(
        cli("eval", "offline", pol, ds, "-o", bad, "--tau-rule", "median"), "tau rule must be one of ee-1cm"
    )
    other = tmp_path / "other_policy.zarr"
    shutil.copytree(pol, other)
    meta = json.loads((other / "zarr.json").read_text())
    meta["attributes"]["action_dim"] = 7
    (other / "zarr.json").write_text(json.dumps(meta))
    _one_line_error(cli("eval", "offline", str(other), ds, "-o", bad), "policy was trained with action_dim 7", "has 13")
    assert not Path(bad).exists()


def test_the_old_eval_spelling_still_works(chain_outputs: Path, tmp_path: Path) -> None:
    assert legacy_argv(["eval", "p.zarr", "d.zarr", "-o", "e.zarr"])[0] == [
        "eval",
        "offline",
        "p.zarr",
        "d.zarr",
        "-o",
        "e.zarr",
    ]
    assert legacy_argv(["--debug", "eval", "p.zarr", "--sim", "door", "-o", "e.zarr"])[0] == [
        "--debug",
        "eval",
        "sim",
        "p.zarr",
        "--task",
        "door",
        "-o",
        "e.zarr",
    ]
    assert legacy_argv(["eval", "--compare", "a.zarr", "b.zarr", "--sim", "relocate", "-o", "t"])[0] == [
        "eval",
        "compare",
        "a.zarr",
        "b.zarr",
        "--task",
        "relocate",
        "-o",
        "t",
    ]
    for unchanged in (["eval", "offline", "p", "d"], ["eval", "--help"], ["eval"], ["train", "stage1"]):
        assert legacy_argv(unchanged) == (unchanged, None)
    ds, bad = str(chain_outputs / "dataset.zarr"), tmp_path / "x.zarr"
    pdx = Path(sys.executable).parent / "pdx"
    r = subprocess.run([str(pdx), "eval", ds, ds, "-o", str(bad)], capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 2, r.stderr
    assert "is now 'pdx eval offline ...'" in lines[0] and "expected a 'policy' artifact" in lines[1]
    assert not bad.exists()


def test_eval_refuses_actions_in_other_units(cli, chain_outputs: Path, tmp_path: Path) -> None:
    import zarr

    degrees = tmp_path / "dataset_degrees.zarr"
    shutil.copytree(chain_outputs / "dataset.zarr", degrees)
    actions = zarr.open_array(str(degrees / "data" / "action"), mode="r+")
    actions[...] = np.degrees(actions[...])
    _one_line_error(
        cli(
            "eval",
            "offline",
            str(chain_outputs / "policy.zarr"),
            str(degrees),
            "-o",
            str(tmp_path / "x.zarr"),
            "--occlusion",
            "1",
        ),
        "action 'joint_",
        "other units",
    )
    assert not (tmp_path / "x.zarr").exists()


def test_a_gap_smaller_than_its_spread_is_marked_as_no_gap(tmp_path: Path) -> None:
    from pipelines.evaluation.compare import _write_tables, mark_gaps

    rows = [
        {"variant": "proxidex", "artifacts": 2, "success": 80.0, "success_std": 6.0},
        {"variant": "no-prox", "artifacts": 2, "success": 75.0, "success_std": 8.0},
        {"variant": "dp3", "artifacts": 2, "success": 40.0, "success_std": 5.0},
    ]
    mark_gaps(rows, "success")
    assert rows[1]["success_gap"] == -5.0 and rows[1]["success_gap_spread"] == pytest.approx(10.0)
    assert rows[1]["success_gap_within_spread"] and not rows[2]["success_gap_within_spread"]
    table = _write_tables(rows, tmp_path, ("success",), gap="success").read_text()
    assert "| success | success gap to proxidex |" in table
    assert "| no-prox | 2 | 75 ± 8 | -5 (within ±10: no gap) |" in table and "| dp3 | 2 | 40 ± 5 | -40 |" in table
    # three seeds' 80 % averaged in floats: the table says 80 ± 0 and a gap of +0, not 1e-14
    noisy = [
        {"variant": "proxidex", "artifacts": 1, "success": 80.0, "success_std": 1.1e-14},
        {"variant": "dp3", "artifacts": 1, "success": 80.0 - 1.4e-14, "success_std": 4.1},
    ]
    mark_gaps(noisy, "success")
    table = _write_tables(noisy, tmp_path, ("success",), always_std=("success",), gap="success").read_text()
    assert "| proxidex | 1 | 80 ± 0 | — |" in table and "| dp3 | 1 | 80 ± 4.1 | +0 (within ±4.1: no gap) |" in table
