"""Faults, with real processes: every run ends in bounded time, says why, and keeps its record.

Each case runs ``ncs run scenarios/round-robin.toml`` as a subprocess (the launcher and its
eight processes) in client mode through an ``ncs router`` of this test, with a fixed run id,
so that an observer session of the test sees the ticks and every node's ``NodeStatus`` (with
its pid) and can hurt the run from outside:

* ``kill -9`` of a plant, a controller, the scheduler or the recorder mid-run, in lockstep
  and in real time (``--tick-period 0.02``);
* a flood of garbage bytes on the run's keys from a separate session;
* SIGINT and SIGTERM to the launcher.

In every case the launcher exits within :data:`END_BOUND_S` of the fault with a message that
names it, and the MCAP opens; it holds every tick the observer saw before the fault and the
recorder's count check passed (only a ``kill -9`` of the recorder may leave it truncated).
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
from ncs.launch.router import RouterProcess
from ncs.recording.reader import open_recording
from schemas import keys
from schemas.messages import (
    ChannelEvent,
    ChannelEventKind,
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
    """A session of the test on the run's keys: ticks seen, pids of the nodes."""

    session: object
    run_id: str
    ticks: list[int] = field(default_factory=list)
    pids: dict[str, int] = field(default_factory=dict)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_tick(self, sample) -> None:
        with contextlib.suppress(Exception):
            t = decode(Tick, sample.payload.to_bytes()).t
            with self.cond:
                self.ticks.append(t)
                self.cond.notify_all()

    def on_status(self, sample) -> None:
        with contextlib.suppress(Exception):
            st = decode(NodeStatus, sample.payload.to_bytes())
            with self.cond:
                self.pids[st.node] = st.pid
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
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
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
        subs = [
            s.declare_subscriber(keys.tick(run_id), obs.on_tick),
            s.declare_subscriber(keys.every_node(run_id), obs.on_status),
        ]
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
    run.obs.wait(
        lambda: (
            max(run.obs.ticks, default=-1) >= FAULT_AT_TICK[mode]
            and (need is None or need in run.obs.pids)
        ),
        START_TIMEOUT_S,
        f"tick {FAULT_AT_TICK[mode]}" + (f" and {need}'s pid" if need else ""),
    )
    return run.obs.last_tick()


def check_recording(run: Run, *, seen_up_to: int, truncated_ok: bool = False) -> dict:
    assert run.out.exists(), f"no recording {run.out}"
    rec = open_recording(run.out)  # raises if it is not MCAP at all
    if not truncated_ok:
        assert not rec.truncated, rec.warnings
    ticks = {
        decode(Tick, d).t
        for _tp, _s, _ns, d in rec.iter([keys.tick(run.run_id)], log_time_order=False)
    }
    if truncated_ok:  # a killed recorder: what it wrote is readable, the run's header first
        assert rec.metadata()["run"]["run_id"] == run.run_id
        return {"rec": rec, "ticks": ticks}
    missing = sorted(set(range(seen_up_to + 1)) - ticks)
    assert not missing, f"ticks seen on the bus before the fault but not recorded: {missing[:10]}"
    meta = rec.metadata()["recorder"]
    assert meta["count_check"] == "ok", meta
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
    got = check_recording(run, seen_up_to=t_fault, truncated_ok=node == "recorder")
    assert took < END_BOUND_S
    if node != "recorder":
        # the recording names the dead node too: the scheduler's RunStop says it vanished
        # (when the scheduler saw it before the launcher stopped the run), and the recorder
        # lists it among the nodes that sent no final status
        stops = [
            decode(RunStop, d).detail
            for _tp, _s, _ns, d in got["rec"].iter([keys.run_stop(run_id)], log_time_order=False)
        ]
        without_final = got["meta"]["nodes_without_final_status"].split(",")
        assert node in without_final or any(f"node {node} disappeared" in d for d in stops), (
            without_final,
            stops,
        )


# ----------------------------------------------------------------------------- garbage


def test_garbage_flood_on_the_run_keys_is_rejected_and_recorded(router, tmp_path) -> None:
    """Garbage on every kind of key while a lockstep run goes on: it still equals simulate."""
    run_id = "garbage"
    targets = [
        keys.tick(run_id),
        keys.apply(run_id),
        keys.channel_event(run_id),
        keys.measurement(run_id, "loop-a"),
        keys.reply(run_id, "loop-b"),
        keys.state(run_id, "loop-c"),
        keys.node_status(run_id, "plant/loop-a"),
        keys.run_start(run_id),
        keys.run_stop(run_id),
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

        run.obs.wait(lambda: bool(run.obs.ticks), START_TIMEOUT_S, "the first tick")
        t = threading.Thread(target=flood, daemon=True)
        t.start()
        run.obs.wait(lambda: max(run.obs.ticks) >= 60, START_TIMEOUT_S, "tick 60")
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
        for _tp, _s, _ns, d in rec.iter([keys.channel_event(run_id)], log_time_order=False)
    ]
    assert any(e.kind == ChannelEventKind.PROTOCOL_ERROR for e in events)
    # and none of it changed the closed loop: the first 60 ticks are those of simulate
    assert _states_csv(run.out, 60) == _simulate_csv(tmp_path, 60)


def _states_csv(recording: Path, ticks: int) -> list[str]:
    from ncs.commands.export import cmd_export

    dest = recording.with_suffix(".csv")
    cmd_export(argparse.Namespace(recording=recording, csv=str(dest)))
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


# ------------------------------------------------------------------ a recorder behind at the end


def _child(name: str, code: str):
    from ncs.launch.plan import Child

    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    return Child(name=name, argv=[], proc=proc)


@pytest.mark.parametrize("writes", [True, False])
def test_launcher_waits_for_a_recorder_that_is_still_writing(tmp_path, monkeypatch, writes):
    """After the scheduler ends, a recorder still catching up (its file growing) is waited
    for past the idle limit; one whose file stopped growing is stopped after it. Real child
    processes stand in for the scheduler and the recorder; the limit is cut to 1 s."""
    from ncs.launch import launcher

    monkeypatch.setattr(launcher, "RECORDER_IDLE_S", 1.0)
    out = tmp_path / "run.mcap"
    out.write_bytes(b"")
    body = "f.write(b'x' * 100); f.flush(); " if writes else ""
    rec = _child(
        "recorder",
        f"import time\nwith open({str(out)!r}, 'ab') as f:\n"
        f"    for _ in range(12):\n        {body}time.sleep(0.25)",
    )  # about 3 s, three times the idle limit
    kids = [_child("scheduler", "pass"), rec]
    t0 = time.monotonic()
    rc, message = launcher._supervise(kids, timeout_s=60, out=out)
    took = time.monotonic() - t0
    if writes:
        assert (rc, message) == (0, "") and took >= 2.5
        assert out.stat().st_size == 1200
    else:
        assert rc == 1 and "recorder did not finish" in message and took < 2.9
        assert rec.proc.returncode is not None  # stopped, not left running
