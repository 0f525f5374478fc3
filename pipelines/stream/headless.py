"""A real headless Chromium watching the viewer, driven over the DevTools protocol: for the viewer's test, the
latency benchmark (viewer connected) and the README's screenshot. Needs Debian's ``chromium`` (installed by
``scripts/setup.sh --dev``); WebGL runs on SwiftShader, so no GPU or screen is needed."""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    """The path of a Chromium on PATH, or None."""
    return next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)


class HeadlessBrowser:
    """One Chromium page open at ``url`` (closed with :meth:`close` or as a context manager)."""

    def __init__(self, url: str, width: int = 1280, height: int = 800, timeout_s: float = 30.0) -> None:
        from websockets.sync.client import connect

        exe = find_chromium()
        if exe is None:
            raise RuntimeError("no Chromium on PATH (Debian: apt-get install chromium)")
        self._profile = Path(tempfile.mkdtemp(prefix="pdx-chromium-"))
        self._proc = subprocess.Popen(
            [
                exe,
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu-sandbox",
                "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader",
                "--no-first-run",
                "--remote-debugging-port=0",
                "--remote-allow-origins=*",
                f"--user-data-dir={self._profile}",
                f"--window-size={width},{height}",
                url,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        port_file = self._profile / "DevToolsActivePort"
        deadline = time.monotonic() + timeout_s
        while not (port_file.exists() and port_file.read_text().strip()):
            if time.monotonic() > deadline or self._proc.poll() is not None:
                self.close()
                raise RuntimeError("Chromium did not start its DevTools endpoint")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        page = None
        while page is None:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json") as r:
                page = next((t for t in json.load(r) if t.get("type") == "page"), None)
            if page is None:
                time.sleep(0.1)
        self._ws = connect(page["webSocketDebuggerUrl"], max_size=None)
        self._id = 0

    def _call(self, method: str, **params: object) -> dict:
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            reply = json.loads(self._ws.recv())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str) -> object:
        """The value of a JavaScript expression in the page (a promise is awaited)."""
        reply = self._call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return reply.get("result", {}).get("value")

    def paint_rate(self, seconds: float = 2.0) -> float:
        """Frames the page paints per second (animation-frame callbacks counted for ``seconds``)."""
        return float(
            self.evaluate(
                "new Promise(done => { let n = 0; const t0 = performance.now();"
                " const tick = () => { n += 1; const dt = performance.now() - t0;"
                f" if (dt < {seconds * 1000:.0f}) requestAnimationFrame(tick); else done(n / (dt / 1000)); }};"
                " requestAnimationFrame(tick); })"
            )
        )

    def screenshot(self, path: Path) -> Path:
        """The page as a PNG at ``path``."""
        data = self._call("Page.captureScreenshot", format="png")["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        if getattr(self, "_ws", None) is not None:
            self._ws.close()
        self._proc.terminate()
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> HeadlessBrowser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
