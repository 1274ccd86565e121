"""Fixtures of the viewer tests: one small simulated shard folder, servers on free ports, a browser."""

from __future__ import annotations

import numpy as np
import pytest

from pointworld.viz.browser import find_browser


@pytest.fixture(scope="session")
def sim_shards(tmp_path_factory):
    """A shard folder with two simulated clips (a rigid drag and a deformable interaction), ~4 s to build."""
    from pointworld.data.shards import ShardWriter
    from pointworld.sim.clip import make_clip

    out = tmp_path_factory.mktemp("viz_shards")
    with ShardWriter(out, max_clips_per_shard=4) as writer:
        for index, category in ((0, "rigid"), (2, "deformable")):
            writer.write(make_clip(7, index, category).clip)
    return out


@pytest.fixture
def server():
    """A viser server on 127.0.0.1 and a free port, stopped after the test."""
    from pointworld.viz.server import start_server

    s = start_server("127.0.0.1", 0)
    yield s
    s.stop()


@pytest.fixture(scope="session")
def browser():
    """Chromium's path; the test skips (naming the fix) only where none is installed."""
    path = find_browser()
    if path is None:
        pytest.skip("no Chromium: run `make browser` (apt-get install chromium) to run the browser tests")
    return path


def load_png(path) -> np.ndarray:
    """(H, W, 3) uint8 pixels of a PNG."""
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def count_near(pixels: np.ndarray, color: tuple[int, int, int], tol: int = 40) -> int:
    """Pixels within `tol` of `color` in every channel."""
    return int((np.abs(pixels.astype(np.int32) - np.array(color)) <= tol).all(axis=-1).sum())
