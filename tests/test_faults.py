"""Faults, with real processes: every run ends in bounded time, says why, and keeps its record.

Each case runs ``ncs run scenarios/round-robin.toml`` as a subprocess (the launcher and its
eight processes) in client mode through an ``ncs router`` of this test, with a fixed run id,
so that an observer session of the test sees the scheduler's heartbeat (the tick every loop
has reached) and every node's ``NodeStatus`` (with its pid) and can hurt the run from outside:

* ``kill -9`` of a plant, a controller, the scheduler or the recorder mid-run, in lockstep
  and in real time (``--tick-period 0.02``);
* a flood of garbage bytes on the run's keys from a separate session;
* SIGINT and SIGTERM to the launcher.

In every case the launcher exits within :data:`END_BOUND_S` of the fault (a bound for a hang,
not a timing: the times are in bench/README.md, ``python -m bench faults``) with a message
that names it, and the MCAP opens; it holds every tick the observer saw before the fault, and
every node that was not killed left on its own, its final status recorded and its messages
all there (only a ``kill -9`` of the recorder may leave the file truncated).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from bus.net import NetConfig, free_port, open_session
from ncs.launch.router_process import RouterProcess
from recording.reader import open_recording
from schemas import keys
from schemas.messages import (
    ChannelEvent,
    ChannelEventKind,
    NodeState,
    NodeStatus,
    RunStop,
    Tick,
    decode,
)

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "round-robin.toml"
START_TIMEOUT_S = 60.0  # launcher start to the tick the fault waits for
END_BOUND_S = 30.0  # fault to launcher exit
FAULT_AT_TICK = {"lockstep": 30, "realtime": 40}
LONG_RUN_TICKS = {"lockstep": 100_000, "realtime": 5_000}  # never reached: the fault comes


@pytest.fixture(scope="module")
def router():
    with RouterProcess([f"tcp/127.0.0.1:{free_port()}"], cwd=ROOT) as r:
        yield r


@dataclass
class Observer:
    """A session of the test on the run's keys: the ticks the scheduler's heartbeat reported,
    pids of the nodes."""

    session: object
    run_id: str
    ticks: list[int] = field(default_factory=list)
    pids: dict[str, int] = field(default_factory=dict)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_status(self, sample) -> None:
        with contextlib.suppress(Exception):
            st = decode(NodeStatus, sample.payload.to_bytes())
            with self.cond:
                self.pids[st.node] = st.pid
                if st.node == "scheduler" and st.state == NodeState.RUNNING:
                    self.ticks.append(st.tick)
                self.cond.notify_all()

    def wait(self, pred, timeout: float, what: str) -> None:
        with self.cond:
            if not self.cond.wait_for(pred, timeout):
                raise AssertionError(
                    f"timed out after {timeout:.0f} s waiting for {what} "
                    f"(ticks seen: {self.ticks[-1:] or 'none'}, "
                    f"nodes: {sorted(self.pids)})"
                )

    def last_tick(self) -> int:
        with self.cond:
            return max(self.ticks, default=-1)


@dataclass
class Run:
    proc: subprocess.Popen
    out: Path
    run_id: str
    obs: Observer
    stderr: str = ""
    stdout: str = ""

    def wait_end(self, timeout: float) -> float:
        """Wait for the launcher; seconds it took. Fails (after killing it) if it hangs."""
        t0 = time.monotonic()
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.stdout, self.stderr = self.proc.communicate(timeout=10)
            raise AssertionError(
                f"ncs run did not end within {timeout:.0f} s of the fault:\n{self.stderr[-2000:]}"
            ) from None
        return time.monotonic() - t0


def _is_ours(pid: int, run_id: str) -> bool:
    try:  # arguments NUL-separated, or one title (setproctitle: a forked node's command line)
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").split()
    except OSError:
        return False
    return run_id.encode() in cmdline


def _kill_leftovers(run: Run) -> list[str]:
    """SIGKILL every node of the run still alive (checked by its command line); their names."""
    left = []
    for node, pid in run.obs.pids.items():
        if pid > 0 and _is_ours(pid, run.run_id):
            left.append(node)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    return left


@contextlib.contextmanager
def a_run(router: RouterProcess, tmp_path: Path, *, run_id: str, mode: str):
    out = tmp_path / f"{run_id}.mcap"
    with open_session(NetConfig(connect=(router.endpoint,), listen=(), mode="client")) as s:
        obs = Observer(s, run_id)
        subs = [s.declare_subscriber(keys.every_node(run_id), obs.on_status)]
        argv = [
            sys.executable,
            "-m",
            "ncs.cli",
            "run",
            str(SCENARIO),
            "--out",
            str(out),
            "--connect",
            router.endpoint,
            "--run-id",
            run_id,
            "--mode",
            mode,
            "--ticks",
            str(LONG_RUN_TICKS[mode]),
            "--no-progress",
            "--timeout",
            "300",
        ]
        if mode == "realtime":
            argv += ["--tick-period", "0.02"]
        proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.DEVNULL,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        run = Run(proc, out, run_id, obs)
        try:
            yield run
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate(timeout=10)
            left = _kill_leftovers(run)
            for sub in subs:
                sub.undeclare()
        assert not left, f"processes of the run still alive after the launcher ended: {left}"


def wait_for_fault_point(run: Run, mode: str, need: str | None = None) -> int:
    try:
        run.obs.wait(
            lambda: (
                max(run.obs.ticks, default=-1) >= FAULT_AT_TICK[mode]
                and (need is None or need in run.obs.pids)
            ),
            START_TIMEOUT_S,
            f"tick {FAULT_AT_TICK[mode]}" + (f" and {need}'s pid" if need else ""),
        )
    except AssertionError as exc:  # what the launcher said, to tell its failure from ours
        running = run.proc.poll() is None
        if running:
            run.proc.kill()
        _, err = run.proc.communicate(timeout=10)
        state = "was still running (killed now)" if running else f"exited {run.proc.returncode}"
        raise AssertionError(f"{exc}; ncs run {state}, its stderr:\n{err[-3000:]}") from None
    return run.obs.last_tick()


def check_recording(
    run: Run, *, seen_up_to: int, truncated_ok: bool = False, killed: str | None = None
) -> dict:
    assert run.out.exists(), f"no recording {run.out}"
    rec = open_recording(run.out)  # raises if it is not MCAP at all
    if not truncated_ok:
        assert not rec.truncated, rec.warnings
    ticks = {
        decode(Tick, d).t
        for _tp, _s, _ns, d in rec.iter([keys.topic(keys.tick(run.run_id))], log_time_order=False)
    }
    if truncated_ok:  # a killed recorder: what it wrote is readable, the run's header first
        assert rec.metadata()["run"]["run_id"] == run.run_id
        return {"rec": rec, "ticks": ticks}
    missing = sorted(set(range(seen_up_to + 1)) - ticks)
    assert not missing, f"ticks seen on the bus before the fault but not recorded: {missing[:10]}"
    meta = rec.metadata()["recorder"]
    assert meta["missing"] == "", meta  # nothing of any node that reported is short
    if killed is None:
        assert meta["count_check"] == "ok", meta
    else:  # the killed node's own count is lost with it: the recording says so
        assert meta["count_check"] == "incomplete", meta
        assert meta["nodes_without_final_status"] == killed, meta
    return {"rec": rec, "ticks": ticks, "meta": meta}


# ----------------------------------------------------------------------------- kill -9

NODES = ["plant/loop-a", "controller/loop-b", "scheduler", "recorder"]


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("node", NODES)
def test_kill_9_of_a_node_ends_the_run_with_its_name(router, tmp_path, node, mode) -> None:
    run_id = f"kill-{node.replace('/', '-')}-{mode}"
    with a_run(router, tmp_path, run_id=run_id, mode=mode) as run:
        t_fault = wait_for_fault_point(run, mode, need=node)
        pid = run.obs.pids[node]
        assert _is_ours(pid, run_id), f"pid {pid} of {node} is not a process of this run"
        os.kill(pid, signal.SIGKILL)
        took = run.wait_end(END_BOUND_S)
    assert run.proc.returncode == 1, (run.proc.returncode, run.stderr[-2000:])
    assert re.search(
        rf"process {re.escape(node)} failed \(exit killed by signal SIGKILL\)", run.stderr
    ), run.stderr[-2000:]
    got = check_recording(run, seen_up_to=t_fault, truncated_ok=node == "recorder", killed=node)
    assert took < END_BOUND_S
    # incomplete by its recorder's check (or cut short with the recorder): no export of it
    # passes for the whole run; --partial exports what is there
    dest = tmp_path / "states.csv"
    assert _export(run.out, dest) == 1 and not dest.exists()
    assert _export(run.out, dest, "--partial") == 0 and dest.stat().st_size > 0
    if node != "recorder":
        # every other node left on its own, its final status recorded (not killed by the
        # launcher), and the RunStop names the dead node when the scheduler saw it go
        finals = {
            st.node: st
            for _tp, _s, _ns, d in got["rec"].iter(log_time_order=False)
            if _tp.startswith("/node/")
            for st in [decode(NodeStatus, d)]
            if st.state in (NodeState.DONE, NodeState.FAILED)
        }
        others = set(run.obs.pids) - {node}
        assert others <= set(finals), sorted(others - set(finals))
        stops = [
            decode(RunStop, d).detail
            for _tp, _s, _ns, d in got["rec"].iter(
                [keys.topic(keys.run_stop(run_id))], log_time_order=False
            )
        ]
        if node != "scheduler":
            assert stops and f"node {node} vanished" in stops[0], stops


# ----------------------------------------------------------------------------- garbage


def test_garbage_flood_on_the_run_keys_is_rejected_and_recorded(router, tmp_path) -> None:
    """Garbage on every kind of key while a lockstep run goes on: it still equals simulate."""
    run_id = "garbage"
    targets = [
        keys.advance(run_id, "loop-a"),
        keys.measurement(run_id, "loop-a"),
        keys.reply(run_id, "loop-b"),
        keys.run_stop(run_id),
        keys.record(run_id, "plant/loop-a"),
        keys.ack(run_id, "plant/loop-c"),
        keys.batch(run_id, "advance", "scheduler"),
        keys.batch(run_id, "reply", "controller/loop-b"),
        keys.node_status(run_id, "plant/loop-a"),
        f"ncs/{run_id}/no/such/key",
    ]
    stop = threading.Event()
    sent = [0]
    with (
        open_session(NetConfig(connect=(router.endpoint,), listen=(), mode="client")) as evil,
        a_run(router, tmp_path, run_id=run_id, mode="lockstep") as run,
    ):

        def flood() -> None:
            # 0xff: field 31 with wire type 7, which no protobuf message can start with
            while not stop.is_set() and sent[0] < 20_000:
                for k in targets:
                    evil.put(k, b"\xff" + os.urandom(24))
                    sent[0] += 1
                time.sleep(0.001)

        run.obs.wait(lambda: bool(run.obs.ticks), START_TIMEOUT_S, "the first heartbeat")
        t = threading.Thread(target=flood, daemon=True)
        t.start()
        try:
            run.obs.wait(lambda: max(run.obs.ticks) >= 60, START_TIMEOUT_S, "tick 60")
        finally:  # a failed wait must not leave the flood running into the next tests
            stop.set()
            t.join(10)
        # the run goes on after the flood; interrupt it to finish (SIGINT, as Ctrl-C)
        run.proc.send_signal(signal.SIGINT)
        run.wait_end(END_BOUND_S)
    assert sent[0] > 500
    assert run.proc.returncode == 130, run.stderr[-2000:]
    assert "interrupted (Ctrl-C): run stopped, recording finalised" in run.stderr
    got = check_recording(run, seen_up_to=60)
    rec = got["rec"]
    counts = rec.summary_counts()
    invalid = sum(n for tp, n in counts.items() if tp.endswith("/_invalid"))
    assert invalid > 0, counts
    assert int(got["meta"]["invalid"]) == invalid
    events = [
        decode(ChannelEvent, d)
        for _tp, _s, _ns, d in rec.iter(
            [keys.topic(keys.channel_event(run_id))], log_time_order=False
        )
    ]
    assert any(e.kind == ChannelEventKind.PROTOCOL_ERROR for e in events)
    # and none of it changed the closed loop: the first 60 ticks are those of simulate
    assert _states_csv(run.out, 60) == _simulate_csv(tmp_path, 60)


def _export(recording: Path, dest: Path, *extra: str) -> int:
    from ncs import cli

    with contextlib.redirect_stderr(io.StringIO()):
        return cli.main(["export", str(recording), "--csv", str(dest), *extra])


def _states_csv(recording: Path, ticks: int) -> list[str]:
    from ncs.commands.export import cmd_export

    dest = recording.with_suffix(".csv")
    cmd_export(argparse.Namespace(recording=recording, csv=str(dest), partial=False))
    lines = dest.read_text().splitlines()
    return [lines[0]] + [ln for ln in lines[1:] if int(ln.split(",")[1]) < ticks]


def _simulate_csv(tmp_path: Path, ticks: int) -> list[str]:
    from ncs.commands.simulate import cmd_simulate

    dest = tmp_path / "simulate.csv"
    with contextlib.redirect_stdout(io.StringIO()):
        cmd_simulate(
            argparse.Namespace(
                scenario=SCENARIO,
                ticks=ticks,
                csv=str(dest),
                out=None,
                loops=None,
                solver="sqp",
                no_progress=True,
            )
        )
    return dest.read_text().splitlines()


# ----------------------------------------------------------------------------- signals


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_sigint_to_the_launcher_stops_the_run_and_finalises(router, tmp_path, mode) -> None:
    with a_run(router, tmp_path, run_id=f"sigint-{mode}", mode=mode) as run:
        t_fault = wait_for_fault_point(run, mode, need="scheduler")
        run.proc.send_signal(signal.SIGINT)
        run.wait_end(END_BOUND_S)
    assert run.proc.returncode == 130, run.stderr[-2000:]
    assert "interrupted (Ctrl-C): run stopped, recording finalised" in run.stderr
    got = check_recording(run, seen_up_to=t_fault)
    assert got["rec"].metadata()["recorder"]["stop_reason"] == "interrupted"


def _launcher_handles_sigterm() -> bool:
    """Whether `ncs run` installs a SIGTERM handler (it had none when this was written)."""
    import inspect

    from ncs.commands import run

    return "SIGTERM" in inspect.getsource(run)


@pytest.mark.xfail(
    not _launcher_handles_sigterm(),
    strict=True,
    reason="ncs run has no SIGTERM handler: the launcher dies at once, "
    "its children (own sessions) run on without it and nothing says why (bug "
    "reported with a patch)",
)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_sigterm_to_the_launcher_stops_the_run_and_finalises(router, tmp_path, mode) -> None:
    with a_run(router, tmp_path, run_id=f"sigterm-{mode}", mode=mode) as run:
        t_fault = wait_for_fault_point(run, mode, need="scheduler")
        run.proc.send_signal(signal.SIGTERM)
        run.wait_end(END_BOUND_S)
        assert run.proc.returncode in (130, 143), (run.proc.returncode, run.stderr[-2000:])
        assert re.search(r"ncs run: .*(SIGTERM|terminated|interrupted)", run.stderr), run.stderr[
            -2000:
        ]
        # the children must be gone with it, not run on
        deadline = time.monotonic() + END_BOUND_S
        while time.monotonic() < deadline and any(
            _is_ours(p, run.run_id) for p in run.obs.pids.values()
        ):
            time.sleep(0.1)
        alive = [n for n, p in run.obs.pids.items() if _is_ours(p, run.run_id)]
        assert not alive, f"still running after the launcher got SIGTERM: {alive}"
    check_recording(run, seen_up_to=t_fault)


# ------------------------------------------------------------------ a node ending late


def _child(name: str, code: str):
    from ncs.launch.plan import Child

    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    return Child(name=name, argv=[], proc=proc)


@pytest.mark.parametrize("finishes", [True, False])
def test_after_the_run_a_node_that_does_not_finish_is_stopped(tmp_path, monkeypatch, finishes):
    """After the scheduler ends, the others get END_S to finish on their own (the recorder
    writing what it received); one that does not is stopped and named. Real child processes
    stand in for the scheduler and the recorder; the limit is cut to 1 s."""
    from ncs.launch import launcher

    monkeypatch.setattr(launcher, "END_S", 1.0)
    rec = _child(
        "recorder", "import time; time.sleep(0.5)" if finishes else "import time; time.sleep(60)"
    )
    kids = [_child("scheduler", "pass"), rec]
    rc, message = launcher._supervise(kids, timeout_s=60, out=tmp_path / "x.mcap")
    if finishes:
        assert (rc, message) == (0, "")
    else:
        assert rc == 1 and "recorder did not finish within 1 s" in message
        assert rec.proc.returncode is not None  # stopped, not left running


def test_sigint_ends_a_node_that_waits_for_the_others(tmp_path) -> None:
    """A plant alone waits for the run's other nodes (the join barrier); SIGINT ends it at
    once with exit 130, whatever it waits for."""
    port = free_port()
    with open_session(NetConfig(listen=(f"tcp/127.0.0.1:{port}",))) as s:
        obs = Observer(s, "lonely")
        sub = s.declare_subscriber(keys.every_node("lonely"), obs.on_status)
        proc = subprocess.Popen(
            [sys.executable, "-m", "plant_node", "--scenario", str(SCENARIO),
             "--run-id", "lonely", "--loops", "loop-a", "--connect", f"tcp/127.0.0.1:{port}"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            # it is up (its liveliness token is out) and waiting for the others
            token = keys.liveliness("lonely", "plant/loop-a")
            deadline = time.monotonic() + START_TIMEOUT_S
            while not list(s.liveliness().get(token, timeout=1.0)):
                assert time.monotonic() < deadline and proc.poll() is None, "plant not up"
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=END_BOUND_S)
        finally:
            if proc.poll() is None:
                proc.kill()
            sub.undeclare()
    assert proc.returncode == 130, out


def test_a_node_that_ignores_sigint_is_killed_and_named(monkeypatch) -> None:
    """The launcher's stop: SIGINT, then SIGKILL after the grace, and it says whom it killed
    (so that an interrupted run never claims a recording finalised that was cut short)."""
    from types import SimpleNamespace

    from ncs.launch import launcher

    monkeypatch.setattr(launcher, "STOP_GRACE_S", 0.5)
    code = (
        "import signal, time; signal.signal(signal.SIGINT, {}); "
        "print('up', flush=True); time.sleep(60)"
    )
    kids = []
    for name, handler in (("stubborn", "signal.SIG_IGN"), ("polite", "signal.default_int_handler")):
        proc = subprocess.Popen(
            [sys.executable, "-c", code.format(handler)],
            stdout=subprocess.PIPE,
            start_new_session=True,  # a process group of its own, as the launcher's children
            text=True,
        )
        assert proc.stdout.readline() == "up\n"  # its handler is in place
        kids.append(SimpleNamespace(name=name, proc=proc))
    try:
        assert launcher._stop_all(kids) == ["stubborn"]
    finally:
        for k in kids:
            k.proc.stdout.close()
    assert kids[0].proc.returncode == -signal.SIGKILL
    assert kids[1].proc.returncode != -signal.SIGKILL
