"""``ncs run``: a scenario as separate processes over Zenoh, recorded to MCAP.

The launcher validates the scenario (nothing starts on an error), opens the
hub session every process connects to (peer mode on ``127.0.0.1`` with a
free port and multicast scouting off, unless ``--connect`` names a router),
then starts the recorder, one plant and one controller process per loop
(``--group``: one process for all plants, one for all controllers) and the
scheduler, each in its own process group. The scheduler waits until every
node is alive (Zenoh liveliness) before tick 0.

It never hangs: every wait has a timeout with a message. On Ctrl-C it asks
the scheduler to stop (SIGINT), which ends the run through the normal path,
so every node reports its counters and the recorder finalises the MCAP. A
child that dies stops everything; the exit is non-zero and names the process
and the tail of its stderr.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from ncs.net import NetConfig, check_endpoint, free_port, open_session
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ConfigError, RunError
from schemas.messages import Tick, decode

log = logging.getLogger(__name__)

STOP_GRACE_S = 10.0
RECORDER_IDLE_S = STOP_GRACE_S + 5  # after the run: the recorder's file may not grow this long
RECORDER_DRAIN_MAX_S = 300.0


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: subprocess.Popen | None = None
    err_path: Path | None = None
    started_ns: int = 0

    def tail(self, lines: int = 15) -> str:
        if self.err_path is None or not self.err_path.exists():
            return ""
        text = self.err_path.read_text(errors="replace").strip().splitlines()
        return "\n".join(text[-lines:])


@dataclass
class RunReport:
    out: Path
    run_id: str
    returncode: int
    ticks_seen: int
    wall_s: float
    startup_s: float
    children: dict[str, int] = field(default_factory=dict)
    message: str = ""


def register(sub) -> None:
    p = sub.add_parser("run", help="run a scenario as separate processes over Zenoh (MCAP)")
    p.add_argument("scenario", type=Path)
    p.add_argument("--out", type=Path, help="MCAP file (default runs/<scenario>.mcap)")
    p.add_argument("--ticks", type=int, help="number of ticks (default: [run] ticks)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), help="clock (default: [run] mode)")
    p.add_argument("--tick-period", type=float, metavar="S", help="real time period (s)")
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
    p.add_argument("--zenoh-config", metavar="JSON5", help="Zenoh config file for every process")
    p.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up on a run that has not ended after this long (600)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--rerun",
        nargs="?",
        const="spawn",
        metavar="URL",
        help="stream the run live to a Rerun viewer (spawned, or at URL such as "
        "rerun+http://127.0.0.1:9876/proxy); fed by the recorder, so it cannot "
        "change the loops' timing",
    )
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    scenario = sc.load(args.scenario)  # errors: exit 2 before any process starts
    for w in scenario.warnings:
        log.warning("%s", w)
    if args.ticks is not None and args.ticks < 1:
        raise ConfigError(f"--ticks must be >= 1, got {args.ticks}")
    if args.connect:
        check_endpoint(args.connect)
    out = args.out or Path("runs") / f"{Path(args.scenario).stem}.mcap"

    def on_term(signum: int, _frame: object) -> None:  # SIGTERM ends the run like Ctrl-C
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        rep = launch(
            scenario,
            out=out,
            ticks=args.ticks,
            mode=args.mode,
            tick_period=args.tick_period,
            connect=args.connect,
            group=args.group,
            run_id=args.run_id,
            zenoh_config=args.zenoh_config,
            timeout_s=args.timeout,
            progress=not args.no_progress,
            rerun=args.rerun,
            hub_mode=args.hub,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    if rep.returncode == 0:
        print(
            f"ncs run: {rep.ticks_seen} ticks of {len(scenario.loops)} loops in "
            f"{rep.wall_s:.2f} s (start-up {rep.startup_s:.2f} s), recorded {rep.out}"
        )
    else:
        print(f"ncs run: {rep.message}", file=sys.stderr)
    return rep.returncode


def _node_argv(
    module: str,
    scenario_path: str,
    run_id: str,
    net: NetConfig,
    extra: list[str],
    zenoh_config: str | None,
) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        module,
        "--scenario",
        scenario_path,
        "--run-id",
        run_id,
        *net.argv(),
        *extra,
    ]
    if zenoh_config:
        argv += ["--zenoh-config", zenoh_config]
    return argv


def plan(
    scenario: sc.Scenario,
    *,
    run_id: str,
    net: NetConfig,
    out: Path,
    ticks: int,
    mode: str,
    tick_period: float | None,
    group: bool,
    zenoh_config: str | None = None,
    rerun: str | None = None,
) -> list[Child]:
    """The processes of a run, in start order (recorder first, scheduler last)."""
    path = scenario.path
    names = [lp.name for lp in scenario.loops]
    common = dict(scenario_path=path, run_id=run_id, net=net, zenoh_config=zenoh_config)
    rec = ["--out", str(out), "--ticks", str(ticks), "--clock", mode]
    if rerun:
        rec += ["--rerun", rerun]
    kids = [Child("recorder", _node_argv("ncs.recorder", extra=rec, **common))]
    groups = [names] if group else [[n] for n in names]
    for role, module in (("plant", "plant_node"), ("controller", "controller_node")):
        for g in groups:
            label = f"{role}/{g[0]}" if len(g) == 1 else f"{role}/all"
            kids.append(Child(label, _node_argv(module, extra=["--loops", ",".join(g)], **common)))
    sched = ["--ticks", str(ticks), "--clock", mode]
    if tick_period:
        sched += ["--tick-period", str(tick_period)]
    kids.append(Child("scheduler", _node_argv("scheduler", extra=sched, **common)))
    return kids


def launch(
    scenario: sc.Scenario,
    *,
    out: Path,
    ticks: int | None = None,
    mode: str | None = None,
    tick_period: float | None = None,
    connect: str | None = None,
    group: bool = False,
    run_id: str | None = None,
    zenoh_config: str | None = None,
    timeout_s: float = 600.0,
    progress: bool = False,
    env: dict[str, str] | None = None,
    port: int | None = None,
    hub_mode: str | None = None,
    rerun: str | None = None,
) -> RunReport:
    """Run ``scenario`` as processes; ``port``: the hub's port on 127.0.0.1 (default: free)."""
    run_id = keys.check_run_id(run_id or keys.new_run_id())
    ticks = ticks or scenario.run.ticks
    mode = mode or scenario.run.mode
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    hub_mode = hub_mode or "peer"
    session, node_net = _open_hub(connect, port, zenoh_config, hub_mode)
    logdir = Path(tempfile.mkdtemp(prefix=f"ncs-{run_id}-"))
    scenario = _on_disk(scenario, logdir)
    kids = plan(
        scenario,
        run_id=run_id,
        net=node_net,
        out=out,
        ticks=ticks,
        mode=mode,
        tick_period=tick_period,
        group=group,
        zenoh_config=zenoh_config,
        rerun=rerun,
    )
    t_start = time.monotonic()
    ticks_seen = [-1]
    first_tick = [0.0]
    bar = _bar(ticks) if progress else None

    def on_tick(sample) -> None:
        try:
            t = decode(Tick, sample.payload.to_bytes()).t
        except Exception:  # noqa: BLE001 - a garbled tick is the recorder's business
            return
        if ticks_seen[0] < 0:
            first_tick[0] = time.monotonic()
        ticks_seen[0] = max(ticks_seen[0], t)
        if bar is not None:
            bar.n = t + 1
            bar.refresh()

    child_env = dict(os.environ, **(env or {}))
    child_env.setdefault("PYTHONUNBUFFERED", "1")
    rc, message = 0, ""
    with session:
        sub = session.declare_subscriber(keys.tick(run_id), on_tick)
        try:
            for k in kids:
                k.err_path = logdir / (k.name.replace("/", "_") + ".log")
                with open(k.err_path, "wb") as err:
                    k.proc = subprocess.Popen(
                        [*k.argv, "--exit-with-parent"],  # no orphans if we are killed
                        stdout=err,
                        stderr=subprocess.STDOUT,
                        stdin=subprocess.DEVNULL,
                        env=child_env,
                        start_new_session=True,
                    )
                k.started_ns = time.monotonic_ns()
            rc, message = _supervise(kids, timeout_s=timeout_s, out=out)
        except KeyboardInterrupt as exc:
            why = str(exc) or "Ctrl-C"
            rc, message = 130, f"interrupted ({why}): run stopped, recording finalised"
            _stop_all(kids, first=("scheduler",))
        finally:
            _stop_all(kids)
            sub.undeclare()
            if bar is not None:
                bar.close()
    wall = time.monotonic() - t_start
    startup = (first_tick[0] - t_start) if first_tick[0] else wall
    codes = {k.name: (k.proc.returncode if k.proc else -1) for k in kids}
    if rc == 0 and not out.exists():
        rc, message = 1, f"recorder wrote no file {out}"
    return RunReport(
        out=out,
        run_id=run_id,
        returncode=rc,
        ticks_seen=ticks_seen[0] + 1,
        wall_s=wall - startup if first_tick[0] else wall,
        startup_s=startup,
        children=codes,
        message=message,
    )


def _on_disk(scenario: sc.Scenario, logdir: Path) -> sc.Scenario:
    """The scenario as a file the children can read: its own file if unchanged, else a copy."""
    p = Path(scenario.path)
    try:
        if p.is_file() and p.read_text(encoding="utf-8") == scenario.text:
            return scenario
    except OSError:
        pass
    copy = logdir / "scenario.toml"
    copy.write_text(scenario.text, encoding="utf-8")
    return sc.load(copy)


def _open_hub(
    connect: str | None, port: int | None, zenoh_config: str | None, hub_mode: str = "peer"
):
    """The launcher's own session and the network settings of its children.

    With a router (``connect``) everybody is a client of it. Otherwise the launcher listens
    on 127.0.0.1 and the children connect to it; a free port can be taken by someone else
    between choosing and binding it, so that is retried with another port.
    """
    if connect:
        net = NetConfig(connect=(connect,), listen=(), mode="client")
        return open_session(net, config_file=zenoh_config), net
    for attempt in range(5):
        hub = f"tcp/127.0.0.1:{port or free_port()}"
        try:
            session = open_session(
                NetConfig(listen=(hub,), mode=hub_mode), config_file=zenoh_config
            )
        except ConfigError:
            if port or attempt == 4:
                raise
            continue
        return session, NetConfig(connect=(hub,), mode="client" if hub_mode == "router" else "peer")
    raise AssertionError("unreachable")


def _size(path: Path | None) -> int:
    try:
        return path.stat().st_size if path is not None else -1
    except OSError:
        return -1


def _supervise(kids: list[Child], *, timeout_s: float, out: Path | None = None) -> tuple[int, str]:
    """Wait for the scheduler and recorder to end; a child failing ends the run.

    After the scheduler has ended, the recorder may still be recording what it is behind
    on (an overloaded real-time run): it is given RECORDER_IDLE_S without its file growing,
    and RECORDER_DRAIN_MAX_S in all, before it is stopped."""
    deadline = time.monotonic() + timeout_s
    by_name = {k.name: k for k in kids}
    sched, rec = by_name["scheduler"].proc, by_name["recorder"].proc
    drain_until = idle_since = None
    size = -1
    while True:
        codes = {k.name: k.proc.poll() for k in kids}  # one snapshot, before we stop anyone
        failed = [n for n, c in codes.items() if c not in (None, 0)]
        if failed:
            # blame a node that died on its own (killed, crashed) before the scheduler or the
            # recorder that merely reported it
            nodes = [n for n in failed if n not in ("scheduler", "recorder")]
            who = (nodes or failed)[0]
            if who == "recorder" and "scheduler" in failed:
                who = "scheduler"
            _stop_all(kids, first=("scheduler",))
            tail = by_name[who].tail()
            if who != "scheduler":
                tail += "\n--- scheduler ---\n" + by_name["scheduler"].tail(5)
            return 1, (
                f"process {who} failed (exit {_code(by_name[who])}); the run was "
                f"stopped. Last lines of its output:\n{tail}"
            )
        if codes["scheduler"] == 0 and codes["recorder"] == 0:
            return 0, ""
        if codes["scheduler"] == 0:
            now = time.monotonic()
            if drain_until is None:
                drain_until, idle_since, size = now + RECORDER_DRAIN_MAX_S, now, _size(out)
            try:
                rec.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                if (grown := _size(out)) != size:
                    size, idle_since = grown, now
                if now - idle_since > RECORDER_IDLE_S or now > drain_until:
                    _stop_all(kids)
                    return 1, "recorder did not finish after the run ended:\n" + by_name[
                        "recorder"
                    ].tail()
            continue
        if time.monotonic() > deadline:
            _stop_all(kids, first=("scheduler",))
            return 1, f"run did not end within {timeout_s:.0f} s; stopped"
        try:
            sched.wait(timeout=0.02)
        except subprocess.TimeoutExpired:
            pass


def _code(k: Child) -> str:
    rc = k.proc.returncode
    if rc is not None and rc < 0:
        return f"killed by signal {signal.Signals(-rc).name}"
    return str(rc)


def _stop_all(kids: list[Child], first: tuple[str, ...] = ()) -> None:
    """SIGINT (in order: ``first``, then all), wait, then SIGKILL what is left."""
    order = [k for k in kids if k.name in first] + [k for k in kids if k.name not in first]
    for k in order:
        if k.proc is not None and k.proc.poll() is None:
            try:
                os.killpg(k.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
            if k.name in first:
                try:
                    k.proc.wait(timeout=STOP_GRACE_S)
                except subprocess.TimeoutExpired:
                    pass
    deadline = time.monotonic() + STOP_GRACE_S
    for k in order:
        if k.proc is None:
            continue
        try:
            k.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("%s did not stop; killing it", k.name)
            try:
                os.killpg(k.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            k.proc.wait(timeout=5)


def _bar(total: int):
    if not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="ncs run", unit="tick", leave=False, file=sys.stderr)


def run_error(rep: RunReport) -> RunError:
    return RunError(rep.message)
