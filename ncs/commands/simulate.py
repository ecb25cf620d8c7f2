"""``ncs simulate SCENARIO``: the in-process reference run (no bus), a summary table, the CSV."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from ncs.commands.common import add_run_settings, load_scenario, run_settings
from ncs.progress import progress
from schemas import scenario as sc
from schemas.errors import EXIT_OK

if TYPE_CHECKING:  # CasADi and numpy load when the command runs: `ncs --help` stays fast
    from ncs.inprocess import SimResult


def register(sub) -> None:
    s = sub.add_parser(
        "simulate",
        description="Run a scenario in one process, without the bus: the reference every bus "
        "run in lockstep equals message for message. Prints a table per loop (solves, "
        "infeasible solves, underruns, max |x| after the first block, final V); --csv writes "
        "the states, --out the messages that would have crossed the bus, as MCAP.",
    )
    s.add_argument("scenario", type=Path, help="scenario TOML file")
    add_run_settings(s, clock=False)
    s.add_argument("--csv", metavar="PATH", help="write one row per loop and tick ('-' = stdout)")
    s.add_argument(
        "--out",
        type=Path,
        metavar="RUN.mcap",
        help="record the messages that would have crossed the bus to MCAP",
    )
    s.add_argument("--loops", help="comma-separated loop names to run (default: all)")
    s.add_argument(
        "--solver",
        choices=("sqp", "ipopt"),
        default="sqp",
        help="solver (default sqp: the exact condensed QCQP for linear models with quadratic V, "
        "else sqpmethod with a phase-1 and IPOPT for what SQP fails on; ipopt: IPOPT alone)",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from ncs.analysis.table import write_csv
    from ncs.inprocess import simulate
    from recording.layout import simulation_writer

    scenario = load_scenario(args.scenario, args.loops).subset(sc.parse_loop_list(args.loops))
    scenario = run_settings(scenario, args)
    T = scenario.run.ticks
    writer = None
    emit = None
    if args.out is not None:
        writer, emit = simulation_writer(args.out, scenario)
    bar = progress(T, "simulate", disabled=args.no_progress or args.csv == "-", min_total=200)
    try:
        res = simulate(
            scenario,
            emit=emit,
            solver=args.solver,
            progress=(lambda t: bar.update(1)) if bar else None,
        )
    finally:
        if bar:
            bar.close()
        if writer is not None:
            writer.close()
    if args.csv:
        write_csv(args.csv, [(r.index, name, r.state_columns()) for name, r in res.loops.items()])
    if args.csv != "-":
        text = summary_text(res)
        # -q: the result line alone (what ran, how long, where it was recorded)
        print(text.splitlines()[0] + (f"; recorded {args.out}" if args.out else ""))
        if not getattr(args, "quiet", 0):  # a Namespace made by hand need not have it
            print("\n".join(text.splitlines()[1:]))
    return EXIT_OK


def summary_text(res: SimResult) -> str:
    import numpy as np

    lines = [
        f"{res.scenario.path}: {res.ticks} ticks, {len(res.loops)} loops, "
        f"{res.wall_ns / 1e6:.0f} ms"
    ]
    lines.append(
        f"{'loop':<18} {'alg':>3} {'M':>3} {'solves':>6} {'infeas':>6} {'underrun':>8} "
        f"{'max|x| after 1st block':>24} {'final V':>10}"
    )
    for lp in res.scenario.loops:
        r = res.loops[lp.name]
        xs = np.array([s.x for s in r.states[lp.M :]]) if len(r.states) > lp.M else np.zeros((1, 1))
        mx = np.abs(xs).max(axis=0)
        lines.append(
            f"{lp.name:<18} {lp.algorithm:>3} {lp.M:>3} {r.solves:>6} {r.infeasible:>6} "
            f"{r.underruns:>8} {'[' + ', '.join(f'{v:.3g}' for v in mx) + ']':>24} "
            f"{r.states[-1].v:>10.3g}"
        )
    return "\n".join(lines)
