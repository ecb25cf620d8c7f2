"""Starting a Rerun viewer for ``ncs view`` and ``ncs run --rerun``: on this machine's display,
listening on loopback only, or a clear error when there is no display.

``rerun.spawn`` would start the viewer listening on every interface (0.0.0.0:9876) and,
with no display, wait forever for a window that never opens. :func:`spawn_viewer` checks for
a display first, starts ``rerun --bind 127.0.0.1`` on a free port itself, and waits (at most
:data:`START_S`) until the viewer accepts connections or exits, saying why.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

from schemas.errors import ConfigError

START_S = 10.0
ALTERNATIVES = (
    "write a file and open it elsewhere (ncs view RUN.mcap --save RUN.rrd; rerun RUN.rrd), "
    "send to a viewer that runs somewhere with a screen (--connect "
    "rerun+http://HOST:PORT/proxy), or serve Rerun's web viewer (rerun --serve-web "
    "--bind 127.0.0.1, then --connect its proxy URL)"
)


def viewer_executable() -> str | None:
    """The ``rerun`` viewer on PATH, else the one installed beside this Python (a venv that
    is not activated), else None."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else None


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def no_display_error() -> ConfigError:
    return ConfigError(
        "there is no display (neither DISPLAY nor WAYLAND_DISPLAY is set) to show a viewer "
        f"on; instead {ALTERNATIVES}"
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn_viewer() -> str:
    """Start a viewer on this display, listening on 127.0.0.1; its gRPC proxy URL."""
    if not has_display():
        raise no_display_error()
    exe = viewer_executable()
    if exe is None:
        raise ConfigError("no rerun viewer found (pip install rerun-sdk)")
    port = _free_port()
    proc = subprocess.Popen(
        [exe, "--bind", "127.0.0.1", "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,  # it outlives this command, as a viewer should
    )
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = (proc.stderr.read() or b"").decode(errors="replace").strip()[-800:]
            raise ConfigError(f"the viewer exited at once ({proc.returncode}): {err}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return f"rerun+http://127.0.0.1:{port}/proxy"
        except OSError:
            time.sleep(0.05)
    proc.kill()
    raise ConfigError(f"the viewer did not start within {START_S:g} s; {ALTERNATIVES}")
