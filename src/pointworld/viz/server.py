"""Starting and stopping the viser server every view runs on.

Servers bind 127.0.0.1 unless told otherwise: a view shows a user's data, and a wider bind would
publish it to the network. `serve_until_interrupted` never reads the terminal; it sleeps until
Ctrl-C (or a stop event, for tests) and then stops the server, so the command exits cleanly.
"""

from __future__ import annotations

import ipaddress
import sys
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where a server starts: the CLI builds its parser from this module's defaults
    import viser

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080


def is_loopback(host: str) -> bool:
    """True for 'localhost' and loopback addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def start_server(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, label: str | None = None) -> viser.ViserServer:
    """A running viser server on host:port (port 0 = any free port; `server.get_port()` tells which).

    A host that is not loopback gets a warning on stderr: anyone who can reach it sees the view.
    The scene uses +z up, as the simulator and the robot frames do.
    """
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"--port: expected 0..65535 (0 = any free port), got {port!r}")
    if not host:
        raise ValueError("--host: expected an address such as 127.0.0.1")
    if not is_loopback(host):
        print(f"pointworld view: WARNING: serving on {host}, not 127.0.0.1: anyone who can reach this machine "
              "can see (and drive) this view", file=sys.stderr, flush=True)  # fmt: skip
    import viser

    try:
        server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    except OSError as exc:
        raise ValueError(f"--host/--port: cannot listen on {host}:{port} ({exc})") from None
    server.scene.set_up_direction("+z")
    return server


def url_of(server: viser.ViserServer, host: str | None = None) -> str:
    """http://HOST:PORT of a running server (for a wildcard bind, the loopback address)."""
    host = host or server.get_host()
    if host in ("0.0.0.0", "::", ""):
        host = DEFAULT_HOST
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{server.get_port()}"


def serve_until_interrupted(server: viser.ViserServer, stop: threading.Event | None = None) -> None:
    """Keep the process alive until Ctrl-C (KeyboardInterrupt) or `stop` is set, then stop the server."""
    stop = stop or threading.Event()
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        print("pointworld view: stopping", file=sys.stderr, flush=True)
    finally:
        server.stop()


def wait_for_client(server: viser.ViserServer, timeout: float = 30.0) -> viser.ClientHandle:
    """The first connected client, waiting up to `timeout` seconds; TimeoutError when none connects."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        clients = server.get_clients()
        if clients:
            return next(iter(clients.values()))
        time.sleep(0.05)
    raise TimeoutError(f"no browser connected to the viewer within {timeout:.0f} s")
