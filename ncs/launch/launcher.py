"""Running a scenario as separate processes over Zenoh, recorded to MCAP (``ncs run``).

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

import logging
import os
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from bus.net import NetConfig, free_port, open_session
from ncs.launch.plan import Child, plan
from ncs.progress import progress
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ConfigError
from schemas.messages import Tick, decode

log = logging.getLogger(__name__)

STOP_GRACE_S = 10.0
RECORDER_IDLE_S = STOP_GRACE_S + 5  # after the run: the recorder's file may not grow this long
RECORDER_DRAIN_MAX_S = 300.0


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
    show_progress: bool = False,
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
    bar = progress(ticks, "ncs run", disabled=not show_progress)

    def on_tick(sample) -> None:
        try:
            t = decode(Tick, sample.payload.to_bytes()).t
        except Exception:  # noqa: BLE001 - a garbled tick is the recorder's business
            return
        if ticks_seen[0] < 0:
            first_tick[0] = time.monotonic()
        ticks_seen[0] = max(ticks_seen[0], t)
        if bar is not None:
            bar.set(t + 1)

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
