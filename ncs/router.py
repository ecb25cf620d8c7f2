"""``ncs router``: a Zenoh router in a Python process, for runs across processes and hosts.

Every process of a run takes ``--connect tcp/HOST:PORT --mode client``; this is what they
connect to. It opens one session with ``mode = "router"`` (the same routing code as the
upstream ``zenohd``, which the ``eclipse/zenoh`` Docker image runs: either is a drop-in for
the other on port 7447), listens on ``tcp/127.0.0.1:7447`` unless told otherwise, keeps
multicast scouting off, and runs until SIGINT or SIGTERM.

Listening on loopback is the safe default. To serve other hosts, pass ``--listen
tcp/<address>:7447`` and a configuration with authentication (``config/zenoh/router-auth.json5``
and, for every process, ``config/zenoh/client-auth.json5``): see ``config/zenoh/README.md``.

On start it prints one line ``ncs router: listening on ... (zid ...)`` on standard output
(flushed), which scripts and tests wait for.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from ncs.net import check_endpoint
from schemas.errors import ConfigError, NcsError

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_router_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on (default {DEFAULT_LISTEN}, or the "
        "configuration file's listen/endpoints; repeatable)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to (a mesh of routers; repeatable)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="JSON5",
        help="a Zenoh configuration file (auth, ACL, TLS) merged under these flags",
    )


def register(sub) -> None:
    p = sub.add_parser(
        "router",
        help="run a Zenoh router (client-mode runs, several hosts)",
        description=__doc__.splitlines()[0],
    )
    add_router_flags(p)
    p.set_defaults(func=cmd_router)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m ncs.router`` (the same flags as ``ncs router``)."""
    p = argparse.ArgumentParser(prog="ncs-router", description=__doc__.splitlines()[0])
    add_router_flags(p)
    return p


def router_config(
    *, listen: Sequence[str] = (), connect: Sequence[str] = (), config_file: str | None = None
):
    """The router's ``zenoh.Config``: the file (if any), then these settings over it."""
    import zenoh

    for e in (*listen, *connect):
        check_endpoint(e)
    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except (zenoh.ZError, OSError) as exc:
        raise ConfigError(f"--zenoh-config {config_file}: {exc}") from exc
    conf.insert_json5("mode", json.dumps("router"))
    # the file's listen endpoints count only if it sets them: Zenoh's own default for a
    # router is tcp/[::]:7447, every interface, which is not ours
    file_listen = conf.get_json("listen/endpoints")
    if (
        listen
        or file_listen == zenoh.Config().get_json("listen/endpoints")
        or not _has_endpoints(json.loads(file_listen or "null"))
    ):
        conf.insert_json5("listen/endpoints", json.dumps(list(listen) or [DEFAULT_LISTEN]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _has_endpoints(value) -> bool:
    """listen/endpoints is a list, or a per-mode dict {router: [...], peer: [...]}."""
    if isinstance(value, dict):
        value = value.get("router")
    return bool(value)


def serve(conf, *, stop: threading.Event, out=sys.stdout) -> int:
    """Open the router session and keep it until ``stop`` is set."""
    import zenoh

    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot start the router: {exc}") from exc
    with session:
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        if isinstance(endpoints, dict):
            endpoints = endpoints.get("router", [])
        print(
            f"ncs router: listening on {', '.join(endpoints)} (zid {session.zid()})",
            file=out,
            flush=True,
        )
        while not stop.wait(0.5):
            pass
        print("ncs router: stopping", file=out, flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("router: signal %d, stopping", signum)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        conf = router_config(
            listen=args.listen, connect=args.connect, config_file=args.zenoh_config
        )
        return serve(conf, stop=stop)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def cmd_router(args: argparse.Namespace) -> int:
    return run(args)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s router: %(message)s")
    try:
        return run(args)
    except NcsError as exc:
        print(f"ncs-router: {exc}", file=sys.stderr)
        return 2


class RouterProcess:
    """``python -m ncs.router`` as a child process, for scripts, benchmarks and tests.

    ``with RouterProcess(["tcp/127.0.0.1:7447"]) as r:`` starts it, waits (``ready_timeout_s``)
    for its "listening" line and stops it on exit (SIGINT, then SIGKILL after
    ``stop_timeout_s``). ``prefix`` goes before the command, e.g. ``["ip", "netns", "exec",
    "ns1"]`` to run it in a network namespace.
    """

    def __init__(
        self,
        listen: Sequence[str] = (DEFAULT_LISTEN,),
        *,
        config_file: str | None = None,
        connect: Sequence[str] = (),
        prefix: Sequence[str] = (),
        cwd: str | os.PathLike[str] | None = None,
        ready_timeout_s: float = 20.0,
        stop_timeout_s: float = 5.0,
    ) -> None:
        self.listen = list(listen)
        self.argv = [*prefix, sys.executable, "-m", "ncs.router"]
        for e in self.listen:
            self.argv += ["--listen", e]
        for e in connect:
            self.argv += ["--connect", e]
        if config_file:
            self.argv += ["--zenoh-config", str(config_file)]
        self.cwd = cwd
        self.ready_timeout_s, self.stop_timeout_s = ready_timeout_s, stop_timeout_s
        self.proc: subprocess.Popen | None = None
        self.banner = ""
        self.output: list[str] = []  # its output lines, as they come

    @property
    def endpoint(self) -> str:
        return self.listen[0]

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc else -1

    def start(self) -> RouterProcess:
        from ncs.net import check_endpoint

        for e in self.listen:
            check_endpoint(e)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=self.cwd,
            env=env,
            text=True,
            start_new_session=True,
        )
        lines = self.output = []
        ready = threading.Event()

        def read() -> None:
            assert self.proc is not None and self.proc.stdout is not None
            for line in self.proc.stdout:
                lines.append(line.rstrip())
                if line.startswith("ncs router: listening"):
                    self.banner = line.strip()
                    ready.set()
            ready.set()

        self._reader = threading.Thread(target=read, daemon=True, name="router-output")
        self._reader.start()
        if not ready.wait(self.ready_timeout_s) or not self.banner:
            self.stop()
            tail = "\n".join(lines[-10:])
            raise RuntimeError(
                f"router {' '.join(self.argv)} did not start within "
                f"{self.ready_timeout_s:.0f} s:\n{tail}"
            )
        return self

    def stop(self) -> int | None:
        """SIGINT, wait, SIGKILL; the exit code (None if it was never started)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
            deadline = time.monotonic() + self.stop_timeout_s
            while self.proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            if self.proc.poll() is None:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        code = self.proc.wait(timeout=5)
        self._reader.join(timeout=5)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return code

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
