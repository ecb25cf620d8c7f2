"""The ``ncs`` command line: one ``main(argv) -> int``, one sub-command per job.

Exit codes: 0 success, 1 a run failed, 2 bad input (scenario, flags, files).
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from ncs.argtypes import positive_int
from schemas import scenario as sc
from schemas.errors import ConfigError, NcsError, ProtocolError

log = logging.getLogger("ncs")

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

# Sub-commands that live in their own module: each has ``register(subparsers)`` which adds
# its parser with ``set_defaults(func=...)``; ``func(args) -> int``.
COMMAND_MODULES: tuple[str, ...] = (
    "ncs.launcher",
    "ncs.export",
    "ncs.sweep",
    "ncs.router",
    "ncs.inspect",
    "ncs.view",
    "ncs.plot",
)  # noqa: E501


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ncs",
        description="Networked-control co-simulator: fs-CLF MPC loops sharing one scheduled "
        "channel over Zenoh, recorded to MCAP.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("simulate", help="run a scenario in-process (no bus): the reference")
    s.add_argument("scenario", type=Path, help="scenario TOML file")
    s.add_argument("--ticks", type=positive_int, help="number of ticks (default: [run] ticks)")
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
        help="NLP solver (default sqp: sqpmethod+qrqp with IPOPT fallback)",
    )
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("certify", help="smallest M for which each loop's V is an M-step fs-CLF")
    c.add_argument("scenario", type=Path)
    c.add_argument("--max-M", type=positive_int, default=10, help="largest M to try (10)")
    c.add_argument(
        "--samples",
        type=positive_int,
        default=64,
        help="sampled states per M when no exact formula applies (64)",
    )
    c.add_argument("--json", action="store_true", help="print a JSON object")
    c.set_defaults(func=cmd_certify)
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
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
    except ConfigError as exc:
        print(f"ncs {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ProtocolError as exc:
        print(f"ncs {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except NcsError as exc:
        print(f"ncs {args.command}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"ncs {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into head & co.: stop quietly, as Unix tools do
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def entry() -> None:
    sys.exit(main())


def load_scenario(path: Path, loops: str | None = None) -> sc.Scenario:
    scenario = sc.load(path)
    for w in scenario.warnings:
        log.warning("%s", w)
    if loops:
        names = [n.strip() for n in loops.split(",") if n.strip()]
        scenario.select(names)  # raises naming an unknown loop
    return scenario


def _subset(scenario: sc.Scenario, loops: str | None) -> sc.Scenario:
    """The scenario reduced to some loops, re-indexed, with the channel restricted to them."""
    if not loops:
        return scenario
    from dataclasses import replace

    keep = scenario.select([n.strip() for n in loops.split(",") if n.strip()])
    old_to_new = {lp.index: i for i, lp in enumerate(keep)}
    new_loops = tuple(replace(lp, index=i) for i, lp in enumerate(keep))
    slots = tuple(
        tuple(old_to_new[i] for i in slot if i in old_to_new) for slot in scenario.channel.slots
    )
    return replace(scenario, loops=new_loops, channel=replace(scenario.channel, slots=slots))


def cmd_simulate(args: argparse.Namespace) -> int:
    from ncs.simulate import simulate

    scenario = _subset(load_scenario(args.scenario, args.loops), args.loops)
    T = args.ticks or scenario.run.ticks
    writer = None
    emit = None
    if args.out is not None:
        from ncs.recording import simulation_writer

        writer, emit = simulation_writer(args.out, scenario, ticks=T)
    bar = _progress(T, "simulate", disabled=args.no_progress or args.csv == "-")
    try:
        res = simulate(
            scenario,
            ticks=T,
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
        write_csv(
            args.csv,
            {lp.index: lp.name for lp in scenario.loops},
            [s for r in res.loops.values() for s in r.states],
        )
    if args.csv != "-":
        print(summary_text(res))
        if args.out:
            print(f"recorded {args.out}")
    return EXIT_OK


def write_csv(dest: str, names: dict[int, str], states) -> None:
    """Rows sorted by loop index and tick; loops of smaller dimension leave cells empty."""
    from ncs.simulate import csv_header, csv_rows

    rows = sorted(states, key=lambda s: (s.loop, s.t))
    n = max((len(s.x) for s in rows), default=0)
    m = max((len(s.u) for s in rows), default=0)
    fh = sys.stdout if dest == "-" else open(dest, "w", newline="", encoding="utf-8")
    try:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(csv_header(n, m))
        for s, row in zip(rows, csv_rows(names, rows), strict=True):
            lp_n, lp_m = len(s.x), len(s.u)
            xs, us = row[2 : 2 + lp_n], row[2 + lp_n : 2 + lp_n + lp_m]
            w.writerow(
                [
                    row[0],
                    row[1],
                    *xs,
                    *[""] * (n - lp_n),
                    *us,
                    *[""] * (m - lp_m),
                    *row[2 + lp_n + lp_m :],
                ]
            )
    finally:
        if fh is not sys.stdout:
            fh.close()


def summary_text(res) -> str:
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


def cmd_certify(args: argparse.Namespace) -> int:
    from controller_node.fsclf import certify, is_fsclf

    scenario = load_scenario(args.scenario)
    certs = {
        lp.name: certify(lp, max_M=args.max_M, samples=args.samples, seed=scenario.run.seed)
        for lp in scenario.loops
    }
    if args.json:
        out = {"loops": {}}
        for lp in scenario.loops:
            d = certs[lp.name].to_json()
            d["c"] = lp.c
            d["M"] = lp.M
            d["certified_for_M"] = is_fsclf(lp, lp.M, samples=args.samples, seed=scenario.run.seed)
            out["loops"][lp.name] = d
        print(json.dumps(out, indent=2))
        return EXIT_OK
    print(f"{'loop':<18} {'method':<8} {'smallest M':>10}  {'alg3 N >':>8}  evidence")
    for lp in scenario.loops:
        cert = certs[lp.name]
        sm = "none" if cert.smallest_M is None else str(cert.smallest_M)
        nb = "-" if cert.alg3_N_bound is None else f"{cert.alg3_N_bound:.2f}"
        if cert.method == "exact":
            ev = ", ".join(f"M={k}: {v:.3g}" for k, v in cert.ratios.items())
            ev = f"ratio vs c={lp.c}: {ev}"
        else:
            ev = ", ".join(f"M={k}: {v:.0%}" for k, v in cert.feasible_fraction.items())
            ev = f"feasible of {cert.samples}: {ev}"
        print(f"{lp.name:<18} {cert.method:<8} {sm:>10}  {nb:>8}  {ev}")
    return EXIT_OK


def _progress(total: int, desc: str, *, disabled: bool):
    if disabled or total < 200 or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="tick", leave=False, file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
