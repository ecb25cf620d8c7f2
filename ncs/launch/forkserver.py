"""Starting a run's node processes without paying the imports once per process.

A ``multiprocessing`` forkserver is a fresh interpreter that imports the node modules (and
with them CasADi, NumPy, protobuf and Zenoh) once, before any Zenoh session exists, and
then forks one child per node; each child opens its own session after the fork (Zenoh's
runtime is not fork-safe once a session is open, and none is open in the server). A child
runs exactly what ``python -m <module> <argv>`` runs (the module's ``main(argv)``), in a
process group of its own, with its output in a log file, so a node started by hand on
another host behaves identically.

:class:`NodeProcess` gives such a child the interface the launcher uses for a
``subprocess.Popen`` (``pid``, ``poll``, ``wait``, ``returncode``).
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing
import multiprocessing.connection
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import NoReturn

PRELOAD = [
    "ncs.launch.atfork",  # first: a node's stop signals held from its fork on
    "bus.main",
    "bus.node",
    "plant_node.node",
    "controller_node.node",
    "scheduler.node",
    "recorder.node",
    "recording.writer",
]
_CONTEXT = None
started_early_at: float | None = None  # time.monotonic() of start_early, if it ran


def context():
    """The forkserver context, its server started with the node modules preloaded."""
    global _CONTEXT
    if _CONTEXT is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _CONTEXT = ctx
    return _CONTEXT


def _child(module: str, argv: list[str], log_path: str, env: dict[str, str], title: str) -> None:
    """Runs in the forked child: its own process group, output to the log, the node's main,
    and the command line of a hand start as its title (``ps``, ``pgrep -f`` see the node)."""
    import setproctitle

    setproctitle.setproctitle(title)
    os.setsid()
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115 - the process's own
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    os.environ.update(env)
    sys.argv = [module, *argv]
    main = importlib.import_module(module).main
    sys.exit(main(argv))


def leave_now(code: int) -> NoReturn:
    """Exit with ``code`` without the interpreter's teardown (finalising CasADi, NumPy,
    protobuf and Zenoh takes tens of milliseconds): logging and the standard streams are
    flushed first, and nothing else is closed, so only a process that holds no open file of
    its own may leave this way (the forkserver at its end, ``ncs run``'s launcher)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say to it
            pass
    os._exit(code)


def stop_forkserver() -> None:
    """Stop the forkserver and wait for it (its CPU time then counts among this process's
    children, as the nodes' count among its). Best effort: a private API of multiprocessing."""
    if _CONTEXT is None:
        return
    from multiprocessing import forkserver

    stop = getattr(forkserver._forkserver, "_stop", None)
    if stop is not None:
        try:
            stop()
        except OSError:
            pass


class NodeProcess:
    """A node process from the forkserver, with ``subprocess.Popen``'s interface."""

    def __init__(
        self,
        module: str,
        argv: list[str],
        *,
        log_path: Path,
        env: dict[str, str],
        title: list[str] | None = None,
    ):
        self.args = title or [sys.executable, "-m", module, *argv]
        self._p = context().Process(
            target=_child,
            args=(module, list(argv), str(log_path), env, " ".join(self.args)),
            daemon=False,
        )
        self._p.start()
        self.pid = self._p.pid
        # multiprocessing reads a forkserver child's exit code from a pipe on the first poll
        # that finds it readable: of two threads polling at once, one reads the code and the
        # other the pipe's end, which it takes for a dead forkserver (255). One at a time.
        self._lock = threading.Lock()

    @property
    def returncode(self) -> int | None:
        return self.poll()

    def poll(self) -> int | None:
        with self._lock:
            return self._p.exitcode

    def wait(self, timeout: float | None = None) -> int:
        multiprocessing.connection.wait([self._p.sentinel], timeout)
        code = self.poll()
        if code is None:
            raise subprocess.TimeoutExpired(self.args, timeout or 0)
        return code


def start_early() -> None:
    """Start the server now: it spends ~0.4 s importing CasADi, NumPy and Zenoh, which it
    can do while the calling process is still importing its own modules (``ncs run``
    calls this before it imports the command line); the first node then forks at once.
    Harmless if the command ends up starting no node: the server exits with this process."""
    import time
    from multiprocessing import forkserver

    global started_early_at
    started_early_at = time.monotonic()
    context()
    forkserver.ensure_running()
