"""``ncs router``: a Zenoh router on ``tcp/127.0.0.1:7447`` (see :mod:`bus.routerd`)."""

from __future__ import annotations

import argparse

from bus.routerd import add_router_flags, run


def register(sub) -> None:
    p = sub.add_parser(
        "router",
        description="Run a Zenoh router (client-mode runs, several hosts).",
    )
    add_router_flags(p)
    p.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    return run(args)
