"""``ncs inspect RUN.mcap``: a recording's header, topics and per-loop figures (``--json``)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ncs.analysis.report import inspect_recording, json_safe
from ncs.analysis.text import format_text
from ncs.commands.argtypes import tick_window
from schemas.errors import EXIT_FAILED, EXIT_OK, ConfigError
from schemas.names import did_you_mean

# --------------------------------------------------------------------------- command line


def register(sub: Any) -> None:
    p = sub.add_parser(
        "inspect",
        description="Summarise a recording. Exit 1 if its recorder found it incomplete "
        "(a node's messages or final status missing: the report says which).",
    )
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (format ncs-inspect/2, every key in ncs/analysis/schema.py)",
    )
    p.add_argument(
        "--topics",
        action="store_true",
        help="list every topic too (count, rate, schema, encoding), as ros2 bag info does",
    )
    p.add_argument(
        "--loop",
        metavar="NAME",
        help="every figure of one loop (with --json: only that loop under loops)",
    )
    p.add_argument(
        "--window",
        type=tick_window,
        metavar="A:B",
        help="ticks A <= t < B for max |x_i| (default: t >= M, after the first "
        "block); A: or :B leave an end open",
    )
    p.set_defaults(func=cmd_inspect)


def cmd_inspect(args: argparse.Namespace, *, out: Callable[[str], Any] | None = None) -> int:
    report = inspect_recording(args.recording, window=args.window)
    if args.loop is not None:
        names = list(report["loops"])
        if args.loop not in names:
            raise ConfigError(
                f"{args.recording}: no loop named {args.loop!r}{did_you_mean(args.loop, names)} "
                f"(loops: {', '.join(names) or 'none'})"
            )
        if args.json:
            report["loops"] = {args.loop: report["loops"][args.loop]}
    write = out or (lambda s: print(s, file=sys.stdout))
    write(
        json.dumps(json_safe(report), indent=2, allow_nan=False)
        if args.json
        else format_text(report, topics=args.topics, loop=args.loop)
    )
    # a recording its recorder found incomplete, or a file cut short, is no basis for
    # numbers: say so by the exit code as well
    bad = report["recording"]["complete"] is False or report["file"]["truncated"]
    return EXIT_FAILED if bad else EXIT_OK
