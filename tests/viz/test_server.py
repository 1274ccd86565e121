"""Serving: 127.0.0.1 by default, a warning for wider binds, a clean exit on Ctrl-C, clear input errors."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request

import pytest

from pointworld.viz.server import is_loopback, start_server


def test_default_bind_is_loopback_and_other_hosts_warn(capsys):
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
    server = start_server(port=0)
    try:
        assert server.get_host() == "127.0.0.1"
        page = urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}", timeout=10).read()
        assert b"<html" in page.lower()  # the web client is served from the wheel, offline
    finally:
        server.stop()
    assert "WARNING" not in capsys.readouterr().err
    server = start_server("0.0.0.0", 0)
    server.stop()
    assert "WARNING: serving on 0.0.0.0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--port"):
        start_server(port=70000)


def test_ctrl_c_stops_the_server_cleanly(sim_shards):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # A suite started as a background job (`make test &` in a script) inherits SIGINT ignored, and Python then
    # installs no KeyboardInterrupt handler, so the server would never see the Ctrl-C: give the child the default.
    proc = subprocess.Popen([sys.executable, "-m", "pointworld.cli", "view", "data", str(sim_shards), "--port", "0",
                             "--max-points", "500"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        url = None
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if "open http://" in line:
                url = line.split("open ", 1)[1].split()[0]
        assert url is not None, proc.stderr.read()
        assert url.startswith("http://127.0.0.1:")
        assert b"<html" in urllib.request.urlopen(url, timeout=10).read().lower()
        proc.send_signal(signal.SIGINT)
        # communicate, not wait: it drains stdout and stderr while waiting, so a server that logs more than a pipe
        # holds cannot block on a write and never exit (wait + read afterwards deadlocks then)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-3000:]
        assert "stopping" in err
    finally:
        if proc.poll() is None:
            proc.kill()


def test_corrupt_and_missing_inputs_give_clear_errors(sim_shards, tmp_path, capsys):
    from pointworld.cli import main

    assert main(["view", "data", str(tmp_path / "nowhere"), "--port", "0"]) == 2
    assert "no such folder" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    assert main(["view", "data", str(broken), "--port", "0"]) == 1
    assert "corrupt file" in capsys.readouterr().err
    damaged = tmp_path / "damaged"
    shutil.copytree(sim_shards, damaged)
    tar = next(damaged.glob("*.tar"))
    tar.write_bytes(tar.read_bytes()[:5000])  # a truncated shard
    assert main(["view", "data", str(damaged), "--port", "0"]) in (1, 2)
    assert tar.name in capsys.readouterr().err
    assert main(["view", "data", str(sim_shards), "--clip", "nope", "--port", "0"]) == 2
    assert "--clip" in capsys.readouterr().err
    out = tmp_path / "a.html"
    assert main(["view", "data", str(sim_shards), "--step", "99", "--port", "0", "--export", str(out)]) == 2
    assert "--step" in capsys.readouterr().err and not out.exists()
