"""PNG snapshots of a view: headless Chromium loads the page and screenshots it.

WebGL runs on SwiftShader (a CPU rasteriser), so this works on machines without a GPU or display.
The browser is driven over the DevTools protocol (a websocket; the `websockets` package comes with
viser): open the page, wait in real time until it shows a WebGL canvas (and, for a live view, its GUI
panel), let it render for `settle` seconds, then capture. Chromium's simpler `--screenshot` flag runs the
page in virtual time, which races ahead of the websocket that streams the scene in: on a busy machine it
captured half-loaded pages.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
READY_JS = ("(() => { const c = document.querySelector('canvas');"
            " return !!c && document.readyState === 'complete'"
            " && (location.protocol === 'file:' || document.querySelectorAll('input, button').length > 0); })()")
"""True once the page shows a WebGL canvas and, for a live view (not a file:// export), its GUI controls."""


def find_browser() -> str | None:
    """Path of a Chromium-family browser on PATH ($POINTWORLD_BROWSER first), or None."""
    override = os.environ.get("POINTWORLD_BROWSER")
    if override:
        return shutil.which(override) or (override if Path(override).is_file() else None)
    for name in BROWSER_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def browser_command(browser: str, port: int, profile: str, size: tuple[int, int]) -> list[str]:
    """Headless Chromium with software WebGL and a DevTools endpoint on 127.0.0.1:port."""
    width, height = size
    return [
        browser, "--headless", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--no-first-run",
        "--hide-scrollbars", "--mute-audio", f"--user-data-dir={profile}", f"--window-size={width},{height}",
        "--remote-debugging-address=127.0.0.1", f"--remote-debugging-port={port}", "about:blank",
    ]  # fmt: skip


class _DevTools:
    """A minimal DevTools-protocol client: `call(method, **params)` waits for that call's reply."""

    def __init__(self, ws) -> None:
        self.ws, self.next_id, self.session = ws, 0, None

    def call(self, method: str, timeout: float = 60.0, **params):
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params}
        if self.session is not None:
            message["sessionId"] = self.session
        self.ws.send(json.dumps(message))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") == self.next_id:  # anything else is an event we did not ask for
                if "error" in reply:
                    raise RuntimeError(f"screenshot: {method} failed: {reply['error'].get('message')}")
                return reply.get("result", {})


def _endpoint(port: int, proc: subprocess.Popen, timeout: float) -> str:
    """The browser's DevTools websocket URL, once it answers on `port`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"screenshot: the browser exited at start (code {proc.returncode})")
        with contextlib.suppress(OSError, ValueError):
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/version", timeout=2) as r:
                return json.loads(r.read())["webSocketDebuggerUrl"]
        time.sleep(0.1)
    raise RuntimeError(f"screenshot: the browser's DevTools endpoint did not come up within {timeout:.0f} s")


def capture(browser: str, url: str, size: tuple[int, int], settle: float, timeout: float) -> bytes:
    """PNG bytes of `url` in a fresh headless browser (see the module docstring)."""
    from websockets.sync.client import connect

    port = _free_port()
    # The browser's helper processes may still write its profile while they exit: clean up leniently.
    with tempfile.TemporaryDirectory(prefix="pointworld-browser-", ignore_cleanup_errors=True) as profile:
        proc = subprocess.Popen(browser_command(browser, port, profile, size), stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)  # its own process group, ended as a whole below
        try:
            deadline = time.monotonic() + timeout
            with connect(_endpoint(port, proc, timeout), max_size=None, open_timeout=timeout) as ws:
                cdp = _DevTools(ws)
                target = cdp.call("Target.createTarget", url="about:blank")["targetId"]
                cdp.session = cdp.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
                width, height = size
                cdp.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                         mobile=False)  # fmt: skip
                cdp.call("Page.navigate", url=url)
                while True:
                    ready = cdp.call("Runtime.evaluate", expression=READY_JS, returnByValue=True)
                    if ready.get("result", {}).get("value") is True:
                        break
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"screenshot: {url} showed no WebGL view within {timeout:.0f} s")
                    time.sleep(0.2)
                time.sleep(settle)  # real time: the scene streams in and SwiftShader draws a few frames
                data = base64.b64decode(cdp.call("Page.captureScreenshot", format="png")["data"])
        finally:
            _end_group(proc)
    if not data.startswith(PNG_SIGNATURE):
        raise RuntimeError("screenshot: the browser returned no PNG")
    return data


def _end_group(proc: subprocess.Popen) -> None:
    """Stop the browser and every helper process it started (its session's process group)."""
    for sig, wait in ((signal.SIGTERM, 10), (signal.SIGKILL, 10)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def screenshot(
    url: str,
    out: str | os.PathLike,
    size: tuple[int, int] = (1280, 800),
    settle: float = 8.0,
    timeout: float = 120.0,
    check: Callable[[Path], bool] | None = None,
    attempts: int = 3,
) -> Path:
    """Write a PNG of the page at `url` (http://... of a running view, or file://... of an export) to `out`.

    settle: seconds of real time the page renders after it is ready (viser fades a freshly loaded scene in;
    SwiftShader on a busy 2-core machine needs several seconds for it); check: a test of the written PNG
    (e.g. "the robot's colour is there"): a failed check shoots again (up to `attempts` shots, the settle
    time doubling each time) and the last shot is kept either way.
    The file appears atomically (written beside it under a temporary name, then renamed).
    Raises FileNotFoundError when no browser is installed, RuntimeError when the browser fails.
    """
    browser = find_browser()
    if browser is None:
        raise FileNotFoundError(
            "--screenshot: needs Chromium (Debian: apt-get install chromium; or set POINTWORLD_BROWSER)"
        )
    width, height = size
    if width < 16 or height < 16:
        raise ValueError(f"size: expected at least 16x16 pixels, got {width}x{height}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for attempt in range(max(1, attempts)):
        data = capture(browser, url, size, settle * 2**attempt, timeout)
        _write_png(out, data)
        if check is None or check(out):
            break
    return out


def _write_png(out: Path, data: bytes) -> None:
    """Atomic write, readable by others: a picture to share, not a secret."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".png", dir=out.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        tmp.chmod(0o644)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
