"""The `pointworld` command: it builds its parser without the heavy packages, and a reader that goes away
(`pointworld ... --json | head`) ends it quietly.

Importing torch takes seconds on a small machine (3.6 s on 2 cores), so `pointworld --help`, a usage error or a
refusal made before any work (`train --processes 0`) answers in well under a second only while every command
module's `register` and its module-level imports stay free of torch, viser, scipy and MuJoCo.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

from tests.conftest import write_random_shards

HEAVY = ("torch", "viser", "scipy", "mujoco", "cv2", "webdataset")


def _modules_after(code: str) -> list[str]:
    probe = f"import json, sys\n{code}\nprint(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_building_the_parser_imports_no_heavy_package():
    assert _modules_after("from pointworld.cli import build_parser\nbuild_parser()") == []


def test_the_probe_sees_a_heavy_import():
    """The check itself: a module that imports torch at the top is seen."""
    assert "torch" in _modules_after("import pointworld.model.sparse_conv")


def test_a_refusal_before_work_needs_no_torch():
    code = ("from pointworld.cli import main\n"
            "assert main(['train', '--processes', '0', '--data', '/nonexistent', '--out', '/tmp/x']) == 2")
    assert _modules_after(code) == []


def test_data_info_and_verify_need_no_torch(tmp_path):
    """Reading a shard folder's manifest and checking its files is plain numpy (pointworld.types imports torch
    only where a packed batch is built): 0.4 s instead of 4 s on 2 cores."""
    write_random_shards(tmp_path / "shards", seed=0, count=3)
    for command in ("info", "verify"):
        code = (f"from pointworld.cli import main\n"
                f"assert main(['data', {command!r}, {str(tmp_path / 'shards')!r}, '--json']) == 0")  # fmt: skip
        assert _modules_after(code) == [], command


def test_a_closed_pipe_ends_the_command_quietly():
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the command writes anything
    try:
        done = subprocess.run([sys.executable, "-m", "pointworld.cli", "model", "info", "--json"], stdout=write,
                              stderr=subprocess.PIPE, text=True, timeout=120)  # fmt: skip
    finally:
        os.close(write)
    assert done.returncode == 128 + signal.SIGPIPE, done.stderr
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr
