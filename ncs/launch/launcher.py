"""Running a scenario as separate processes over Zenoh, recorded to MCAP (``ncs run``).

The launcher validates the scenario (nothing starts on an error), opens the hub session
every process connects to (peer mode on ``127.0.0.1`` with a free port and multicast
scouting off, unless ``--connect`` names a router), then starts the recorder, one plant and
one controller process per loop (``--group``: one process for all plants, one for all
controllers) and the scheduler, from a forkserver that has imported the node modules once
(:mod:`ncs.launch.forkserver`), each in its own process group with its output in a log file
of the run's log directory. The scheduler waits until every node is alive (Zenoh liveliness)
before tick 0; the launcher follows the run from the scheduler's heartbeat
(``NodeStatus.tick``), not from every tick.

It never hangs: every wait has a bound with a message. On Ctrl-C (or SIGTERM) it asks the
scheduler to stop (SIGINT), which ends the run through the normal path, so every node
reports its counters and the recorder finalises the MCAP. A node that dies ends the run:
the scheduler sees its liveliness token go and stops the run, the others report and leave
on their own (:data:`LEAVE_S`), and the exit is 1, naming the node that died first (one
killed by a signal before one that merely reported it) with the tail of its log. The log
directory is removed after a run that succeeded, unless ``keep_logs``; otherwise its path
is in the message.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from bus.credentials import Credentials
from bus.net import NetConfig, free_port, open_session
from bus.realtime import check_fifo
from ncs.launch import forkserver
from ncs.launch.forkserver import NodeProcess
from ncs.launch.plan import Child, LaunchOptions, check_size, plan
from ncs.launch.warm import Spinners
from ncs.progress import progress
from schemas import keys
from schemas import scenario as sc
from schemas.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, ConfigError
from schemas.messages import NodeState, NodeStatus, RunStart, RunStop, decode

log = logging.getLogger(__name__)

STOP_GRACE_S = 10.0  # after SIGINT: this long to finish, then SIGKILL
EXTERNAL_READY_S = 600.0  # with external nodes: the others wait this long for them to join
LEAVE_S = 2.5  # after a node died: the others' time to report and leave on their own
END_S = 30.0  # after the scheduler ended: the others' time to finish (recorder included)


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
    logdir: Path | None = None  # kept: the run failed, or keep_logs
    finals: dict[str, str] = field(default_factory=dict)  # scheduler/recorder: final detail


class _Watch:
    """What the launcher hears of the run: RunStart, the scheduler's heartbeat, RunStop."""

    def __init__(self, session, run_id: str, total: int, show_progress: bool) -> None:
        self.started_at = 0.0  # when the RunStart reached us (monotonic)
        self.start_ns = 0  # the stamps of RunStart and RunStop: the ticking time, by the
        self.stop_ns = 0  # scheduler's clock (ours may hear of them late)
        self.tick = 0
        self.stop: RunStop | None = None
        self.finals: dict[str, str] = {}  # node -> the detail of its final status
        self.bar = progress(total, "ncs run", disabled=not show_progress)
        self.lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(keys.run_start(run_id), self._on_start),
            session.declare_subscriber(keys.node_status(run_id, "scheduler"), self._on_status),
            session.declare_subscriber(keys.node_status(run_id, "recorder"), self._on_status),
            session.declare_subscriber(keys.run_stop(run_id), self._on_stop),
        ]

    def _on_start(self, sample) -> None:
        try:
            start = decode(RunStart, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - garbage is the recorder's business
            return
        self.started_at = self.started_at or time.monotonic()
        self.start_ns = self.start_ns or start.stamp_ns

    def _on_status(self, sample) -> None:
        try:
            st = decode(NodeStatus, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            return
        if st.state in (NodeState.DONE, NodeState.FAILED):
            self.finals[st.node] = st.detail
        elif st.node == "scheduler" and st.state == NodeState.RUNNING and st.tick > self.tick:
            self._set(st.tick)

    def _on_stop(self, sample) -> None:
        try:
            stop = decode(RunStop, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001
            return
        self.stop, self.stop_ns = stop, stop.stamp_ns
        self._set(stop.ticks_done)

    def _set(self, tick: int) -> None:
        with self.lock:
            self.tick = max(self.tick, tick)
            if self.bar is not None:
                self.bar.set(self.tick)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        if self.bar is not None:
            self.bar.close()


def launch(
    scenario: sc.Scenario,
    *,
    out: Path,
    run_id: str | None = None,
    options: LaunchOptions | None = None,
    on_start: Callable[[list[Child], Path], None] | None = None,
) -> RunReport:
    """Run ``scenario`` (resolved: :func:`schemas.scenario.with_settings`) as processes."""
    run_id = keys.check_run_id(run_id or keys.new_run_id())
    options = options or LaunchOptions()
    if options.rt_priority is not None:  # before anything starts: may the nodes use it?
        if not scenario.run.realtime:
            raise ConfigError(
                "--rt-priority is for real-time runs (--mode realtime): in lockstep no node "
                "waits for a clock"
            )
        check_fifo(options.rt_priority)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.monotonic()
    logdir = Path(tempfile.mkdtemp(prefix=f"ncs-{run_id}-"))
    session, node_net = _open_hub(options, logdir)
    if options.connect:  # a router is shared: another run may use this id right now
        try:
            _check_run_id_free(session, run_id)
        except ConfigError:
            session.close()
            shutil.rmtree(logdir, ignore_errors=True)
            raise
    scenario = _resolved_file(scenario, logdir)
    if options.external and not options.ready_timeout_s:
        options = replace(options, ready_timeout_s=EXTERNAL_READY_S)
    kids = plan(scenario, run_id=run_id, net=node_net, out=out, options=options)
    try:
        check_size(kids, options)
    except ConfigError:
        session.close()
        shutil.rmtree(logdir, ignore_errors=True)
        raise
    own = [k for k in kids if not k.external]
    if on_start is not None:
        on_start(kids, logdir)
    warm = Spinners() if options.warm and scenario.run.realtime else contextlib.nullcontext()
    with session, warm:
        watch = _Watch(session, run_id, scenario.run.ticks, options.show_progress)
        try:
            rc, message = _run_children(own, logdir, options, out)
        finally:
            _stop_all(own)
            watch.close()
    return _report(watch, own, rc, message, out=out, run_id=run_id, logdir=logdir,
                   options=options, t_start=t_start)  # fmt: skip


RUN_ID_QUERY_S = 1.0  # how long the launcher asks the router for tokens of its run id


def _check_run_id_free(session, run_id: str) -> None:
    """ConfigError if nodes of a run with ``run_id`` are alive on the router already (two runs
    with one id would mix their messages)."""
    replies = session.liveliness().get(keys.every_liveliness(run_id), timeout=RUN_ID_QUERY_S)
    alive = sorted({str(r.ok.key_expr).split("/alive/", 1)[-1] for r in replies if r.ok})
    if alive:
        shown = ", ".join(alive[:6]) + (", ..." if len(alive) > 6 else "")
        raise ConfigError(
            f"--run-id {run_id} is in use: a run with this id is going on through the router "
            f"(its nodes {shown}); choose another id, or leave --run-id out for a new one"
        )


def _resolved_file(scenario: sc.Scenario, logdir: Path) -> sc.Scenario:
    """The resolved scenario as the one file every process of the run reads."""
    scenario = sc.with_settings(scenario, {})
    path = logdir / "scenario.toml"
    path.write_text(scenario.text, encoding="utf-8")
    return sc.load(path)


def _run_children(own: list[Child], logdir: Path, options: LaunchOptions, out: Path):
    """Start the launcher's own processes and supervise them: ``(exit code, message)``."""
    child_env = dict(options.env, NCS_PARENT_PID=str(os.getpid()))
    if "NCS_PROFILE" in os.environ:  # now, not when the forkserver started (an earlier run)
        child_env["NCS_PROFILE"] = os.environ["NCS_PROFILE"]
    try:
        for k in own:
            if any(c.proc is not None and c.proc.poll() not in (None, 0) for c in own):
                break  # one failed while the others start: the run ends now, not later
            k.err_path = logdir / (k.name.replace("/", "_") + ".log")
            module, argv = k.module_argv()
            with _stop_signals_held():  # a Ctrl-C now comes once k.proc is known
                k.proc = NodeProcess(
                    module,
                    [*argv, "--exit-with-parent"],  # no orphans if we are killed
                    log_path=k.err_path,
                    env=child_env,
                    title=[*k.argv, "--exit-with-parent"],
                )
            k.started_ns = time.monotonic_ns()
        started = [k for k in own if k.proc is not None]
        return _supervise(started, timeout_s=options.timeout_s, out=out)
    except KeyboardInterrupt as exc:
        return _interrupted(own, str(exc) or "Ctrl-C")


def _interrupted(own: list[Child], why: str) -> tuple[int, str]:
    """Ctrl-C or SIGTERM: stop the run through the scheduler; say whom we had to kill."""
    killed = _stop_all(own, first=("scheduler",))
    if not killed:
        return EXIT_INTERRUPTED, f"interrupted ({why}): run stopped, recording finalised"
    # then the recording may be cut short: never claim otherwise
    return EXIT_FAILED, (
        f"interrupted ({why}): {', '.join(killed)} did not stop within "
        f"{STOP_GRACE_S:g} s of SIGINT and {'was' if len(killed) == 1 else 'were'} "
        "killed; the recording "
        + ("is cut short" if "recorder" in killed else "may lack their last messages")
        + f". Last lines of {killed[0]}'s output:\n"
        + next(k for k in own if k.name == killed[0]).tail()
    )


def _report(watch: _Watch, own: list[Child], rc: int, message: str, *, out: Path, run_id: str,
            logdir: Path, options: LaunchOptions, t_start: float) -> RunReport:  # fmt: skip
    wall = time.monotonic() - t_start
    # from the forkserver's start if ``ncs run`` started it early (ncs.entry): that is
    # when this run's processes began to come up
    t_up = min(t_start, forkserver.started_early_at or t_start)
    startup = (watch.started_at - t_up) if watch.started_at else wall
    ticking = (watch.stop_ns - watch.start_ns) / 1e9 if watch.start_ns and watch.stop_ns else 0.0
    codes = {k.name: (k.proc.returncode if k.proc else -1) for k in own}
    if rc == EXIT_OK and not out.exists():
        rc, message = EXIT_FAILED, f"recorder wrote no file {out}"
    kept = None
    if rc == EXIT_OK and not options.keep_logs:
        shutil.rmtree(logdir, ignore_errors=True)
    else:
        kept = logdir
        if rc != EXIT_OK:
            message += f"\nnode logs: {logdir}"
    return RunReport(
        out=out,
        run_id=run_id,
        returncode=rc,
        ticks_seen=watch.tick,
        wall_s=ticking if watch.stop_ns else wall,
        startup_s=startup,
        children=codes,
        message=message,
        logdir=kept,
        finals=dict(watch.finals),
    )


def _open_hub(options: LaunchOptions, logdir: Path):
    """The launcher's own session and the network settings of its children.

    With a router (``connect``) everybody is a client of it, with the login of
    ``--zenoh-config``. Otherwise the launcher listens on 127.0.0.1 and the children connect
    to it, every session with the run's own credentials (:mod:`bus.credentials`), unless
    ``options.sealed`` is off; a free port can be taken by someone else between choosing and
    binding it, so that is retried with another port.
    """
    connect, port, zenoh_config = options.connect, options.port, options.zenoh_config
    hub_mode = options.hub_mode
    if connect:
        net = NetConfig(connect=(connect,), listen=(), mode="client")
        return open_session(net, config_file=zenoh_config), net
    creds = Credentials.create(logdir / "auth").path if options.sealed else None
    for attempt in range(5):
        hub = f"tcp/127.0.0.1:{port or free_port()}"
        try:
            session = open_session(
                NetConfig(listen=(hub,), mode=hub_mode, credentials=creds),
                config_file=zenoh_config,
            )
        except ConfigError:
            if port or attempt == 4:
                raise
            continue
        mode = "client" if hub_mode == "router" else "peer"
        return session, NetConfig(connect=(hub,), mode=mode, credentials=creds)
    raise AssertionError("unreachable")


def _blame(kids: list[Child], failed: dict[str, float]) -> str:
    """The process to name for a failed run: one killed by a signal (or crashed) before one
    that merely reported the loss, then the earliest seen to end."""
    by_name = {k.name: k for k in kids}

    def rank(name: str) -> tuple[int, float]:
        rc = by_name[name].proc.returncode
        return (0 if rc is not None and rc < 0 else 1 if rc not in (0, 1) else 2, failed[name])

    return min(failed, key=rank)


def _supervise(kids: list[Child], *, timeout_s: float, out: Path | None = None) -> tuple[int, str]:
    """Wait for every child to end. When one fails, the others get LEAVE_S to report and
    leave on their own (the scheduler stops the run when a node vanishes), then they are
    stopped; when the scheduler has ended, the others get END_S to finish."""
    deadline = time.monotonic() + timeout_s
    by_name = {k.name: k for k in kids}
    sched = by_name["scheduler"].proc if "scheduler" in by_name else None  # else external
    failed: dict[str, float] = {}  # name -> when its failure was first seen
    ended_at: float | None = None
    while True:
        now = time.monotonic()
        for k in kids:
            rc = k.proc.poll()
            if rc not in (None, 0) and k.name not in failed:
                failed[k.name] = now
        running = [k for k in kids if k.proc.poll() is None]
        if failed:
            first = min(failed.values())
            if running and now - first < LEAVE_S:
                time.sleep(0.02)
                continue
            _stop_all(kids, first=("scheduler",))
            who = _blame(kids, failed)
            tail = by_name[who].tail()
            if who != "scheduler" and sched is not None:
                tail += "\n--- scheduler ---\n" + by_name["scheduler"].tail(5)
            return EXIT_FAILED, (
                f"process {who} failed (exit {_code(by_name[who])}); the run was "
                f"stopped. Last lines of its output:\n{tail}"
            )
        if not running:
            return EXIT_OK, ""
        if sched is not None and sched.poll() == 0:
            ended_at = ended_at or now
            if now - ended_at > END_S:
                names = ", ".join(k.name for k in running)
                _stop_all(kids)
                return EXIT_FAILED, (
                    f"{names} did not finish within {END_S:.0f} s after the run ended:\n"
                    + by_name[running[0].name].tail()
                )
        if now > deadline:
            _stop_all(kids, first=("scheduler",))
            return EXIT_FAILED, f"run did not end within {timeout_s:.0f} s; stopped"
        time.sleep(0.02)


def _code(k: Child) -> str:
    rc = k.proc.returncode
    if rc is not None and rc < 0:
        return f"killed by signal {signal.Signals(-rc).name}"
    return str(rc)


def _stop_all(kids: list[Child], first: tuple[str, ...] = ()) -> list[str]:
    """SIGINT (in order: ``first``, then all), wait, then SIGKILL what is left; the names
    of those killed."""
    killed: list[str] = []
    order = [k for k in kids if k.name in first] + [k for k in kids if k.name not in first]
    for k in order:
        if k.proc is not None and k.proc.poll() is None:
            _signal(k, signal.SIGINT)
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
            log.error("%s did not stop within %g s of SIGINT; killing it", k.name, STOP_GRACE_S)
            killed.append(k.name)
            _signal(k, signal.SIGKILL)
            k.proc.wait(timeout=5)
    return killed


def _signal(k: Child, sig: int) -> None:
    """``sig`` to a node's process group, or to the node itself while it has none yet: a
    node just forked has not called ``setsid`` (a Ctrl-C during start-up found three such
    nodes, which then waited STOP_GRACE_S for a SIGINT that never reached them)."""
    try:
        os.killpg(k.proc.pid, sig)
    except ProcessLookupError:
        with contextlib.suppress(ProcessLookupError):
            os.kill(k.proc.pid, sig)


@contextlib.contextmanager
def _stop_signals_held():
    """SIGINT, SIGTERM and SIGHUP held back until the end of the block, then acted on as
    usual: a node being forked is then either not started or known, never an orphan the
    stop misses (it waited out its 60 s start-up), and the forkserver's reply is never cut
    (an EOFError traceback in the terminal). A handler that records, not a signal mask:
    a signal for the process may be delivered to any of its threads (Zenoh's), and Python
    then runs the handler on the main thread whatever its mask."""
    if threading.current_thread() is not threading.main_thread():
        yield  # a launch in a worker thread (a sweep task): signals never raise here
        return
    came: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    # a handler set outside Python (None) is left alone: it could not be put back
    old = {sig: h for sig in held if (h := signal.getsignal(sig)) is not None}
    for sig in old:
        signal.signal(sig, lambda signum, _frame: came.append(signum))
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if came:
            signal.raise_signal(came[0])  # to the handler just restored
