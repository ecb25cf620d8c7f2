"""Real time with real processes: a burst of misses does not cascade (issue 17).

A real-time run of one loop (spec §6's perturbed plant, Algorithm 2, every tick granted) over
Zenoh; the test's own session joins the launcher's hub and watches the plant's measurements
on the bus. When the loop reaches tick :data:`STALL_AT` the controller process is stopped
(SIGSTOP) and resumed (SIGCONT) once the plant has measured :data:`STALL_TICKS` more ticks:
a controller stalled for that many ticks, with the bus and the clock going on. The length
of the burst is what the test observes, not a sleep.

What must hold, from the recording:

* until the first deadline miss, the run is the in-process run (``ncs simulate``), state
  for state;
* after the burst the controller answers the newest measurement and skips the backlog
  (``SKIPPED_MEASUREMENT`` covering ticks of the burst), instead of working through it;
* ``V(x(t))`` returns under its pre-burst level (the largest ``V`` of the
  :data:`BEFORE` ticks before the burst) within ``R = M (ceil(ln(V_peak / V_pre) / ln(1 / c))
  + 2)`` ticks of the burst's end: the contraction ``V(x(t_block + M)) <= c V(x(t_block))``
  that Algorithm 2 enforces (spec §4), from the first block after the burst, needs that many
  blocks to bring the peak back, plus one block for the backlog and one for the block under
  way at the burst's end. A cascade (late replies making the state grow, making solves
  fail, ...) never returns.
"""

from __future__ import annotations

import math
import os
import re
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
from busutil import bus_run_beside, messages

from bus.net import NetConfig, free_port, open_session
from ncs.inprocess import simulate
from schemas import keys
from schemas import scenario as sc
from schemas.foxglove import Log as FoxgloveLog
from schemas.messages import ChannelEventKind, Measurement, NodeStatus, decode

pytestmark = pytest.mark.integration

STALL_AT = 200  # the tick whose measurement stops the controller
STALL_TICKS = 20  # the ticks the plant measures while the controller is stopped
BEFORE = 40  # the pre-burst level is the largest V over this many ticks
PERIOD_S = 0.01
ROOT_SOAK = Path(__file__).resolve().parents[1] / "scenarios" / "soak.toml"
GRANT = re.compile(r"to the grant at t=(\d+)")
TICKS = 600

SCENARIO = """
[run]
ticks = {ticks}
seed = 5
mode = "realtime"
tick_period_s = {period}

[channel]
schedule = "all"

[[loops]]
name = "a"
model = "reference"
plant = "reference-perturbed"
x0 = [-1.0, 1.0, 1.0]
P = [[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]]
c = 0.9
algorithm = 2
M = 6
"""


class Staller:
    """Watches the bus; stops the controller at STALL_AT, resumes it STALL_TICKS later."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.pid: int | None = None
        self.stopped_at: int | None = None  # the tick whose measurement stopped it
        self.resumed_at: int | None = None
        self.lock = threading.Lock()

    def on_status(self, sample) -> None:
        st = decode(NodeStatus, sample.payload.to_bytes())
        if st.node == "controller/a" and st.pid:
            self.pid = st.pid

    def on_measurement(self, sample) -> None:
        t = decode(Measurement, sample.payload.to_bytes()).t
        with self.lock:
            if self.pid is None:
                return
            if self.stopped_at is None and t >= STALL_AT:
                os.kill(self.pid, signal.SIGSTOP)
                self.stopped_at = t
            elif self.resumed_at is None and self.stopped_at is not None:
                if t >= self.stopped_at + STALL_TICKS:
                    os.kill(self.pid, signal.SIGCONT)
                    self.resumed_at = t

    def resume(self) -> None:  # whatever happened: never leave a stopped process behind
        with self.lock:
            if self.pid is not None and self.stopped_at is not None and self.resumed_at is None:
                os.kill(self.pid, signal.SIGCONT)


def test_a_stalled_controller_does_not_make_misses_cascade(tmp_path: Path) -> None:
    path = tmp_path / "stall.toml"
    path.write_text(SCENARIO.format(ticks=TICKS, period=PERIOD_S))
    scenario = sc.load(path)
    run_id, port = keys.new_run_id(), free_port()
    staller = Staller(run_id)
    login: list[str] = []  # the run's credentials: the test watches as one of its own

    def watch(done: threading.Event) -> None:
        while not login and not done.is_set():
            done.wait(0.01)
        net = NetConfig(connect=(f"tcp/127.0.0.1:{port}",), credentials=login[0] if login else None)
        while not done.is_set():
            try:
                session = open_session(net)
                break
            except Exception:  # noqa: BLE001 - the hub is not listening yet
                done.wait(0.05)
        else:
            return
        with session:
            subs = [
                session.declare_subscriber(keys.every_node(run_id), staller.on_status),
                session.declare_subscriber(keys.measurement(run_id, "a"), staller.on_measurement),
            ]
            done.wait()
            for s in subs:
                s.undeclare()

    try:
        rep = bus_run_beside(
            watch, scenario, tmp_path / "stall.mcap", run_id=run_id, port=port, timeout_s=120,
            on_start=lambda _kids, logdir: login.append(str(logdir / "auth" / "credentials.json")),
        )  # fmt: skip
    finally:
        staller.resume()
    assert rep.returncode == 0, rep.message
    b0, b1 = staller.stopped_at, staller.resumed_at
    assert b0 is not None and b1 is not None, "the controller was never stopped and resumed"

    states = sorted((m for _, m in messages(rep.out, "/loop/a/state")), key=lambda s: s.t)
    assert [s.t for s in states] == list(range(TICKS))
    v = np.array([s.v for s in states])
    assert np.isfinite(v).all()
    v_pre = float(v[b0 - BEFORE : b0].max())
    v_peak = float(v[b0 : b1 + 1].max())
    lp = scenario.loops[0]
    blocks = max(0, math.ceil(math.log(v_peak / v_pre) / math.log(1 / lp.c)))
    R = lp.M * (blocks + 2)
    back = next((t for t in range(b1, TICKS) if v[t] <= v_pre), None)
    assert back is not None and back <= b1 + R, (b0, b1, v_pre, v_peak, R, back)

    events = [m for _, m in messages(rep.out, "/channel/event")]
    skipped = {t for e in events if e.kind == ChannelEventKind.SKIPPED_MEASUREMENT for t in e.ticks}
    assert skipped & set(range(b0, b1 + 1)), "the backlog of the burst was not skipped"
    misses = [e for e in events if e.kind == ChannelEventKind.DEADLINE_MISS]
    assert misses, "a stalled controller made no deadline miss?"
    # until the first miss the real-time run is the in-process one, state for state
    first_miss = min(int(GRANT.search(e.detail).group(1)) for e in misses)
    ref = simulate(scenario).loops["a"].states
    for s in states[: min(first_miss, b0)]:  # u(first_miss) is already the fallback
        assert s.x == ref[s.t].x and s.u == ref[s.t].u, s
    print(
        f"burst t={b0}..{b1}: V_pre {v_pre:.3g}, V_peak {v_peak:.3g}, bound R = {R} ticks, "
        f"back under V_pre at t={back} ({back - b1} ticks after); "
        f"{len(misses)} misses, {len(skipped)} measurements skipped"
    )


def _sample_nodes(read, kids: list, seen: dict[str, set[int]], done: threading.Event) -> None:
    """``read(pid)`` of each node process of the run (``kids``, as they start) into
    ``seen[name]``, over and over until the run has ended."""
    while not done.is_set():
        for k in kids:
            if k.proc is not None and k.proc.poll() is None:
                try:
                    seen.setdefault(k.name, set()).add(read(k.proc.pid))
                except OSError:  # it has just ended
                    continue
        done.wait(0.005)


def _timer_slack(pid: int) -> int:  # its main thread's
    return int(Path(f"/proc/{pid}/timerslack_ns").read_text())


@pytest.mark.skipif(not Path("/proc/self/timerslack_ns").exists(), reason="Linux only")
@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_a_real_time_node_waits_with_a_timer_slack_of_a_microsecond(tmp_path: Path, mode) -> None:
    """The kernel lets a timed wait end up to 50 us late (its default timer slack); a
    real-time node's waits end on the tick (bus.realtime.precise_timeouts). Lockstep keeps the
    default. Each node's slack is read while the run goes on, from its start to its end.

    And no real-time node imports a module once it has joined: the scheduler's first reply
    imported numpy.random (17 ms inside tick 1 or 2; the first ticks' deliveries went out
    late and the plants' samples waited for them). A node logs, and so records, what it
    imported during the run."""
    from bus.realtime import TIMER_SLACK_NS

    default = int(Path("/proc/self/timerslack_ns").read_text())
    text = SCENARIO.format(ticks=100, period=PERIOD_S)
    scenario = sc.with_settings(sc.loads(text), {"run.mode": mode})
    kids: list = []
    seen: dict[str, set[int]] = {}
    rep = bus_run_beside(
        lambda done: _sample_nodes(_timer_slack, kids, seen, done),
        scenario,
        tmp_path / "slack.mcap",
        on_start=lambda ks, _logdir: kids.extend(ks),
    )
    assert rep.returncode == 0, rep.message
    assert set(seen) == {"scheduler", "plant/a", "controller/a", "recorder"}, seen
    for name, values in seen.items():
        if mode == "realtime":  # the forkserver's slack until it is set, then ours
            assert TIMER_SLACK_NS in values and values <= {default, TIMER_SLACK_NS}, (name, seen)
        else:
            assert values == {default}, (name, seen)
    lines = [m.message for _, m in messages(rep.out) if isinstance(m, FoxgloveLog)]
    assert any("READY" in line for line in lines)  # the nodes' log lines are in the file
    assert not [line for line in lines if "imported during the run" in line]


def _fifo_allowed(priority: int) -> bool:
    from bus.realtime import check_fifo
    from schemas.errors import ConfigError

    try:
        check_fifo(priority)
    except ConfigError:
        return False
    return True


@pytest.mark.skipif(not _fifo_allowed(1), reason="this process may not use SCHED_FIFO")
def test_rt_priority_runs_the_control_nodes_under_sched_fifo(tmp_path: Path) -> None:
    """--rt-priority N: the plant, controller and scheduler run under SCHED_FIFO (each sets
    it at its start, before its session's threads exist); the recorder stays a normal
    process. Each node's policy is read while the run goes on."""
    scenario = sc.loads(SCENARIO.format(ticks=100, period=PERIOD_S))
    kids: list = []
    seen: dict[str, set[int]] = {}
    rep = bus_run_beside(
        lambda done: _sample_nodes(os.sched_getscheduler, kids, seen, done),
        scenario,
        tmp_path / "fifo.mcap",
        on_start=lambda ks, _logdir: kids.extend(ks),
        rt_priority=1,
    )
    assert rep.returncode == 0, rep.message
    assert set(seen) == {"scheduler", "plant/a", "controller/a", "recorder"}, seen
    for name in ("scheduler", "plant/a", "controller/a"):  # the forkserver's, then FIFO
        assert os.SCHED_FIFO in seen[name], (name, seen)
    assert seen["recorder"] == {os.SCHED_OTHER}, seen


def _without_fifo() -> list[str] | None:
    """A command prefix under which SCHED_FIFO at priority 10 is not allowed: none if it is
    not allowed here anyway, setpriv dropping CAP_SYS_NICE if we have it (and no
    RLIMIT_RTPRIO of 10); None if neither can be had."""
    import resource
    import shutil

    if not _fifo_allowed(10):
        return []
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if shutil.which("setpriv") and soft != resource.RLIM_INFINITY and soft < 10:
        return ["setpriv", "--bounding-set", "-sys_nice"]
    return None


@pytest.mark.skipif(_without_fifo() is None, reason="no way to run without SCHED_FIFO here")
def test_rt_priority_where_it_is_not_allowed_fails_before_anything_starts(tmp_path) -> None:
    import subprocess
    import sys

    out = tmp_path / "x.mcap"
    r = subprocess.run(
        [*_without_fifo(), sys.executable, "-m", "ncs.cli", "run", str(ROOT_SOAK), "--mode",
         "realtime", "--ticks", "10", "--rt-priority", "10", "--out", str(out)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "--rt-priority 10: this process may not use SCHED_FIFO" in r.stderr, r.stderr
    assert "ulimit -r" in r.stderr and not out.exists()
    assert "processes" not in r.stdout + r.stderr  # no first line: nothing was started


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--mode", "lockstep", "--rt-priority", "5"], "--rt-priority is for real-time runs"),
        (["--mode", "realtime", "--rt-priority", "0"], "--rt-priority 0: SCHED_FIFO takes 1..99"),
    ],
)
def test_rt_priority_out_of_place_is_a_usage_error(tmp_path, capsys, argv, says) -> None:
    from ncs import cli

    out = tmp_path / "x.mcap"
    assert cli.main(["run", str(ROOT_SOAK), "--ticks", "5", "--out", str(out), *argv]) == 2
    assert says in capsys.readouterr().err
    assert not out.exists()
