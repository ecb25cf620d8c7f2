"""``ncs credentials [DIR]``: new logins for a router of config/zenoh/router-auth.json5."""

from __future__ import annotations

import argparse
from pathlib import Path

from bus.credentials import write_router_logins
from schemas.errors import EXIT_OK

DEFAULT_DIR = Path("config/zenoh/secrets")


def register(sub) -> None:
    p = sub.add_parser(
        "credentials",
        description="Make new user/password logins for a router started with "
        "config/zenoh/router-auth.json5: the router's dictionary and each client's Zenoh "
        "configuration, 0600 in a 0700 directory (git-ignored by default). Nothing is shipped "
        "with passwords in it: run this once per deployment, then copy client-auth.json5 to "
        "the hosts of the run.",
    )
    p.add_argument(
        "dir", nargs="?", type=Path, default=DEFAULT_DIR,
        help=f"where to write them (default {DEFAULT_DIR}, where router-auth.json5 looks)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace logins that are there")
    p.set_defaults(func=cmd_credentials)


def cmd_credentials(args: argparse.Namespace) -> int:
    files = write_router_logins(args.dir, force=args.force)
    for name, path in files.items():
        print(f"wrote {path}" + ("  (the router's dictionary)" if name.endswith(".txt") else ""))
    return EXIT_OK
