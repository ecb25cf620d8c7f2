"""The one place that opens Zenoh sessions, and the network flags every process shares.

Default: peer mode, listening on ``tcp/127.0.0.1:0`` (a free port) with
multicast scouting off, so nothing leaves loopback and no router is needed.
A run's processes connect to the launcher's endpoint; gossip scouting over
that link introduces them to each other. ``--connect tcp/HOST:PORT
--zenoh-mode client`` joins a Zenoh router instead.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from bus.credentials import Credentials
from schemas.errors import ConfigError

log = logging.getLogger(__name__)

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class NetConfig:
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = (LOOPBACK_ANY_PORT,)
    mode: str = "peer"
    credentials: str | None = None  # a run's credentials file (bus.credentials)

    def argv(self) -> list[str]:
        """The same settings as command-line flags for a child process."""
        out = ["--zenoh-mode", self.mode]
        for e in self.connect:
            out += ["--connect", e]
        for e in self.listen:
            out += ["--listen", e]
        if self.credentials:
            out += ["--credentials", self.credentials]
        return out


def add_network_flags(p: argparse.ArgumentParser, *, node: bool = True) -> None:
    """The flags every process takes: scenario, run id, loops and Zenoh endpoints."""
    if node:
        p.add_argument("--scenario", required=True, help="scenario TOML file")
        p.add_argument("--run-id", required=True, help="run id: keys live under ncs/<run-id>/")
        p.add_argument(
            "--loops", help="comma-separated loop names this process hosts (default: all)"
        )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on (default {LOOPBACK_ANY_PORT}; repeatable)",
    )
    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        default="peer",
        help="Zenoh session mode (client: through a router given by --connect)",
    )
    if node:
        p.add_argument(
            "--exit-with-parent",
            action="store_true",
            help="stop (as on SIGINT) when the parent process exits; the launcher sets it",
        )
        p.add_argument(
            "--ready-timeout",
            type=float,
            default=60.0,
            metavar="S",
            help="wait this long at most for every node of the run to join (60)",
        )
        p.add_argument(
            "--rt-priority",
            type=int,
            metavar="N",
            help="run this process and its threads under SCHED_FIFO at priority N (what "
            "ncs run --rt-priority passes to the plants, controllers and scheduler)",
        )
    p.add_argument(
        "--zenoh-config",
        metavar="JSON5",
        help="a Zenoh configuration file merged under these flags (TLS, auth, ACL)",
    )
    if node:
        p.add_argument(
            "--credentials",
            metavar="FILE",
            help="the run's credentials (mode 0600; ncs run makes them): log in with them and "
            "admit only sessions that do",
        )


def net_config(args: argparse.Namespace) -> NetConfig:
    listen = tuple(args.listen) or ((LOOPBACK_ANY_PORT,) if args.zenoh_mode == "peer" else ())
    if args.zenoh_mode == "client" and not args.connect:
        raise ConfigError("--zenoh-mode client needs --connect tcp/HOST:PORT of a Zenoh router")
    for e in (*args.connect, *listen):
        check_endpoint(e)
    creds = getattr(args, "credentials", None)
    if creds:
        Credentials.load(creds)  # a bad file is bad input: said before the session opens
    return NetConfig(
        connect=tuple(args.connect), listen=listen, mode=args.zenoh_mode, credentials=creds
    )


def check_endpoint(endpoint: str) -> str:
    proto, sep, rest = endpoint.partition("/")
    if not sep or proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not rest:
        raise ConfigError(f"not a Zenoh endpoint: {endpoint!r} (expected e.g. tcp/127.0.0.1:7447)")
    return endpoint


def zenoh_config(net: NetConfig, *, config_file: str | None = None):
    import zenoh

    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if config_file is None or "shared_memory" not in Path(config_file).read_text("utf-8"):
        # Zenoh's default puts every message over 3 KiB (a big batch) into a 16 MiB
        # shared-memory pool per process, mapped by every local receiver too: RSS grows by
        # 16 MiB per pool touched, and between network namespaces that share /dev/shm the
        # data bypasses the links under test. A config file that names it keeps its choice.
        conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("mode", json.dumps(net.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(net.connect)))
    if net.mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(list(net.listen)))
    if net.credentials:
        auth = Credentials.load(net.credentials).zenoh_auth()
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    # of two peers that learn of each other, only one connects: with user/password login, a
    # second transport between the same two peers is refused (zenoh issue #2577) and the
    # pair could end up with none (seen in 1 of 3 starts of 6 peers)
    conf.insert_json5(
        "scouting/gossip/autoconnect_strategy",
        json.dumps({"peer": {"to_router": "always", "to_peer": "greater-zid"}}),
    )
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    # retry lost connections quickly: a restarting router or a late peer is back in ~100 ms
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 500}))
    return conf


_LOGGING = []


def _init_logging() -> None:
    """Zenoh's own warnings (links closed, leases expired) go to its standard output, which
    a node started by the launcher shares with its log (``RUST_LOG`` overrides the level)."""
    import zenoh

    if not _LOGGING:
        zenoh.init_log_from_env_or("warn")
        _LOGGING.append(True)


# Zenoh's runtimes (rx, tx, acc, net) handed over to one app worker: a message crosses fewer
# threads. Faster back to back in each of six runs of ``bench hop`` (0.69-0.97 of the RTT,
# bench/README.md "hop"); read by Zenoh when a process opens its first session. A
# ZENOH_RUNTIME in the environment wins (``()``: Zenoh's own defaults).
ZENOH_RUNTIME = (
    "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app), "
    "app: (worker_threads: 1))"
)


def open_session(net: NetConfig, *, config_file: str | None = None):
    """Open a Zenoh session; use as a context manager so it is always closed."""
    import zenoh

    _init_logging()
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)
    try:
        return zenoh.open(zenoh_config(net, config_file=config_file))
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open a Zenoh session ({net}): {exc}") from exc
    except BaseException as exc:  # a Rust panic (pyo3's PanicException) is no Exception
        if type(exc).__name__ != "PanicException":
            raise
        raise ConfigError(
            f"cannot open a Zenoh session: Zenoh panicked ({exc}); is ZENOH_RUNTIME="
            f"{os.environ.get('ZENOH_RUNTIME')!r} a valid runtime configuration?"
        ) from None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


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
        conf.insert_json5("listen/endpoints", json.dumps(list(listen) or [DEFAULT_ROUTER_LISTEN]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _has_endpoints(value) -> bool:
    """listen/endpoints is a list, or a per-mode dict {router: [...], peer: [...]}."""
    if isinstance(value, dict):
        value = value.get("router")
    return bool(value)


def open_router(conf):
    """Open a Zenoh session in router mode with ``conf`` (from :func:`router_config`)."""
    import zenoh

    _init_logging()
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot start the router: {exc}") from exc
