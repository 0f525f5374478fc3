"""The browser viewer of ``pdx stream``, served by viser: the hand points coloured by proximity with the seed's
rule c = c_base + eta (c_hot - c_base) (grey while the object is not tracked: the proximity is unknown then),
the object meshes at their poses, per-region proximity bars, the phase label, each object's pose age and the
stream's state. Any number of browsers may watch; updates go out at most ``rate_hz`` times a second from a
thread of their own, so a slow viewer never holds up the stream."""

from __future__ import annotations

import errno
import html
import logging
import socket
import threading
import time

import numpy as np

from pipelines.errors import PdxError
from pipelines.geometry.mesh import Mesh
from pipelines.geometry.transforms import matrix_to_quat
from pipelines.stream.live import Counters, LiveFrame
from pipelines.viz.pictures import C_OBJECT, proximity_colours

C_UNKNOWN = np.array([0.72, 0.72, 0.72])  # hand colour while a contact object is not tracked
VIEW_OFFSET_M = np.array([0.2, -0.2, 0.14])  # the camera, from the centre of the hand and objects in the first frame
NO_DATA_S = 1.0  # a source silent this long shows "no data for N s"
STATE_EVERY_S = 0.25  # the state text (source, counters, pose age) is refreshed this often


def check_port_free(host: str, port: int) -> None:
    """A PdxError naming the port when something already listens on it (viser would move on silently)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            why = "in use (another pdx stream?)" if exc.errno == errno.EADDRINUSE else exc.strerror
            raise PdxError(f"--port {port}: {why}; pick another with --port") from None


class Viewer:
    """A viser server showing the latest frame; :meth:`show` hands a frame over, :meth:`status` the stream's
    state line."""

    def __init__(
        self,
        host: str,
        port: int,
        objects: list[str],
        meshes: list[Mesh],
        regions: list[str],
        source: str,
        rate_hz: float = 30.0,
    ) -> None:
        import viser

        logging.getLogger("websockets").setLevel(logging.CRITICAL)  # a browser's dropped preconnect is no error
        check_port_free(host, port)
        self.server = viser.ViserServer(host=host, port=port, label="pdx stream", verbose=False)
        if self.server.get_port() != port:
            self.server.stop()
            raise PdxError(f"--port {port}: in use; pick another with --port")
        self.port, self.objects, self.regions, self.source = port, objects, regions, source
        self.rate_hz = rate_hz
        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_grid("/ground", width=1.0, height=1.0, cell_size=0.05, position=(0.0, 0.0, 0.0))
        self.cloud = scene.add_point_cloud(
            "/hand",
            np.zeros((1, 3), np.float32),
            C_UNKNOWN,
            point_size=0.004,
            point_shape="circle",
            precision="float16",  # 0.25 mm at 0.5 m from the base: plenty for the eye, half the bytes
        )
        colour = tuple(int(c * 255) for c in C_OBJECT)
        self.meshes = [
            scene.add_mesh_simple(f"/objects/{n}", m.vertices.astype(np.float32), m.faces, color=colour, visible=False)
            for n, m in zip(objects, meshes, strict=True)
        ]
        gui = self.server.gui
        gui.add_markdown("**pdx stream**: the hand points coloured by proximity (blue far, red in contact).")
        self.state_box = gui.add_html("")
        self.prox_box = gui.add_html("")
        self._sent: dict[str, object] = {}  # what each property was last set to
        self._latest: LiveFrame | None = None
        self._shown_seq = -1
        self._status = "waiting for the first message"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._view: tuple[np.ndarray, np.ndarray] | None = None  # camera position and look-at, from the first frame
        self.server.on_client_connect(self._aim)
        self.updates = 0  # frames drawn
        self._thread = threading.Thread(target=self._run, name="pdx-viewer", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://localhost:{self.port}"

    def show(self, frame: LiveFrame) -> None:
        with self._lock:
            self._latest = frame

    def status(self, text: str) -> None:
        with self._lock:
            self._status = text

    def clients(self) -> int:
        return len(self.server.get_clients())

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_at = last_state = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                frame, status = self._latest, self._status
            if frame is not None and frame.seq != self._shown_seq:
                self._draw(frame)
                self._shown_seq = frame.seq
                self.updates += 1
            if time.perf_counter() - last_state >= STATE_EVERY_S:
                self._send("state", self.state_box, "content", self._state_html(frame, status))
                last_state = time.perf_counter()
            next_at += period
            time.sleep(max(0.0, next_at - time.perf_counter()))

    def _send(self, key: str, handle, attr: str, value) -> None:
        """Set a property unless it already holds ``value``: what did not change is not sent again (a held
        pose, the same text), which spares this process and every browser the work."""
        old = self._sent.get(key)
        if old is not None and np.array_equal(old, value):
            return
        setattr(handle, attr, value)
        self._sent[key] = value

    def _draw(self, frame: LiveFrame) -> None:
        known = frame.prox is not None
        colours = proximity_colours(frame.eta) if known else np.broadcast_to(C_UNKNOWN, frame.hand.shape)
        with self.server.atomic():
            self._send("points", self.cloud, "points", frame.hand)
            self._send("colours", self.cloud, "colors", (np.asarray(colours) * 255).astype(np.uint8))
            for k, (handle, T, ok) in enumerate(zip(self.meshes, frame.poses, frame.tracked, strict=True)):
                if ok:
                    q = matrix_to_quat(T[None, :3, :3])[0]  # x, y, z, w
                    self._send(f"position{k}", handle, "position", T[:3, 3])
                    self._send(f"wxyz{k}", handle, "wxyz", np.array([q[3], q[0], q[1], q[2]]))
                self._send(f"visible{k}", handle, "visible", bool(ok))
            self._send("prox", self.prox_box, "content", self._prox_html(frame))
        if self._view is None:  # look at the hand and the objects from the front-left, a little above
            centres = [frame.hand.mean(axis=0).astype(np.float64)] + [T[:3, 3] for T in frame.poses[frame.tracked]]
            centre = np.mean(centres, axis=0)
            self._view = (centre + VIEW_OFFSET_M, centre)
            for client in self.server.get_clients().values():
                self._aim(client)

    def _aim(self, client) -> None:
        if self._view is not None:
            client.camera.position, client.camera.look_at = self._view  # in this order (position moves look_at)

    def _prox_html(self, frame: LiveFrame) -> str:
        if frame.prox is None:
            return "<p><b>phase:</b> unknown (object not tracked)</p>"
        phase = "contact" if frame.phase else "approach"
        rows = "".join(
            f"<div style='display:flex;align-items:center;font-size:12px'>"
            f"<span style='width:40%'>{html.escape(n)}</span>"
            f"<span style='flex:1;background:#ddd;height:10px'>"
            f"<span style='display:block;height:10px;width:{100 * g:.0f}%;background:rgb({_rgb(g)})'></span></span>"
            f"<span style='width:14%;text-align:right'>{g:.2f}</span></div>"
            for n, g in zip(self.regions, frame.prox, strict=True)
        )
        return f"<p><b>phase:</b> {phase}</p><p><b>region proximity</b></p>{rows}"

    def _state_html(self, frame: LiveFrame | None, status: str) -> str:
        lines = [f"<b>source:</b> {html.escape(self.source)}", f"<b>state:</b> {html.escape(status)}"]
        if frame is not None:
            for n, ok, age in zip(self.objects, frame.tracked, frame.pose_age, strict=True):
                age_text = f"{age * 1000:.0f} ms" if np.isfinite(age) else "no pose yet"
                mark = "tracked" if ok else "<span style='color:#c00'><b>object not tracked</b></span>"
                lines.append(f"<b>{html.escape(n)}:</b> {mark}, pose age {age_text}")
        return "<p style='font-size:12px'>" + "<br>".join(lines) + "</p>"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()


def _rgb(eta: float) -> str:
    r, g, b = (proximity_colours(np.array([eta]))[0] * 255).astype(int)
    return f"{r},{g},{b}"


def counters_text(counters: Counters) -> str:
    """The counters that are not zero, for the state line."""
    c = counters.as_dict()
    parts = [f"{v} {k.replace('_', ' ')}" for k, v in c.items() if k != "frames" and v]
    return ", ".join(parts) if parts else "no bad messages"
