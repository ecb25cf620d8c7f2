"""The ``ncs`` command line: one ``main(argv) -> int``, one sub-command per job.

Exit codes (``schemas.errors``): 0 success, 1 a run failed, 2 bad input (scenario, flags,
files), 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from ncs.commands import (
    certify,
    export,
    inspect,
    plot,
    router,
    run,
    simulate,
    sweep,
    view,
)
from schemas.errors import NcsError, exit_code

log = logging.getLogger("ncs")

COMMANDS = (simulate, certify, run, export, sweep, router, inspect, view, plot)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ncs",
        description="Networked-control co-simulator: fs-CLF MPC loops sharing one scheduled "
        "channel over Zenoh, recorded to MCAP.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return args.func(args)
    except (NcsError, KeyboardInterrupt) as exc:
        what = "interrupted" if isinstance(exc, KeyboardInterrupt) else str(exc)
        print(f"ncs {args.command}: {what}", file=sys.stderr)
        return exit_code(exc)
    except BrokenPipeError:  # output piped into head & co.: stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    sys.exit(main())
