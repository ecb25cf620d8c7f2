"""``ncs sweep``: which schedule period, which access sequence, which channel or setting keeps
every loop converging, from how many initial states and seeds, at what cost?

Answered with runs, not guesses: see ``ncs sweep --help`` (:data:`HELP`) and the
:mod:`ncs.sweep` package. Library code logs; only :func:`cmd_sweep` prints.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ncs.commands.argtypes import nonneg_int, positive_int, tick_count
from ncs.commands.argtypes import ratio as ratio_arg
from ncs.commands.common import load_scenario
from ncs.progress import progress
from ncs.sweep.axes import Axis, check_axes, parse_axis
from ncs.sweep.metrics import DEFAULT_SETTLE, criterion
from ncs.sweep.points import (
    SCHEDULE_KEYS,
    Point,
    Run,
    Schedule,
    make_runs,
    own_schedule,
    parse_period_range,
    period_schedules,
    pinned,
    sequence_schedules,
)
from ncs.sweep.sequences import Search, once_loops, search
from schemas import scenario as sc
from schemas.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, ConfigError

if TYPE_CHECKING:
    from ncs.sweep.runner import Outcome, RunOptions
    from ncs.sweep.summary import PointSummary

log = logging.getLogger(__name__)

HELP = """\
Runs, not guesses: which schedule period (or periodic access sequence, or value of any scenario
key) keeps every loop converging, from how many initial states and seeds, at what cost. Each run
is written as DIR/<label>.toml (re-run it with `ncs simulate`), run, and recorded to
DIR/<label>.mcap; DIR/sweep.png plots the share of converging runs, the cost and the deviation
against the swept value.

--period A..B: the channel becomes round-robin over the loops with p slots (idle slots where p
exceeds what the loops need, capacity as in the scenario); M of every Algorithm 1 and 2 loop
follows the period (M = p) unless --keep-M pins it (--keep-M all, or --keep-M a,b: the scenario's
M for those loops) or a --set axis sets it. Algorithm 3 loops keep their N.

--sequences --max-period K: every access sequence of lengths L..K over the L loops (one loop per
slot, each loop at least once, up to rotation), M = the length; ranked by total cost. Pruning
(--no-prune switches it off): (1) a sequence that repeats a shorter one is the same schedule and
runs once, at its root length; (2) Algorithm 1 loops and Algorithm 2 loops on their exact,
undisturbed model (with M following the period) appear exactly once per period, since a second
grant inside their block stays unused. What each rule left out is counted and named.

--set KEY=V1,V2,.. or KEY=START:STOP:STEP (repeatable): a dotted key of the scenario file
(channel.drop_probability, loops.<loop>.M, channel.loss.mean_burst, ...) as an axis; the points
are the product of the axes (and of the periods or sequences). Every value is checked as the
file's own would be before anything runs.

--x0 N: N initial states per loop on the level set V(x) = V(x0) (seeded by --seed, the same for
every point); --seeds K: K seeds for each of them (the channel's and the plants' randomness),
from --seed on, no two runs of a point sharing one: its N x K runs are independent samples.
Each point then reports the share of its runs that converged with a 95 % Wilson interval, and
the cost and deviation as median and quartiles. Runs are independent tasks (--jobs, --dask).

Verdict of a run, per loop: the decay rate fitted on ln max V over windows of the tail (the
second half of the run, or from --transient; windows of the period), with its 95 % interval:
converging (below 0), diverging (above 0, or the state not finite) or bounded; and the tick
where V first reached SETTLE * V(x0) (--settle). The criterion is printed under the table and
stored in the JSON.

--dask ADDRESS runs every run as a task on the Dask cluster whose scheduler is at ADDRESS
(tcp://HOST:8786), or on a cluster of N local worker processes (local:N); the results, the table
and the files under --out are those of a local sweep. Needs the 'cluster' extra
(pip install 'ncs-cosim[cluster]') here and the project installed on every worker.

Ctrl-C keeps the finished runs, prints their table and exits 130."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,  # --set is not --settle
    )
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    _add_points(p)
    _add_running(p)
    _add_measures(p)
    _add_output(p)
    p.set_defaults(func=cmd_sweep)


def _add_points(p: argparse.ArgumentParser) -> None:
    """What is swept: periods or access sequences, axes, initial states, seeds; which loops."""
    what = p.add_mutually_exclusive_group()
    what.add_argument("--period", metavar="A..B", help="sweep the round-robin period from A to B")
    what.add_argument(
        "--sequences",
        action="store_true",
        help="search periodic access sequences (with --max-period)",
    )
    p.add_argument(
        "--max-period",
        type=positive_int,
        metavar="K",
        help="longest access sequence (with --sequences)",
    )
    p.add_argument(
        "--min-period",
        type=positive_int,
        metavar="K",
        help="shortest access sequence (default: the number of loops)",
    )
    p.add_argument(
        "--no-prune",
        action="store_true",
        help="sequence search without the pruning rules (complete up to rotation)",
    )
    p.add_argument(
        "--set",
        dest="axes",
        action="append",
        default=[],
        metavar="KEY=VALUES",
        help="a scenario key as an axis: KEY=V1,V2,.. or KEY=START:STOP:STEP (repeatable)",
    )
    p.add_argument(
        "--x0",
        type=nonneg_int,
        default=0,
        metavar="N",
        help="N initial states per loop on V(x) = V(x0) (default: the scenario's x0)",
    )
    p.add_argument(
        "--seeds", type=positive_int, default=1, metavar="K", help="K seeds per initial state (1)"
    )
    p.add_argument("--loops", help="comma-separated loop names to keep (default: all)")
    p.add_argument(
        "--keep-M",
        default=None,
        metavar="LOOPS",
        help="pin M to the scenario's value for the comma-separated loops, or 'all' "
        "(default: M of every Algorithm 1 and 2 loop follows the period)",
    )


def _add_running(p: argparse.ArgumentParser) -> None:
    """Where and how the runs run."""
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        metavar="K",
        help="run K runs in parallel processes (1)",
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        help="run every run as a task on the Dask cluster at ADDRESS (tcp://HOST:PORT), "
        "or on N local worker processes (local:N)",
    )
    p.add_argument(
        "--bus",
        action="store_true",
        help="run every run as a real multi-process run (`ncs run`) instead of in-process",
    )
    p.add_argument("--ticks", type=tick_count, help="ticks per run (default: [run] ticks)")
    p.add_argument(
        "--seed", type=nonneg_int, help="first seed, and the initial states' (default: [run] seed)"
    )
    p.add_argument(
        "--solver",
        choices=("sqp", "ipopt"),
        default="sqp",
        help="solver, as for ncs simulate (default sqp)",
    )


def _add_measures(p: argparse.ArgumentParser) -> None:
    """How a run is judged."""
    p.add_argument(
        "--settle",
        type=ratio_arg,
        default=DEFAULT_SETTLE,
        help=f"report the first tick with V <= SETTLE * V(x0) ({DEFAULT_SETTLE:g})",
    )
    p.add_argument(
        "--transient",
        type=nonneg_int,
        metavar="TICKS",
        help="the tail (decay fit, max|x| late) starts here (default: half the run)",
    )
    p.add_argument(
        "--samples",
        type=positive_int,
        default=64,
        help="sampled states for certification when no exact formula applies (64)",
    )


def _add_output(p: argparse.ArgumentParser) -> None:
    """What is written and printed."""
    p.add_argument(
        "--top", type=positive_int, default=10, help="rows of the sequence ranking to print (10)"
    )
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="output directory (default: runs/sweep-<scenario name>)",
    )
    p.add_argument("--json", action="store_true", help="print a JSON object instead of tables")
    p.add_argument("--no-record", action="store_true", help="no MCAP (or CSV) per run")
    p.add_argument("--no-plot", action="store_true", help="no summary PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


@contextlib.contextmanager
def _progress(total: int, where: str, disabled: bool) -> Iterator[Callable | None]:
    """A progress bar over the runs; yields what to call after each (None: no bar)."""
    bar = progress(total, f"sweep ({where})", unit="run", disabled=disabled)
    try:
        yield (lambda r: bar.update(1)) if bar else None
    finally:
        if bar is not None:
            bar.close()


def cmd_sweep(args: argparse.Namespace) -> int:
    from ncs.sweep.runner import RunOptions

    if args.dask is not None:
        _check_dask(args)
    scenario = load_scenario(args.scenario, args.loops)
    plan = _plan(args, scenario)
    opts = RunOptions(
        out_dir=str(plan.out_dir),
        bus=args.bus,
        solver=args.solver,
        transient=args.transient,
        settle=args.settle,
        samples=args.samples,
        record=not args.no_record,
        cert_seed=plan.seed,
    )
    started = time.perf_counter()
    outcome, where = _run(args, scenario, plan.runs, opts)
    wall = time.perf_counter() - started
    from ncs.sweep.summary import summarize

    points = summarize(plan.points, outcome.results)
    png = _plot(args, plan, points, outcome)
    if args.json:
        _print_json(args, plan, points, outcome, png, wall)
    else:
        _print_text(args, plan, points, outcome, png, wall, where)
    sys.stdout.flush()
    if outcome.interrupted:
        print(
            f"ncs sweep: interrupted: {len(outcome.results)} of {len(plan.runs)} runs finished",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    return EXIT_FAILED if outcome.failed else EXIT_OK


def _check_dask(args: argparse.Namespace) -> None:
    """``--dask``: a valid address, no ``--jobs``, ``distributed`` installed (ConfigError)."""
    from ncs.sweep.cluster import parse_address, require_distributed

    if args.jobs != 1:
        raise ConfigError("--jobs and --dask exclude each other (the workers are the jobs)")
    parse_address(args.dask)
    require_distributed()


@dataclass(frozen=True, slots=True, kw_only=True)
class _Plan:
    """What the command line asks for: the points, their runs, and what the report says."""

    scenario: sc.Scenario
    mode: str  # "period" | "sequences" | "scenario"
    points: list[Point]
    runs: list[Run]
    axes: list[Axis]
    names: list[str]  # the selected loops
    ticks: int
    seed: int  # the first seed
    seeds: int  # per initial state
    x0: int
    out_dir: Path
    search: Search | None = None
    criterion: dict[str, Any] = field(default_factory=dict)

    @property
    def title(self) -> str:
        runs = max(1, self.x0) * self.seeds
        if runs == 1:
            what = f"seed {self.seed}"
        else:
            states = f"{self.x0} initial states x " if self.x0 else ""
            what = f"{runs} runs a point ({states}{self.seeds} seeds, from seed {self.seed})"
        return f"{Path(self.scenario.path).name}: {self.ticks} ticks, {what}"

    def head(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.path,
            "mode": self.mode,
            "ticks": self.ticks,
            "seed": self.seed,
            "seeds": self.seeds,
            "x0_draws": self.x0,
            "runs_per_point": max(1, self.x0) * self.seeds,
        }


def _plan(args: argparse.Namespace, scenario: sc.Scenario) -> _Plan:
    """The points and runs of the command line (ConfigError for bad flags or values)."""
    loops = sc.parse_loop_list(args.loops)
    axes = [parse_axis(text) for text in args.axes]
    mode = "sequences" if args.sequences else ("period" if args.period else "scenario")
    _check_flags(args, mode, axes)
    check_axes(scenario, axes)
    ticks = args.ticks or scenario.run.ticks
    first = scenario.run.seed if args.seed is None else args.seed
    schedules, found = _schedules(args, scenario, mode, loops)
    points, runs = make_runs(
        scenario, schedules, loops=loops, axes=axes, ticks=ticks, seed=first, x0=args.x0,
        seeds=args.seeds, remake=mode != "scenario",
    )  # fmt: skip
    return _Plan(
        scenario=scenario,
        mode=mode,
        points=points,
        runs=runs,
        axes=axes,
        names=[lp.name for lp in scenario.select(loops)],
        ticks=ticks,
        seed=first,
        seeds=args.seeds,
        x0=args.x0,
        out_dir=args.out or Path("runs") / f"sweep-{Path(scenario.path).stem}",
        search=found,
        criterion=criterion(args.settle, args.transient),
    )


def _check_flags(args: argparse.Namespace, mode: str, axes: list[Axis]) -> None:
    if mode != "sequences" and (
        args.max_period is not None or args.min_period is not None or args.no_prune
    ):
        raise ConfigError("--max-period, --min-period and --no-prune go with --sequences")
    if mode == "sequences" and args.max_period is None:
        raise ConfigError("--sequences needs --max-period K")
    if seeded := [a.given for a in axes if a.key == "run.seed"]:
        raise ConfigError(f"{seeded[0]}: the seeds of a sweep are --seed and --seeds")
    if args.x0 and (drawn := [a.given for a in axes if a.key.endswith(".x0")]):
        raise ConfigError(f"{drawn[0]}: --x0 draws the initial states; give one or the other")
    if mode != "scenario":
        made = [a.given for a in axes if a.key in {f"channel.{k}" for k in SCHEDULE_KEYS}]
        if made:
            raise ConfigError(
                f"{', '.join(made)}: --{'sequences' if args.sequences else 'period'} makes the "
                "channel's schedule; sweep it without them"
            )


def _schedules(
    args: argparse.Namespace, scenario: sc.Scenario, mode: str, loops: list[str]
) -> tuple[list[Schedule], Search | None]:
    keep_M = pinned(scenario, args.keep_M)
    if mode == "period":
        a, b = parse_period_range(args.period)
        return period_schedules(scenario, range(a, b + 1), loops=loops, keep_M=keep_M), None
    if mode == "scenario":
        return [own_schedule(scenario, loops)], None
    n = len(scenario.select(loops))
    once = [] if args.no_prune else once_loops(scenario, loops, keep_M)
    found = search(
        n, args.max_period, min_len=args.min_period, once=once, primitive_only=not args.no_prune
    )
    if not found.kept:
        raise ConfigError(f"no access sequence of length <= {args.max_period} grants all {n} loops")
    return sequence_schedules(scenario, found.kept, loops=loops, keep_M=keep_M), found


def _run(
    args: argparse.Namespace, scenario: sc.Scenario, runs: list[Run], opts: RunOptions
) -> tuple[Outcome, str]:
    """The runs locally (``--jobs``) or on Dask; the outcome and where it ran."""
    from ncs.sweep.runner import run_points

    if args.dask is None:
        where = f"{args.jobs} job{'s' * (args.jobs > 1)}"
        with _progress(len(runs), where, args.no_progress) as on_done:
            return run_points(runs, opts, jobs=args.jobs, on_done=on_done), where
    from ncs.sweep import cluster

    bundle, needed = cluster.module_bundle(cluster.python_modules(scenario.text))
    with cluster.connect(args.dask) as conn:
        cluster.check_workers(conn.client, needed)
        where = conn.description
        with _progress(len(runs), where, args.no_progress) as on_done:
            outcome = cluster.run_on_cluster(
                runs, opts, conn.client, bundle=bundle, on_done=on_done
            )
    return outcome, where


def _plot(
    args: argparse.Namespace, plan: _Plan, points: list[PointSummary], outcome: Outcome
) -> Path | None:
    """The summary PNG (None: none asked for, nothing finished, or Ctrl-C while drawing)."""
    from ncs.sweep.figure import plot_png

    if not points or args.no_plot:
        return None
    png = plan.out_dir / "sweep.png"
    try:
        plot_png(png, points, mode=plan.mode, title=plan.title, axes=plan.axes)
    except KeyboardInterrupt:
        outcome.interrupted = True
        return None
    return png


def _print_json(
    args: argparse.Namespace,
    plan: _Plan,
    points: list[PointSummary],
    outcome: Outcome,
    png: Path | None,
    wall: float,
) -> None:
    from ncs.sweep.report import report_json

    doc = report_json(
        outcome, points, head=plan.head(), axes=plan.axes, criterion=plan.criterion,
        search=plan.search,
    )  # fmt: skip
    doc["png"] = str(png) if png else None
    doc["timing"]["wall_s"] = wall
    print(json.dumps(doc, indent=2))


def _print_text(
    args: argparse.Namespace,
    plan: _Plan,
    points: list[PointSummary],
    outcome: Outcome,
    png: Path | None,
    wall: float,
    where: str,
) -> None:
    from ncs.sweep.report import period_table, sequence_table

    print(
        f"{plan.title}; {len(outcome.results)} of {len(plan.runs)} runs of {len(plan.points)} "
        f"points in {wall:.1f} s ({'bus' if args.bus else 'in-process'}, {where}); files in "
        f"{plan.out_dir}"
    )
    if points:
        print(
            sequence_table(points, plan.names, plan.criterion, top=args.top, search=plan.search)
            if plan.mode == "sequences"
            else period_table(points, plan.axes, plan.criterion)
        )
    if png:
        print(f"summary plot {png}")
    for label, err in outcome.failed.items():
        print(f"run {label} failed: {err}")
