"""``ncs export RUN.mcap --csv PATH|-``: a recording's plant states as the simulate CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

from ncs.analysis.load import read_run
from ncs.analysis.report import require_whole
from ncs.analysis.table import write_csv
from ncs.commands.common import add_partial_flag
from schemas.errors import EXIT_OK


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        description="Write a recording's plant states as CSV, with exactly the columns of "
        "ncs simulate --csv (loop, t, x0.., u0.., V, status), so that a lockstep bus run "
        "and its in-process reference compare byte for byte.",
    )
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    p.add_argument(
        "--csv",
        required=True,
        metavar="PATH",
        help="CSV file ('-' = stdout), columns as ncs simulate --csv",
    )
    add_partial_flag(p, "exports the states of its intact part")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    run = read_run(args.recording, kinds={"state", "run_start"})
    require_whole(run, partial=args.partial, doing="export")
    write_csv(args.csv, [(lp.index, name, lp.states) for name, lp in run.loops.items()])
    return EXIT_OK
