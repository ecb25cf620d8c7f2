"""Nothing lost, nothing crashes (issue 12): what a user meets when input is bad.

* a message is valid per key in its run, not per byte (``schemas.validate``): random bytes,
  an empty payload, a valid message of another loop are protocol errors, never acted on;
* stray messages on a real run's keys are counted and kept raw, and the run is unchanged;
* bad scenario files are reported at once, with file and key, before anything starts;
* no display: ``ncs view`` fails at once naming the alternatives, ``ncs run --rerun``
  records and says the live view was not shown;
* node logs: where they are is printed; they are removed after a run that succeeded
  unless ``--keep-logs``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
from busutil import ROOT, bus_run_beside, export_csv, simulate_csv
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.net import NetConfig, free_port, open_session
from recording.reader import open_recording
from schemas import keys
from schemas import messages as m
from schemas import scenario as sc
from schemas.errors import ProtocolError
from schemas.validate import RunContext, decode_for, loop_hosts

RR = ROOT / "scenarios" / "round-robin.toml"
RUN = "r20261216000000-abcdef"
SCEN = sc.with_settings(sc.load(RR), {"run.ticks": 60})
CTX = RunContext.of(SCEN, run_id=RUN)
RECEIVED = [  # every key a node of the run receives on
    keys.advance(RUN, "loop-a"),
    keys.measurement(RUN, "loop-b"),
    keys.reply(RUN, "loop-c"),
    keys.run_start(RUN),
    keys.run_stop(RUN),
    keys.node_status(RUN, "plant/loop-a"),
    keys.record(RUN, "plant/loop-a"),
    keys.ack(RUN, "plant/loop-a"),
]


@pytest.mark.parametrize("key", [k for k in RECEIVED if "/run/" not in k])
@pytest.mark.parametrize("data", [b"", b"\x08\x01"], ids=["empty", "08-01"])
def test_an_empty_or_tiny_payload_is_no_message(key: str, data: bytes) -> None:
    """Before, an empty payload decoded as a Measurement of loop 0 at tick 0 without a
    state and was answered; two bytes were a reply. (RunStart and RunStop have no field
    that an empty payload could contradict besides their required mode and reason.)"""
    with pytest.raises(ProtocolError):
        decode_for(CTX, key, data)


def test_an_empty_payload_is_no_run_start_or_stop() -> None:
    for key in (keys.run_start(RUN), keys.run_stop(RUN)):
        with pytest.raises(ProtocolError):
            decode_for(CTX, key, b"")


@settings(max_examples=2000, deadline=None, derandomize=True)
@given(key=st.sampled_from(RECEIVED), data=st.binary(max_size=48))
def test_random_bytes_are_a_protocol_error_or_a_message_of_this_run(key: str, data: bytes):
    try:
        msg = decode_for(CTX, key, data)
    except ProtocolError:
        return
    _, kind, name = keys.parse(key)
    assert CTX.problem(kind, name, msg) is None  # and so it is one this run can have


def test_a_valid_message_of_another_loop_is_rejected() -> None:
    meas = m.Measurement(loop=1, t=3, stamp_ns=1, x=(0.0, 0.0, 0.0))  # loop-b's index
    with pytest.raises(ProtocolError, match="loop index 1 on the key of loop 'loop-a'"):
        decode_for(CTX, keys.measurement(RUN, "loop-a"), m.encode(meas))
    assert decode_for(CTX, keys.measurement(RUN, "loop-b"), m.encode(meas)) == meas
    short = m.Measurement(loop=1, t=3, stamp_ns=1, x=(0.0,))
    with pytest.raises(ProtocolError, match="1 components, the loop has 3"):
        decode_for(CTX, keys.measurement(RUN, "loop-b"), m.encode(short))
    late = m.Measurement(loop=1, t=60, stamp_ns=1, x=(0.0, 0.0, 0.0))
    with pytest.raises(ProtocolError, match="outside the run's ticks 0..59"):
        decode_for(CTX, keys.measurement(RUN, "loop-b"), m.encode(late))
    with pytest.raises(ProtocolError, match="not a key of run"):
        decode_for(CTX, keys.measurement("other", "loop-b"), m.encode(meas))


def test_a_batch_goes_to_one_process_the_hosts_its_tokens_show() -> None:
    """The loops of round-robin.toml (indices 0-2) as the liveliness tokens show their hosts:
    one process per loop, a group of all, a group of two beside a lone loop, and a process
    of another name (a foreign plant hosting two loops), taken for one per loop."""
    one = {"plant/loop-a", "plant/loop-b", "plant/loop-c", "ready/plant/loop-a", "scheduler"}
    assert loop_hosts(CTX, one, "plant") == {
        n: f"plant/{n}" for n in ("loop-a", "loop-b", "loop-c")
    }
    grouped = {"plant/group-0-2", *one, "controller/loop-a"}
    assert set(loop_hosts(CTX, grouped, "plant").values()) == {"plant/group-0-2"}
    assert loop_hosts(CTX, grouped, "controller")["loop-a"] == "controller/loop-a"
    two = loop_hosts(CTX, {"controller/group-1-2", "controller/loop-a"}, "controller")
    assert two == {
        "loop-a": "controller/loop-a",
        "loop-b": "controller/group-1-2",
        "loop-c": "controller/group-1-2",
    }
    foreign = loop_hosts(CTX, {"plant/bench-rig", "plant/loop-a", "plant/loop-b"}, "plant")
    assert foreign["loop-a"] == "plant/loop-a" and foreign["loop-b"] == "plant/loop-b"


def test_the_recorder_counts_the_nodes_warnings_and_errors(tmp_path) -> None:
    """Its final status says how many WARNING-and-above lines the nodes recorded (ncs run
    prints it: the node logs of a run that succeeded are removed); INFO lines do not count,
    nor does a channel event, which it also writes as a log line."""
    from recorder.core import Recorder
    from recording.simtime import LogClock
    from recording.writer import RecordingWriter
    from schemas.foxglove import Log, LogLevel

    with RecordingWriter(tmp_path / "w.mcap", metadata={}) as writer:
        rec = Recorder(writer, CTX, tuple(CTX.loops), LogClock.of(SCEN.run, 0))
        for node, level in (("plant/loop-a", LogLevel.INFO), ("scheduler", LogLevel.WARNING),
                            ("controller/loop-b", LogLevel.ERROR)):  # fmt: skip
            line = Log(stamp_ns=1, level=level, message="x", name=node)
            rec.write(keys.log(RUN, node), m.encode(line), 1, 1, node)
        ev = m.ChannelEvent(t=0, stamp_ns=1, loop=0, kind=m.ChannelEventKind.DROP, detail="x")
        rec.write(keys.channel_event(RUN), m.encode(ev), 1, 1, "scheduler")
    assert rec.warnings == 2


def test_two_messages_for_a_process_of_one_loop_go_on_their_own_keys() -> None:
    """A loop at the lead bound gets its advance to the bound and the next in one batching
    block. Before, those two went as a Batch, which every plant receives (CI, 2026-12-20:
    an observer of paper.toml without --group saw five of them in 100 ticks). Now they go
    on the loop's key; a group process still gets one Batch of its loops' advances."""
    from bus.net import NetConfig
    from bus.node import Node

    tokens = {"scheduler", "plant/loop-a", "plant/group-1-2", "plant/loop-b", "plant/loop-c"}
    with Node(role="scheduler", name="", run_id=RUN, net=NetConfig()) as node:
        node.context, node.members.alive = CTX, tokens
        sent: list[str] = []
        node.put = lambda key, data: sent.append(key)  # what leaves, in order
        adv = m.Advance(loop=0, t_apply=0, t=1, granted=False, stamp_ns=1)
        with node.batching():
            for name, t in (("loop-a", 1), ("loop-a", 2), ("loop-b", 1), ("loop-c", 1)):
                loop = CTX.loops[name].index
                node.publish(keys.advance(RUN, name), replace(adv, loop=loop, t=t))
    assert sent == [
        keys.advance(RUN, "loop-a"),
        keys.advance(RUN, "loop-a"),
        keys.batch(RUN, "advance", "scheduler"),
    ]


@pytest.mark.integration
def test_stray_messages_on_a_run_are_counted_and_change_nothing(tmp_path) -> None:
    """An empty measurement, a two-byte reply, a measurement of another loop and garbage on
    an advance, sent by a stranger all through a real run: the run completes, its export is
    the in-process run's, the receivers counted them and the recording keeps them raw.
    The run is left open (``sealed=False``, ``ncs run --no-auth``) so that the stranger
    reaches it: what this checks is every node's own strictness (a sealed run does not let
    it in at all: tests/test_sealed.py)."""
    port, run_id = free_port(), keys.new_run_id()
    other = m.encode(m.Measurement(loop=1, t=0, stamp_ns=1, x=(0.0, 0.0, 0.0)))
    stray = [
        (keys.measurement(run_id, "loop-a"), b""),
        (keys.reply(run_id, "loop-b"), b"\x08\x01"),
        (keys.measurement(run_id, "loop-c"), other),
        (keys.advance(run_id, "loop-a"), b"\x12\x34garbage"),
    ]
    sent = [0]

    def stranger(done: threading.Event) -> None:
        with open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",))) as s:
            while not done.is_set():
                for k, data in stray:
                    s.put(k, data)
                    sent[0] += 1
                time.sleep(0.005)

    rep = bus_run_beside(
        stranger, RR, tmp_path / "s.mcap", settings={"run.ticks": 300}, port=port,
        run_id=run_id, sealed=False,
    )  # fmt: skip
    assert rep.returncode == 0, rep.message
    assert sent[0] > 40
    assert export_csv(rep.out) == simulate_csv(RR, 300)
    rec = open_recording(rep.out)
    meta = rec.metadata()["recorder"]
    assert meta["count_check"] == "ok", meta
    raw = {t: n for t, n in rec.summary_counts().items() if t.endswith("/_invalid")}
    for k, _ in stray:
        assert raw.get(keys.topic(k) + "/_invalid", 0) >= 1, (k, raw)


# --------------------------------------------------------------------------- scenario files


def _ncs(*argv: str, env: dict | None = None, timeout: float = 120):
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "ncs.cli", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=timeout,
    )
    return r, time.monotonic() - t0


BAD = """
[run]
ticks = 100000000000000000000
[[loops]]
name = "a"
model = "m"
x0 = [1.0]
P = [[1.0]]
c = 0.9
algorithm = 1
M = 1
[models.m]
kind = "python"
function = "no_such_module_here:f"
n = 1
m = 1
"""


def test_a_bad_scenario_is_reported_at_once_before_anything_starts(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    run_id = keys.new_run_id()
    r, _ = _ncs("run", str(bad), "--run-id", run_id, "--out", str(tmp_path / "x.mcap"))
    assert r.returncode == 2, r.stderr
    assert f"{bad}: 2 problems" in r.stderr
    assert "run.ticks: expected an integer <= 1000000000" in r.stderr
    assert "models.m.function: cannot load 'no_such_module_here:f'" in r.stderr
    assert not (tmp_path / "x.mcap").exists()
    import tempfile

    assert not list(Path(tempfile.gettempdir()).glob(f"ncs-{run_id}-*"))  # nothing started


def test_a_scenario_that_is_not_utf8_is_a_config_error(tmp_path) -> None:
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("[run]\n# Gr\xfc\xdfe\n".encode("latin-1"))
    for cmd in ("simulate", "run", "certify"):
        r, _ = _ncs(cmd, str(bad))
        assert r.returncode == 2, (cmd, r.stderr)
        assert f"{bad}: not UTF-8 text (byte 10" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr


# --------------------------------------------------------------------------- no display


def _no_display() -> dict:
    env = dict(os.environ)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def test_view_without_a_display_fails_at_once_naming_the_alternatives(tmp_path) -> None:
    out = tmp_path / "s.mcap"
    r, _ = _ncs("simulate", str(RR), "--ticks", "12", "--out", str(out))
    assert r.returncode == 0, r.stderr
    r, took = _ncs("view", str(out), env=_no_display(), timeout=30)
    assert r.returncode == 2, r.stderr
    for alternative in ("--save", "--connect", "--serve-web"):
        assert alternative in r.stderr
    print(f"ncs view without a display: exit 2 after {took:.2f} s")


@pytest.mark.integration
def test_run_with_rerun_but_no_display_records_and_says_so(tmp_path) -> None:
    out = tmp_path / "r.mcap"
    r, _ = _ncs("run", str(RR), "--ticks", "12", "--rerun", "--out", str(out), env=_no_display())
    assert r.returncode == 0, r.stderr
    assert "the live view is not shown: there is no display" in r.stderr
    assert export_csv(out) == simulate_csv(RR, 12)


# --------------------------------------------------------------------------- logs


@pytest.mark.integration
def test_node_logs_are_announced_only_where_they_stay(tmp_path) -> None:
    """A run that succeeds removes its node logs, so its first line does not name them;
    with --keep-logs it names the folder, and the folder is there at the end."""
    import re

    argv = ["run", str(RR), "--ticks", "6", "--out", str(tmp_path / "l.mcap")]
    r, _ = _ncs(*argv)
    assert r.returncode == 0, r.stderr
    assert "8 processes" in r.stderr
    assert "logs in" not in r.stderr and "logs kept" not in r.stdout
    r, _ = _ncs(*argv, "--keep-logs")
    assert r.returncode == 0, r.stderr
    logdir = Path(re.search(r"logs in (\S+)", r.stderr).group(1))
    assert {p.name for p in logdir.glob("*.log")} >= {"scheduler.log", "recorder.log"}
    assert f"logs kept in {logdir}" in r.stdout


SIGNAL_WHILE_RECORDING = r"""
import logging, os, signal
from bus.net import NetConfig
from bus.node import Node, Stop

logging.basicConfig(level=logging.INFO, format="%(message)s")
with Node(role="plant", name="x", run_id="sigtest", net=NetConfig()) as node:
    lock = node.records.lock
    # the moment that hung: the main thread inside the record log's lock (a publish, a log
    # line) when the signal comes; the handler runs on this same thread
    with lock:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):  # bytecodes: Python runs the handler between two of them
            pass
    try:
        node.next(5.0)
    except Stop:
        print("stopped", flush=True)
    logged = [r["payload"] for r in node.records.take()]
    print("signal line recorded:", any(b"signal 2, stopping" in p for p in logged), flush=True)
"""


def test_a_signal_while_the_record_log_is_locked_stops_the_node_without_hanging():
    """A node's signal handler once logged its "signal 2, stopping" line itself. The line
    goes into the record log (the recorder's: into its MCAP writer), and when the signal
    came while the main thread held that log's lock, the handler, on the same thread, waited
    for the lock forever: the recorder hung after SIGINT in 2 of ~85 fault-test runs, was
    SIGKILLed and its file lost its footer. Now the handler only asks to stop; the line is
    logged, and recorded, where the stop is taken."""
    r = subprocess.run(
        [sys.executable, "-c", SIGNAL_WHILE_RECORDING],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,  # the old handler never returned: this is how long we wait to say so
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.splitlines() == ["stopped", "signal line recorded: True"], r.stdout
    assert "signal 2, stopping" in r.stderr
