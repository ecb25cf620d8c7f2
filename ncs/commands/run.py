"""``ncs run SCENARIO``: a scenario as separate processes over Zenoh, recorded to MCAP."""

from __future__ import annotations

import argparse
import logging
import shlex
import signal
import sys
from pathlib import Path

from bus.net import check_endpoint
from ncs.commands.common import add_run_settings, load_scenario, run_settings
from ncs.launch import warm
from ncs.launch.forkserver import stop_forkserver
from ncs.launch.launcher import launch
from ncs.launch.plan import LaunchOptions
from ncs.viz.viewer import has_display, no_display_error
from schemas import scenario as sc
from schemas.errors import ConfigError

log = logging.getLogger(__name__)

FOXGLOVE_WAIT_S = 120.0  # --foxglove: how long tick 0 waits for a client by default
JOIN_S = 60.0  # how long nodes wait for each other to join (bus.node's default)


def _add_realtime_flags(p: argparse.ArgumentParser) -> None:
    """What a real-time run asks of the machine: spinners (on by default), a priority."""
    p.add_argument(
        "--no-warm",
        action="store_true",
        help="real time: no idle-priority spinner per CPU (by default one keeps each CPU "
        "from halting between ticks, so that a message does not wait for a CPU to wake up; "
        "it only takes time nothing else wants)",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="real time: run the plants, controllers and scheduler under SCHED_FIFO at "
        "priority N (1-99; the recorder stays a normal process); needs CAP_SYS_NICE or "
        "`ulimit -r` >= N, checked before anything starts",
    )


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        description="Run a scenario as processes talking over Zenoh on loopback: a plant "
        "and a controller per loop (or one of each with --group), the channel scheduler and "
        "the recorder, which writes every message to MCAP and fails the run if one is "
        "missing. In lockstep the recording equals ncs simulate's; in real time ticks are "
        "paced by the clock. The run's settings are the scenario's [run], with the flags "
        "below applied once for every process.",
    )
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    p.add_argument("--out", type=Path, help="MCAP file (default runs/<scenario>.mcap)")
    add_run_settings(p)
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="use a Zenoh router (client mode), e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument(
        "--group",
        action="store_true",
        help="all plants in one process and all controllers in another",
    )
    p.add_argument(
        "--hub",
        choices=("peer", "router"),
        default="peer",
        help="the launcher's own session: a peer the nodes join as peers (default), or an "
        "embedded Zenoh router the nodes join as clients (a star: one link per node)",
    )
    p.add_argument("--run-id", help="run id (default: a new unique one)")
    _add_realtime_flags(p)
    p.add_argument(
        "--no-auth",
        action="store_true",
        help="let any process that reaches the run's endpoints join it (default: every "
        "session of the run logs in with the run's own credentials and admits only those "
        "that do; docs/protocol.md, Joining)",
    )
    p.add_argument("--zenoh-config", metavar="JSON5", help="Zenoh config file for every process")
    p.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up on a run that has not ended after this long (600)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar or progress lines (-q implies it)",
    )
    p.add_argument(
        "--external",
        action="append",
        default=[],
        metavar="NODE",
        help="a node you start yourself (another host, a device, another implementation: "
        "docs/protocol.md): plant:LOOP, controller:LOOP, scheduler or recorder; the "
        "launcher starts the others, prints the command line for it and waits (600 s) for "
        "it to join (repeatable)",
    )
    p.add_argument(
        "--keep-logs",
        action="store_true",
        help="keep the node logs of a run that succeeded (a failed run keeps them always)",
    )
    _add_live_views(p)
    p.set_defaults(func=cmd_run)


def _add_live_views(p: argparse.ArgumentParser) -> None:
    """--rerun, --foxglove and how tick 0 waits for Foxglove."""
    p.add_argument(
        "--rerun",
        nargs="?",
        const="spawn",
        metavar="URL",
        help="stream the run live to a Rerun viewer (spawned, or at URL such as "
        "rerun+http://127.0.0.1:9876/proxy); fed by the recorder, so it cannot "
        "change the loops' timing",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="serve the run live over the Foxglove WebSocket protocol (default "
        "127.0.0.1:8765; in Foxglove: Open connection, Foxglove WebSocket); fed by the "
        "recorder like --rerun; tick 0 waits for the first client (--wait); needs the "
        "foxglove extra",
    )
    wait = p.add_mutually_exclusive_group()
    wait.add_argument(
        "--wait",
        type=float,
        default=FOXGLOVE_WAIT_S,
        metavar="S",
        help=f"with --foxglove: wait at most S seconds for a client before tick 0, then run "
        f"without (default {FOXGLOVE_WAIT_S:g})",
    )
    wait.add_argument(
        "--no-wait",
        action="store_true",
        help="with --foxglove: start at once, whether a client is there or not (scripts)",
    )


def _started(scenario: sc.Scenario, kids, logdir: Path, args: argparse.Namespace) -> None:
    """The first line: the processes, the spinners of a real-time run, and where the logs
    stay (with --keep-logs; a run that fails keeps them and says where at its end, a run
    that succeeds removes them)."""
    own = [k.name for k in kids if not k.external]
    if not args.quiet:
        logs = f"; logs in {logdir}" if args.keep_logs else ""
        awake = ""
        if scenario.run.realtime and not args.no_warm:
            awake = f"; {warm.cpus()} idle-priority spinners keep the CPUs awake (--no-warm: none)"
        print(
            f"ncs run: {len(scenario.loops)} loops, {len(own)} processes ({', '.join(own)})"
            f"{awake}{logs}",
            file=sys.stderr,
            flush=True,
        )
    for k in kids:  # even with -q: the user has to act
        if k.external:
            print(
                f"ncs run: waiting for {k.name}: start it (on any host that reaches the hub) "
                f"with:\n    {shlex.join(k.argv)}",
                file=sys.stderr,
                flush=True,
            )


def summary_lines(finals: dict[str, str]) -> list[str]:
    """What the scheduler and the recorder said last (deadline misses, the count check)."""
    out = []
    if sched := finals.get("scheduler", "").strip():
        out.append(f"scheduler: {sched}")
    if rec := finals.get("recorder", "").strip():
        out.append(f"recorder: {rec}")
    return out


def _foxglove(args: argparse.Namespace) -> tuple[str | None, float | None]:
    """The foxglove tap's argument (``HOST:PORT,wait=S``) and how long the nodes must wait
    for each other to join then (the recorder joins once a client came, or S passed)."""
    if not args.foxglove:
        return None, None
    from ncs.viz.foxglove_server import SUBPROTOCOL, parse_address, require_sdk

    host, port = parse_address(args.foxglove)  # bad address or no sdk: exit 2 at once
    require_sdk()
    wait_s = 0.0 if args.no_wait else args.wait
    if not wait_s >= 0:
        raise ConfigError(f"--wait {args.wait}: expected a number of seconds >= 0")
    print(
        f"ncs run: live in Foxglove: open ws://{host}:{port} (Foxglove WebSocket, "
        f"{SUBPROTOCOL})"
        + (f"; tick 0 waits for the first client, at most {wait_s:g} s" if wait_s else ""),
        file=sys.stderr,
        flush=True,
    )
    return f"{host}:{port},wait={wait_s:g}", (JOIN_S + wait_s if wait_s else None)


def cmd_run(args: argparse.Namespace) -> int:
    # errors (the scenario's, a flag's): exit 2 before any process starts
    scenario = run_settings(load_scenario(args.scenario), args)
    if args.connect:
        check_endpoint(args.connect)
    out = args.out or Path("runs") / f"{Path(args.scenario).stem}.mcap"
    rerun = args.rerun
    foxglove, ready_timeout_s = _foxglove(args)
    if rerun == "spawn" and not has_display():
        # the run is what matters: record it, and say that it could not be watched live
        print(
            f"ncs run: {'the live view is not shown: ' + no_display_error().problems[0]}",
            file=sys.stderr,
        )
        rerun = None

    def on_term(signum: int, _frame: object) -> None:  # SIGTERM, SIGHUP: like Ctrl-C
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        rep = launch(
            scenario,
            out=out,
            run_id=args.run_id,
            options=LaunchOptions(
                group=args.group,
                external=tuple(args.external),
                connect=args.connect,
                hub_mode=args.hub,
                zenoh_config=args.zenoh_config,
                rerun=rerun,
                foxglove=foxglove,
                ready_timeout_s=ready_timeout_s,
                timeout_s=args.timeout,
                show_progress=not args.no_progress,
                keep_logs=args.keep_logs,
                sealed=not args.no_auth,
                warm=not args.no_warm,
                rt_priority=args.rt_priority,
            ),
            on_start=lambda kids, logdir: _started(scenario, kids, logdir, args),
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        stop_forkserver()
    if rep.returncode == 0:
        kept = f"; logs kept in {rep.logdir}" if rep.logdir else ""
        print(
            f"ncs run: {rep.ticks_seen} ticks of {len(scenario.loops)} loops in "
            f"{rep.wall_s:.2f} s (start-up {rep.startup_s:.2f} s), recorded {rep.out}{kept}"
        )
        if not args.quiet:
            for line in summary_lines(rep.finals):
                print(f"  {line}")
    else:
        print(f"ncs run: {rep.message}", file=sys.stderr)
    return rep.returncode
