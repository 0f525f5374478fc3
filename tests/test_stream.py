"""``pdx stream``: the published region proximity equals build-dataset's for the same recording (replayed from
MCAP and sent live over ZeroMQ), a live world's faults are counted and shown, bad inputs are one line each,
and a real headless Chromium sees the hand's colours change between approach and contact."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from test_cli_calibrate import _one_line_error

from pipelines.artifacts import DATASET, open_artifact
from pipelines.dataset.build import run_build_dataset
from pipelines.dataset.interaction import scene_of_dataset
from pipelines.dataset.request import BuildRequest
from pipelines.geometry.transforms import matrix_to_quat
from pipelines.ingest.mcap_io import RecordingWriter
from pipelines.ingest.step import IngestRequest, run_ingest
from pipelines.stream.headless import HeadlessBrowser, find_chromium
from pipelines.stream.live import LiveFeaturiser
from pipelines.stream.messages import (
    JointState,
    Malformed,
    ObjectPose,
    decode_frame,
    decode_input,
    encode_joint_state,
    encode_pose,
)
from pipelines.stream.request import StreamRequest
from pipelines.stream.session import run_stream
from pipelines.synthetic.demos import SAMPLE_JOINT_NAMES, Demonstration

zmq = pytest.importorskip("zmq")
REPO = Path(__file__).resolve().parent.parent
HAND = REPO / "sample_data" / "hand" / "hand.urdf"
RATE_HZ = 30.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _aligned_messages(n: int = 225) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(stamp s, joint values, object pose in the base frame) on one 30 Hz clock: the sample demonstration."""
    demo = Demonstration(0, 1000.0)
    t = np.arange(n) / RATE_HZ
    return list(zip(1000.0 + t, demo.joint_pos(t), demo.object_pose_base(t), strict=True))


@pytest.fixture(scope="module")
def aligned(chain_data: Path, tmp_path_factory) -> dict[str, Path]:
    """A recording whose poses share the joint states' stamps (each pose written just before its joint state),
    ingested without extrinsics and built into a dataset with the sample hand and the chain's object."""
    d = tmp_path_factory.mktemp("aligned")
    rec = d / "aligned.mcap"
    with RecordingWriter(rec) as w:
        for stamp, q, T in _aligned_messages():
            w.pose("/object_pose", stamp, T[:3, 3], matrix_to_quat(T[None, :3, :3])[0], frame="base")
            w.joint_state("/joint_states", stamp, SAMPLE_JOINT_NAMES, q)
            w.joint_state("/joint_commands", stamp, SAMPLE_JOINT_NAMES, q)
    run_ingest(IngestRequest(recordings=(rec,), val_fraction=0.0), d / "episodes.zarr")
    req = BuildRequest(episodes=d / "episodes.zarr", objects=((None, chain_data / "object.zarr"),), hand=HAND)
    run_build_dataset(req, d / "dataset.zarr")
    return {"recording": rec, "dataset": d / "dataset.zarr"}


def _stream_in_thread(req: StreamRequest, ready=None) -> tuple[threading.Thread, threading.Event, dict]:
    stop, out = threading.Event(), {}

    def run() -> None:
        try:
            out["summary"] = run_stream(req, None, stop, ready=ready)
        except BaseException as exc:  # reported by the test
            out["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, stop, out


def _subscriber(address: str):
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, 20000)
    sub.connect(address)
    return sub


@pytest.mark.parametrize("kind", ["mcap", "zmq"])
def test_published_proximity_equals_build_dataset(aligned: dict[str, Path], kind: str) -> None:
    out_addr = f"tcp://127.0.0.1:{_free_port()}"
    in_addr = f"tcp://127.0.0.1:{_free_port()}"
    messages = _aligned_messages()
    source = f"mcap:{aligned['recording']}" if kind == "mcap" else f"zmq:{in_addr}"
    req = StreamRequest(
        source=source, dataset=aligned["dataset"], speed=0.0, exit_at_end=True, viewer=False,
        publish=out_addr, publish_eta=True,
    )  # fmt: skip
    sub = _subscriber(out_addr)
    sender = None
    if kind == "zmq":
        sender = zmq.Context.instance().socket(zmq.PUB)
        sender.bind(in_addr)
    go = threading.Event()

    def ready(_viewer) -> None:
        time.sleep(0.5)  # the subscriber and the sender join before the first frame (ZeroMQ's slow joiner)
        go.set()

    thread, stop, result = _stream_in_thread(req, ready)
    assert go.wait(60), result
    if sender is not None:
        for stamp, q, T in messages:
            sender.send(encode_pose(stamp, "object", T[:3, 3], matrix_to_quat(T[None, :3, :3])[0]))
            sender.send(encode_joint_state(stamp, SAMPLE_JOINT_NAMES, q))
    frames = [decode_frame(sub.recv_multipart()) for _ in messages]
    stop.set()
    thread.join(30)
    sub.close()
    if sender is not None:
        sender.close()
    assert "error" not in result, result
    ds = zarr.open_group(str(aligned["dataset"]), mode="r")
    t, prox, eta = ds["data/timestamp"][:], ds["data/prox"][:], ds["data/hand_eta"][:]
    assert [f.header["seq"] for f in frames] == list(range(len(messages)))
    contact = 0
    for f in frames:
        k = int(np.argmin(np.abs(t - f.header["stamp"])))
        assert abs(t[k] - f.header["stamp"]) < 1e-6
        assert f.header["objects"]["object"]["tracked"]
        np.testing.assert_allclose(f.prox, prox[k], atol=1e-6)
        np.testing.assert_allclose(f.eta, eta[k], atol=1e-6)
        contact += f.header["phase"]
    assert 0 < contact < len(frames)  # the recording has both phases
    assert f.header["regions"] == list(open_artifact(aligned["dataset"], DATASET).root["meta"].attrs["region_names"])


def _featuriser(chain_data: Path, extrapolate: bool = True) -> LiveFeaturiser:
    scene = scene_of_dataset(open_artifact(chain_data / "dataset.zarr", DATASET))
    return LiveFeaturiser(scene, 0.1, max_pose_age_s=0.35, gap_s=0.1, extrapolate=extrapolate)


def _pose(stamp: float, T: np.ndarray, tracked: bool = True) -> ObjectPose:
    return ObjectPose(stamp, "object", T[:3, 3], matrix_to_quat(T[None, :3, :3])[0], tracked)


def test_live_faults_are_counted_and_stale_poses_not_used(chain_data: Path) -> None:
    feat = _featuriser(chain_data)
    (t0, q0, T0), (t1, q1, _), (t2, q2, _) = _aligned_messages(3)
    names = tuple(SAMPLE_JOINT_NAMES)
    first = feat.joint_state(JointState(t0, names, q0), 0.0, 0.0)
    assert first is not None and not first.tracked[0] and first.prox is None and first.phase is None
    assert np.isnan(first.eta).all() and np.isinf(first.pose_age[0])  # no pose yet: nothing invented
    feat.pose(_pose(t0, T0))
    fresh = feat.joint_state(JointState(t1, names, q1), 0.0, 0.0)
    assert fresh.tracked[0] and fresh.prox is not None and fresh.pose_age[0] == pytest.approx(t1 - t0)
    assert feat.joint_state(JointState(t0 + 0.01, names, q1), 0.0, 0.0) is None  # older than the last one
    assert feat.counters.out_of_order == 1
    late = feat.joint_state(JointState(t1 + 0.5, names, q2), 0.0, 0.0)  # a 0.5 s gap: the pose is 0.53 s old
    assert feat.counters.gaps == 1 and not late.tracked[0] and late.prox is None
    feat.pose(_pose(t1 + 0.55, T0, tracked=False))  # the tracker lost the object
    lost = feat.joint_state(JointState(t1 + 0.56, names, q2), 0.0, 0.0)
    assert not lost.tracked[0] and lost.prox is None
    skew = T0.copy()
    skew[:3, :3] *= 1.2  # not a rotation
    feat.pose(ObjectPose(t1 + 0.57, "object", skew[:3, 3], np.array([0.0, 0.0, 0.0, 1.2])))
    feat.pose(ObjectPose(t1 + 0.58, "cup", T0[:3, 3], np.array([0.0, 0.0, 0.0, 1.0])))
    assert feat.counters.rejected_poses == 1 and feat.counters.unknown_objects == 1
    assert feat.joint_state(JointState(t1 + 0.6, names[:-1], q2[:-1]), 0.0, 0.0) is None
    assert feat.counters.malformed == 1 and feat.counters.frames == 4


def _moving(t: float) -> np.ndarray:
    """An object moving at constant velocity: 0.2 m/s along x, turning at 0.5 rad/s about z (base frame)."""
    c, s = np.cos(0.5 * t), np.sin(0.5 * t)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.3 + 0.2 * t, 0.0, 0.1]
    return T


def test_live_poses_are_extrapolated_to_the_frame_stamp_and_held_without_two_samples(chain_data: Path) -> None:
    """A 10 Hz tracker on a steadily moving object: each frame's pose is the object's true pose at the frame's
    stamp (extrapolated from the two latest samples); with one sample, across a gap longer than ingest's
    max pose gap, after a lost message and with --no-extrapolate the latest sample is held."""
    names = tuple(SAMPLE_JOINT_NAMES)
    q = _aligned_messages(1)[0][1]
    live, held = _featuriser(chain_data), _featuriser(chain_data, extrapolate=False)
    live.pose(_pose(0.0, _moving(0.0)))
    one = live.joint_state(JointState(0.05, names, q), 0.0, 0.0)
    np.testing.assert_allclose(one.poses[0], _moving(0.0), atol=1e-9)  # one sample: held
    for k, stamp in enumerate(np.arange(0.1, 0.5, 0.1)):
        for f in (live, held):
            f.pose(_pose(stamp, _moving(stamp)))
        for dt in (0.0, 0.03, 0.07):  # frames between this capture and the next
            frame = live.joint_state(JointState(stamp + dt + 1e-3 * k, names, q), 0.0, 0.0)
            np.testing.assert_allclose(frame.poses[0], _moving(stamp + dt + 1e-3 * k), atol=1e-6)
            lag = held.joint_state(JointState(stamp + dt + 1e-3 * k, names, q), 0.0, 0.0)
            np.testing.assert_allclose(lag.poses[0], _moving(stamp), atol=1e-9)
    live.pose(_pose(0.45, _moving(0.45), tracked=False))  # lost: a new run starts
    live.pose(_pose(0.5, _moving(0.5)))
    np.testing.assert_allclose(live.joint_state(JointState(0.55, names, q), 0.0, 0.0).poses[0], _moving(0.5), atol=1e-9)
    live.pose(_pose(0.9, _moving(0.9)))  # 0.4 s after the last sample: too far apart to extrapolate from
    np.testing.assert_allclose(live.joint_state(JointState(0.95, names, q), 0.0, 0.0).poses[0], _moving(0.9), atol=1e-9)


def test_input_messages_round_trip_and_malformed_ones_are_named() -> None:
    q = np.array([0.1, -0.2])
    js = decode_input(encode_joint_state(1.5, ["a", "b"], q))
    assert isinstance(js, JointState) and js.names == ("a", "b") and np.array_equal(js.position, q)
    pose = decode_input(encode_pose(2.0, "can", np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0]), False))
    assert isinstance(pose, ObjectPose) and pose.name == "can" and not pose.tracked
    bad = {
        b"\xff": "not JSON",
        b"[1]": "not a JSON object",
        b'{"format": "x"}': "format 'x'",
        b'{"format": "pdx.stream.input/1", "type": "joint_state", "stamp": 1, "name": ["a"], "position": [1, 2]}': (
            "'position' must have 1 numbers"
        ),
        b'{"format": "pdx.stream.input/1", "type": "object_pose", "stamp": "now"}': "'object' must name",
        b'{"format": "pdx.stream.input/1", "type": "joint_state", "stamp": NaN, "name": [], "position": []}': (
            "'stamp' must be a finite"
        ),
        b'{"format": "pdx.stream.input/1", "type": "wrench"}': "type 'wrench'",
    }
    for data, fragment in bad.items():
        with pytest.raises(Malformed, match=fragment):
            decode_input(data)


def test_a_silent_source_shows_no_data_and_malformed_messages_are_counted(chain_data: Path) -> None:
    in_addr = f"tcp://127.0.0.1:{_free_port()}"
    sender = zmq.Context.instance().socket(zmq.PUB)
    sender.bind(in_addr)
    req = StreamRequest(source=f"zmq:{in_addr}", dataset=chain_data / "dataset.zarr", port=_free_port())
    viewers = []
    thread, stop, result = _stream_in_thread(req, ready=viewers.append)
    deadline = time.monotonic() + 60
    while not viewers and time.monotonic() < deadline:
        time.sleep(0.1)
    assert viewers, result
    time.sleep(0.5)
    for _ in range(3):
        sender.send(b"not json")
    time.sleep(1.8)
    text = viewers[0].state_box.content
    stop.set()
    thread.join(30)
    sender.close()
    assert "error" not in result, result
    assert "no data for 1 s" in text or "no data for 2 s" in text, text
    assert "3 malformed" in text, text
    assert result["summary"].counters.malformed == 3 and result["summary"].frames == 0


def test_bad_inputs_are_one_line(cli, chain_data: Path, tmp_path: Path, monkeypatch) -> None:
    ds = str(chain_data / "dataset.zarr")
    demo = str(REPO / "sample_data" / "demos" / "demo0.mcap")
    _one_line_error(cli("stream", "--dataset", ds, "--source", "ros2:/joint_states"), "--source 'ros2:/joint_states'")
    _one_line_error(cli("stream", "--dataset", ds, "--source", "mcap:nowhere.mcap"), "nowhere.mcap", "no such")
    bad_hand = tmp_path / "hand.urdf"
    bad_hand.write_text("<robot name='x'><link name='a'></robot>")
    _one_line_error(
        cli("stream", "--hand", str(bad_hand), "--object", f"object={chain_data / 'object.zarr'}",
            "--source", f"mcap:{demo}"),
        str(bad_hand),
    )  # fmt: skip
    _one_line_error(cli("stream", "--source", f"mcap:{demo}"), "--dataset", "--hand")
    _one_line_error(
        cli("stream", "--dataset", ds, "--hand", str(HAND), "--source", f"mcap:{demo}"), "--hand", "--dataset gives"
    )
    _one_line_error(
        cli("stream", "--dataset", ds, "--source", f"mcap:{demo}", "--state-topic", "/nope"), "missing topic /nope"
    )
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        port = busy.getsockname()[1]
        busy_port = cli("stream", "--dataset", ds, "--source", f"mcap:{demo}", "--port", str(port))
        _one_line_error(busy_port, f"--port {port}", "in use")
    _one_line_error(cli("stream", "--dataset", ds, "--source", f"mcap:{demo}", "--speed", "-1"), "--speed")
    monkeypatch.setitem(sys.modules, "viser", None)
    _one_line_error(cli("stream", "--dataset", ds, "--source", f"mcap:{demo}"), "pip install 'pdx[stream]'")


def _hot_and_base_pixels(path: Path) -> tuple[int, int]:
    """Pixels of the 3-D view near c_hot and near c_base, the GUI panel (right), the notice (top left) and the
    axes gizmo (bottom left) left out."""
    bgr = cv2.imread(str(path))
    bgr = bgr[130 : bgr.shape[0] - 80, : bgr.shape[1] - 340].astype(int)
    b, g, r = bgr[..., 0], bgr[..., 1], bgr[..., 2]
    hot = (r > 170) & (g < 110) & (b < 110)
    base = (b > 170) & (r < 110) & (g < 170)
    return int(hot.sum()), int(base.sum())


HOLD_FRAMES = 450  # 15 s at 30 Hz: a screenshot can take 8 s on a loaded 2-core machine, and must end in its hold


def _hold_recording(path: Path) -> None:
    """15 s held at the sample demonstration's pose at 0.5 s (approaching, the hand far from the can), then
    15 s at its pose at 3.5 s (grasping it): poses and joint states on one 30 Hz clock, base frame."""
    demo = Demonstration(0, 1000.0)
    with RecordingWriter(path) as w:
        for k in range(2 * HOLD_FRAMES):
            at = np.array([0.5 if k < HOLD_FRAMES else 3.5])
            q, T, stamp = demo.joint_pos(at)[0], demo.object_pose_base(at)[0], 1000.0 + k / RATE_HZ
            w.pose("/object_pose", stamp, T[:3, 3], matrix_to_quat(T[None, :3, :3])[0], frame="base")
            w.joint_state("/joint_states", stamp, SAMPLE_JOINT_NAMES, q)


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium (bash scripts/setup.sh --dev installs it)")
def test_chromium_sees_the_hand_turn_hot_in_contact(aligned: dict[str, Path], tmp_path: Path) -> None:
    port, out_addr = _free_port(), f"tcp://127.0.0.1:{_free_port()}"
    rec = tmp_path / "hold.mcap"
    _hold_recording(rec)
    req = StreamRequest(
        source=f"mcap:{rec}", dataset=aligned["dataset"], port=port, host="127.0.0.1", publish=out_addr,
    )  # fmt: skip
    sub = _subscriber(out_addr)
    browsers = []

    def ready(viewer) -> None:  # the replay starts once a real browser watches
        browsers.append(HeadlessBrowser(viewer.url, 960, 600))
        deadline = time.monotonic() + 60
        while viewer.clients() == 0 and time.monotonic() < deadline:
            time.sleep(0.2)
        browsers[0].screenshot(tmp_path / "warm-up.png")  # the first capture is slow (seconds): not on the clock

    thread, stop, result = _stream_in_thread(req, ready)
    shots, phases = {}, {}
    try:
        while len(shots) < 2:
            frame = decode_frame(sub.recv_multipart())
            seq = frame.header["seq"]
            phases[seq] = frame.header["phase"]
            if "approach" not in shots and seq >= 60:  # 2 s into the approach hold
                shots["approach"] = browsers[0].screenshot(tmp_path / "approach.png")
            elif "approach" in shots and seq >= HOLD_FRAMES + 60:  # 2 s into the contact hold
                shots["contact"] = browsers[0].screenshot(tmp_path / "contact.png")
                phases["shown"] = seq
    finally:
        stop.set()
        thread.join(30)
        sub.close()
        for b in browsers:
            b.close()
    assert "error" not in result, result
    assert phases[60] == 0 and phases[HOLD_FRAMES + 60] == 1
    hot_before, base_before = _hot_and_base_pixels(shots["approach"])
    hot_after, _ = _hot_and_base_pixels(shots["contact"])
    assert base_before > 200, base_before  # the hand is drawn, at c_base
    assert hot_before < 10, hot_before
    assert hot_after > 100 and hot_after > 10 * max(hot_before, 1), (hot_before, hot_after)


def test_ctrl_c_stops_cleanly(chain_data: Path) -> None:
    pdx = Path(sys.executable).with_name("pdx")
    args = [str(pdx), "stream", "--dataset", str(chain_data / "dataset.zarr"), "--loop", "--host", "127.0.0.1"]
    args += ["--source", f"mcap:{REPO / 'sample_data' / 'demos' / 'demo0.mcap'}", "--port", str(_free_port())]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stderr:  # up to the viewer's address: the replay runs
        lines.append(line)
        if line.startswith("viewer: "):
            break
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    rest, out = proc.stderr.read(), proc.stdout.read()
    assert proc.wait(30) == 0, "".join(lines) + rest
    assert "Traceback" not in rest + out
    summary = rest.strip().splitlines()[-1]
    assert summary.startswith("stopped: ") and "frames/s" in summary, rest
