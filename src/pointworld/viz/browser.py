"""PNG snapshots of a view: headless Chromium loads the page and screenshots it.

WebGL runs on SwiftShader (a CPU rasteriser), so this works on machines without a GPU or display.
`--virtual-time-budget` lets the page run its scripts (websocket replay, first frames) in virtual
time before the shot; a 20k-point cloud renders well within the default budget.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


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


def browser_command(browser: str, url: str, out: Path, profile: str, size: tuple[int, int],
                    budget_ms: int) -> list[str]:  # fmt: skip
    """The headless Chromium command line that writes a screenshot of `url` to `out`."""
    width, height = size
    return [
        browser, "--headless", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-gpu", "--disable-background-networking", "--disable-component-update", "--no-first-run",
        "--hide-scrollbars", "--mute-audio", f"--user-data-dir={profile}", f"--window-size={width},{height}",
        f"--virtual-time-budget={budget_ms}", f"--screenshot={out}", url,
    ]  # fmt: skip


def screenshot(
    url: str,
    out: str | os.PathLike,
    size: tuple[int, int] = (1280, 800),
    budget_ms: int = 15000,
    timeout: float = 120.0,
    check: Callable[[Path], bool] | None = None,
    attempts: int = 3,
) -> Path:
    """Write a PNG of the page at `url` (http://... of a running view, or file://... of an export) to `out`.

    check: a test of the written PNG (e.g. "the robot's colour is there"); on a busy machine the shot
    can come before the scene has streamed in, so a failed check retries (up to `attempts` shots, the
    page's time budget doubling each time) and the last shot is kept either way.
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
        _shoot(browser, url, out, size, budget_ms * 2**attempt, timeout)
        if check is None or check(out):
            break
    return out


def _shoot(browser: str, url: str, out: Path, size: tuple[int, int], budget_ms: int, timeout: float) -> None:
    """One headless Chromium screenshot of `url` into `out`, atomically."""
    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".png", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with tempfile.TemporaryDirectory(prefix="pointworld-browser-") as profile:
            cmd = browser_command(browser, url, tmp, profile, size, budget_ms)
            try:
                result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                        stdin=subprocess.DEVNULL)  # fmt: skip
            except subprocess.TimeoutExpired:
                raise RuntimeError(f"screenshot: {browser} did not finish within {timeout:.0f} s") from None
        data = tmp.read_bytes() if tmp.is_file() else b""
        if result.returncode != 0 or not data.startswith(PNG_SIGNATURE):
            tail = (result.stderr or "").strip().splitlines()[-3:]
            raise RuntimeError(f"screenshot: {browser} exited {result.returncode} without a PNG: {' | '.join(tail)}")
        tmp.chmod(0o644)  # a picture to share, not a secret (mkstemp makes it owner-only)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
