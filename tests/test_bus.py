"""Co-simulation over Zenoh with real processes (spec §5), read back from the MCAP.

Every test here starts real processes (scheduler, recorder, one plant and
one controller per loop) talking over Zenoh on 127.0.0.1 with scouting off.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from busutil import ROOT, bus_run, bus_run_beside, by_loop, export_csv, messages, simulate_csv

from bus.net import NetConfig, free_port, open_session
from ncs.analysis.report import inspect_recording
from recording.reader import open_recording
from schemas import keys
from schemas import scenario as sc
from schemas.messages import (
    ChannelEventKind,
    InputSource,
    NodeState,
    NodeStatus,
    PlantState,
    ReplyKind,
    RunStop,
    SolveStatus,
)

pytestmark = pytest.mark.integration

RR_LOOP = """
[[loops]]
name = "{name}"
model = "reference"
x0 = {x0}
P = [[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]]
c = 0.9
algorithm = {alg}
M = {M}
N = {N}
"""


def scenario_file(tmp_path: Path, head: str, loops: list[dict], name="s.toml") -> Path:
    body = head + "".join(
        RR_LOOP.format(**{"alg": 1, "M": 3, "N": 3, "x0": "[-1.0, 1.0, 1.0]", **lp}) for lp in loops
    )
    p = tmp_path / name
    p.write_text(body)
    return p


def slow_solves(text: str) -> str:
    """A state box on the N = 60 loop of ``text``: its OCPs leave the condensed path (~0.05
    ms a solve, faster than the plant's share of a 10 kHz tick, so the controller kept up
    and skipped nothing in one CI run) for the general one, whose first SQP iteration
    alone takes milliseconds, so that the controller is the one behind real time."""
    box = "x_min = [-100.0, -100.0, -100.0]\nx_max = [100.0, 100.0, 100.0]\n"
    assert "N = 60\n" in text
    return text.replace("N = 60\n", "N = 60\n" + box, 1)


_RUN_KEYS = {"ticks": "run.ticks", "mode": "run.mode", "tick_period": "run.tick_period_s",
             "max_lead": "run.max_lead"}  # fmt: skip


def run(path: Path, out: Path, **kw):
    """A bus run of ``path``; ``ticks``, ``mode``, ``tick_period`` and ``max_lead`` set its
    ``[run]``, the rest are LaunchOptions."""
    settings = {_RUN_KEYS[k]: kw.pop(k) for k in list(kw) if k in _RUN_KEYS}
    rep = bus_run(path, out, settings=settings, timeout_s=120, **kw)
    assert rep.returncode == 0, rep.message
    return rep


SHIPPED = sorted(p.name for p in (ROOT / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("group", [False, True], ids=["process-per-node", "group"])
@pytest.mark.parametrize("name", SHIPPED)
def test_lockstep_export_equals_simulate(tmp_path, name, group):
    """Every shipped scenario, in both layouts: the loops run ahead of each other on the
    bus, and every state, input and status is the in-process run's, byte for byte."""
    path = ROOT / "scenarios" / name
    ticks = 60
    rep = run(path, tmp_path / "run.mcap", ticks=ticks, group=group, mode="lockstep")
    kids = [k for k in rep.children if k.startswith(("plant/", "controller/"))]
    assert len(kids) == (2 if group else 2 * len(sc.load(path).loops))
    bus = export_csv(rep.out)
    ref = simulate_csv(path, ticks)
    assert bus.count("\n") == ticks * len(sc.load(path).loops) + 1
    assert bus == ref  # byte for byte: same floats, so certainly within 1e-9


def test_loops_run_ahead_of_each_other_within_the_lead_bound(tmp_path):
    """Lockstep keeps a barrier per loop: a loop whose controller answers at once runs ahead
    of one whose solves take milliseconds (Algorithm 3, N = 20, with a state box: the
    general SQP path, ~3 ms a solve here; without the box the exact condensed path takes
    ~0.05 ms and neither loop is slow), never by more than --max-lead ticks, and both are
    what they are in-process. The lead is read from the recorded Advances: at each Advance
    the scheduler sent, the ticks each loop had begun."""
    chain = "[[0.9, 1.0, 0.0], [0.0, 0.9, 1.0], [0.0, 0.0, 0.9]]"
    head = (
        '[run]\nticks = 200\n[channel]\nschedule = "all"\n'
        f'[models.chain]\nkind = "linear"\nA = {chain}\nB = [[0.0], [0.0], [1.0]]\n'
    )
    path = scenario_file(
        tmp_path,
        head,
        [{"name": "slow", "alg": 3, "M": 3, "N": 20}, {"name": "quick", "alg": 1, "M": 10}],
    )
    box = "x_min = [-100.0, -100.0, -100.0]\nx_max = [100.0, 100.0, 100.0]\n"
    text = path.read_text().replace('model = "reference"', 'model = "chain"')
    path.write_text(text.replace("N = 20\n", "N = 20\n" + box, 1))
    lead_bound = 12
    rep = run(path, tmp_path / "lead.mcap", max_lead=lead_bound)
    pos = {0: 0, 1: 0}
    leads = []
    advances = sorted((m.stamp_ns, m.loop, m.t) for _, m in messages(rep.out, "/advance"))
    for _stamp, loop, t in advances:
        pos[loop] = t
        leads.append(pos[1] - pos[0])
    assert max(abs(x) for x in leads) <= lead_bound
    assert max(leads) >= lead_bound // 2, "the quick loop never ran ahead"
    assert export_csv(rep.out) == simulate_csv(path)


def test_round_robin_grants_and_one_sequence_per_block(tmp_path):
    rep = run(ROOT / "scenarios" / "round-robin.toml", tmp_path / "rr.mcap", ticks=30)
    ticks = [m for _, m in messages(rep.out, "/clock/tick")]
    assert [t.t for t in ticks] == list(range(30))
    period = 3
    for k in range(10):  # each loop exactly once per period
        granted = Counter(i for t in ticks[k * period : (k + 1) * period] for i in t.granted)
        assert granted == Counter({0: 1, 1: 1, 2: 1})
    replies = by_loop(rep.out, "/reply")
    for i, name in enumerate(["loop-a", "loop-b", "loop-c"]):
        seqs = [r for r in replies[name] if r.kind == ReplyKind.SEQUENCE]
        assert [r.t for r in seqs] == list(range(i, 30, 3))  # one per block of M = 3
        assert all(r.sequence.steps == 3 for r in seqs)
    states = by_loop(rep.out, "/state")
    for i, name in enumerate(["loop-a", "loop-b", "loop-c"]):
        under = [
            s.t
            for s in states[name]
            if s.source in (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD)
        ]
        assert under == list(range(i))  # only before the first grant
    meas = [m for _, m in messages(rep.out, "/measurement")]
    assert len(meas) == 30 and all(m.solve_deadline_ns == 0 for m in meas)  # lockstep: none


def test_idle_slots_and_capacity(tmp_path):
    head = """
[run]
ticks = 12
[channel]
schedule = "table"
capacity = 2
slots = [["a", "b"], [], ["c"], []]
"""
    path = scenario_file(
        tmp_path,
        head,
        [
            {"name": "a", "M": 4},
            {"name": "b", "M": 4},
            {"name": "c", "M": 4, "x0": "[0.5, 0.0, -0.5]"},
        ],
    )
    rep = run(path, tmp_path / "idle.mcap")
    ticks = [m for _, m in messages(rep.out, "/clock/tick")]
    assert [tuple(t.granted) for t in ticks[:4]] == [(0, 1), (), (2,), ()]
    idle = [
        m.t for _, m in messages(rep.out, "/channel/event") if m.kind == ChannelEventKind.IDLE_SLOT
    ]
    assert idle == [1, 3, 5, 7, 9, 11]
    meas = by_loop(rep.out, "/measurement")
    assert [m.t for m in meas["a"]] == [m.t for m in meas["b"]] == [0, 4, 8]
    assert [m.t for m in meas["c"]] == [2, 6, 10]
    assert export_csv(rep.out) == simulate_csv(path)


def test_impairments_recorded_are_what_the_plant_saw(tmp_path):
    head = """
[run]
ticks = 40
seed = 3
[channel]
schedule = "all"
drop_probability = 0.2
delay_probability = 0.4
delay_ticks = 2
"""
    path = scenario_file(
        tmp_path,
        head,
        [
            {"name": "a", "alg": 3, "M": 1, "N": 4},
            {"name": "b", "alg": 3, "M": 1, "N": 4, "x0": "[0.5, 0.0, -0.5]"},
        ],
    )
    rep = run(path, tmp_path / "imp.mcap")
    events = [m for _, m in messages(rep.out, "/channel/event")]
    drops = {(e.loop, e.t) for e in events if e.kind == ChannelEventKind.DROP}
    delays = {(e.loop, e.t): e.delay_ticks for e in events if e.kind == ChannelEventKind.DELAY}
    stale = [e for e in events if e.kind == ChannelEventKind.STALE_SEQUENCE]
    assert drops and delays and stale  # the seed gives all three kinds
    advances = [m for _, m in messages(rep.out, "/advance")]
    delivered = {(d.sequence.loop, d.sequence.t_sent): d.t for a in advances for d in a.deliveries}
    for key in drops:
        assert key not in delivered  # a dropped sequence never reaches the plant
    for (loop, t), d in delays.items():
        if t + d < 40:  # due after the last tick: never delivered
            assert delivered[(loop, t)] == t + d  # a delayed one arrives d ticks later
    for (loop, t), at in delivered.items():
        if (loop, t) not in delays:
            assert at == t
    # the plant applies the delayed sequence from the element of the current tick,
    # and an older sequence never replaces a newer one
    replies = {(r.loop, r.t): r.sequence for _, r in messages(rep.out, "/reply")}
    states = by_loop(rep.out, "/state")
    for li, name in enumerate(["a", "b"]):
        newest = None
        for s in states[name]:
            arriving = [
                d for (lp, ts), at in delivered.items() if lp == li and at == s.t for d in [ts]
            ]
            for ts in sorted(arriving):
                if newest is None or ts > newest:
                    newest = ts
            if newest is None or s.t - newest >= replies[(li, newest)].steps:
                assert s.source in (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD)
                continue
            seq = replies[(li, newest)]
            assert s.seq_t0 == newest
            np.testing.assert_array_equal(s.u, seq.row(s.t - seq.t0))
    assert export_csv(rep.out) == simulate_csv(path)  # seeded: the same fates in-process


def test_nothing_lost_counts_match_node_counters(tmp_path):
    rep = run(ROOT / "scenarios" / "round-robin.toml", tmp_path / "c.mcap", ticks=50)
    assert_counts_complete(rep.out)
    meta = open_recording(rep.out).metadata()
    assert meta["recorder"]["count_check"] == "ok"
    assert meta["run"]["kind"] == "bus"
    # the scenario as the run resolved it: the file's own, with the one setting over it
    ran = sc.loads(meta["scenario"]["toml"])
    assert ran.origin == str(ROOT / "scenarios" / "round-robin.toml")
    assert ran.settings == {"run.ticks": 50} and ran.run.ticks == 50
    assert meta["run"]["ticks"] == "50" and meta["run"]["settings"] == "run.ticks = 50"


def assert_counts_complete(path: Path) -> None:
    """Independently of the recorder: per topic, recorded >= what final statuses claim."""
    rec = open_recording(path)
    counts = rec.summary_counts()
    finals = {}
    for _, m in messages(path):
        if isinstance(m, NodeStatus) and m.state in (NodeState.DONE, NodeState.FAILED):
            finals[m.node] = m
    roles = {m.role for m in finals.values()}
    assert {"scheduler", "plant", "controller"} <= roles
    claimed = Counter()
    for m in finals.values():
        claimed.update(m.published)
    assert claimed
    for key, n in claimed.items():
        assert counts.get(keys.topic(key), 0) >= n, key


def test_garbled_payload_rejected_counted_and_run_goes_on(tmp_path):
    """Garbage from an outside session (the run left open, ``sealed=False``, so that it
    reaches the nodes) is a protocol error where it lands, and the run goes on."""
    port = free_port()
    run_id = keys.new_run_id()
    path = ROOT / "scenarios" / "round-robin.toml"

    def garble(done: threading.Event) -> None:
        # Peers do not route for each other: what this peer puts reaches a node only once
        # gossip has linked the two directly, so it keeps putting until the run is over.
        with open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",))) as s:
            deadline = time.monotonic() + 120
            while not done.is_set() and time.monotonic() < deadline:
                s.put(keys.measurement(run_id, "loop-b"), b"\xff\x00garbage\x13")
                time.sleep(0.02)

    rep = bus_run_beside(
        garble, path, tmp_path / "g.mcap", settings={"run.ticks": 600}, port=port,
        run_id=run_id, timeout_s=120, sealed=False,
    )  # fmt: skip
    assert rep.returncode == 0, rep.message
    assert rep.ticks_seen == 600
    msgs = messages(rep.out)
    errors = [m for _, m in msgs if getattr(m, "kind", None) == ChannelEventKind.PROTOCOL_ERROR]
    assert errors and "controller/loop-b" in errors[0].detail
    finals = [
        m
        for _, m in msgs
        if isinstance(m, NodeStatus) and m.node == "controller/loop-b" and m.state == NodeState.DONE
    ]
    # every rejection is counted; events for the first ten and then every thousandth
    n = finals[-1].protocol_errors
    assert n >= 1 and len(errors) == min(n, 10) + n // 1000
    invalid = open_recording(rep.out).summary_counts()[
        keys.topic(keys.measurement(run_id, "loop-b")) + "/_invalid"
    ]
    assert invalid >= 1  # the recorder kept the raw garbage too
    assert export_csv(rep.out) == simulate_csv(path, 600)  # and the loops were unaffected


def test_scenario_error_stops_before_any_process(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(RR_LOOP.format(name="a", x0="[1.0]", alg=1, M=3, N=3))
    out = tmp_path / "never.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "ncs.cli", "run", str(bad), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert r.returncode == 2
    assert "x0: expected 3 entries, got 1" in r.stderr
    assert not out.exists()


def test_two_runs_at_once_do_not_mix(tmp_path):
    path = ROOT / "scenarios" / "round-robin.toml"
    reps = {}

    def go(tag: str) -> None:
        reps[tag] = bus_run(
            path, tmp_path / f"{tag}.mcap", settings={"run.ticks": 40}, timeout_s=120
        )

    threads = [threading.Thread(target=go, args=(t,)) for t in ("one", "two")]
    for th in threads:
        th.start()
    for th in threads:
        th.join(150)
    assert {t: r.returncode for t, r in reps.items()} == {"one": 0, "two": 0}
    for tag, rep in reps.items():
        rec = open_recording(rep.out)
        assert rec.metadata()["run"]["run_id"] == rep.run_id, tag
        assert all(t.startswith("/") for t in rec.summary_counts()), tag  # stable topics
        assert export_csv(rep.out) == simulate_csv(path, 40)


def _ncs_run(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "long.mcap"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ncs.cli",
            "run",
            str(ROOT / "scenarios" / "round-robin.toml"),
            "--out",
            str(out),
            "--no-progress",
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    return p, out


def _wait_for_ticks(out: Path, proc: subprocess.Popen, timeout: float = 60) -> None:
    """Until the recording file has grown past its header (the run is ticking)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if out.exists() and out.stat().st_size > 200_000:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError("run did not start ticking")


def _child_pid(pattern: str) -> int:
    r = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
    pids = [int(p) for p in r.stdout.split()]
    assert pids, pattern
    return pids[0]


def test_killing_a_controller_ends_the_run_naming_it(tmp_path):
    run_id = keys.new_run_id()
    proc, out = _ncs_run(tmp_path, "--ticks", "1000000", "--run-id", run_id)
    try:
        _wait_for_ticks(out, proc)
        os.kill(_child_pid(f"controller_node.*{run_id}.*loop-b"), signal.SIGKILL)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    assert "controller/loop-b" in err and "SIGKILL" in err
    assert took < 15
    rec = open_recording(out)  # finalised by the recorder: readable with its summary
    assert not rec.truncated
    stops = [m for _, m in messages(out, "/run/stop")]
    assert stops and stops[0].reason == "failed" and "controller/loop-b" in stops[0].detail


def test_ctrl_c_finalises_and_loses_nothing(tmp_path):
    proc, out = _ncs_run(tmp_path, "--ticks", "1000000")
    try:
        _wait_for_ticks(out, proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    rec = open_recording(out)
    assert not rec.truncated
    meta = rec.metadata()["recorder"]
    assert meta["count_check"] == "ok", meta
    assert meta["nodes_without_final_status"] == "", meta
    assert_counts_complete(out)


def test_realtime_mode_runs_and_counts_deadlines(tmp_path):
    rep = run(
        ROOT / "scenarios" / "round-robin.toml",
        tmp_path / "rt.mcap",
        ticks=100,
        mode="realtime",
        tick_period=0.01,
    )
    assert rep.ticks_seen == 100
    meta = open_recording(rep.out).metadata()
    assert meta["run"]["mode"] == "realtime" and meta["recorder"]["count_check"] == "ok"
    ticks = [m for _, m in messages(rep.out, "/clock/tick")]
    gaps = np.diff([t.stamp_ns for t in ticks]) / 1e6
    assert np.median(gaps) == pytest.approx(10.0, abs=3.0)  # paced by the clock
    assert (ticks[-1].stamp_ns - ticks[0].stamp_ns) / 1e6 >= 99 * 10.0 - 1.0  # never early
    # every measurement carries the end of its tick as its solve deadline: the clock's
    # start plus (t + 1) periods, on one wall clock. The clock starts after the RunStart is
    # stamped and before the Tick record of t = 0 is (a late scheduler stamps a Tick record
    # late, so a tick's record says nothing about its deadline)
    meas = [m for _, m in messages(rep.out, "/measurement")]
    assert len(meas) == 100  # round-robin: one loop measures per tick
    period_ns = 10_000_000
    d = np.array([m.solve_deadline_ns - (m.t + 1) * period_ns for m in meas])
    assert np.ptp(d) < 1_000_000  # t * period apart: one clock, not one per tick
    (run_start,) = [m for _, m in messages(rep.out, "/run/start")]
    assert run_start.stamp_ns <= d.min() and d.max() <= ticks[0].stamp_ns + 1_000_000


def test_live_rerun_stream_from_the_recorder(tmp_path):
    """``ncs run --rerun FILE.rrd``: the recorder streams the same entities while recording."""
    from rerun.chunk import RrdReader

    live = tmp_path / "live.rrd"
    rep = run(
        ROOT / "scenarios" / "round-robin.toml", tmp_path / "live.mcap", ticks=30, rerun=str(live)
    )
    rows: Counter[str] = Counter()
    for chunk in RrdReader(str(live)).stream():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    for name in ("loop-a", "loop-b", "loop-c"):
        assert rows[f"loop/{name}/state/x"] == 30  # stable entity paths, no run id
        assert rows[f"loop/{name}/reply/solve_time_ms"] == 10
    assert export_csv(rep.out) == simulate_csv(ROOT / "scenarios" / "round-robin.toml", 30)


def test_a_killed_launcher_leaves_no_orphans_and_a_final_recording(tmp_path):
    run_id = keys.new_run_id()
    proc, out = _ncs_run(tmp_path, "--ticks", "1000000", "--run-id", run_id)
    try:
        _wait_for_ticks(out, proc)
        proc.kill()  # SIGKILL: the launcher cannot clean up
        proc.communicate(timeout=10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            left = subprocess.run(["pgrep", "-f", run_id], capture_output=True, text=True)
            if not left.stdout.split():
                break
            time.sleep(0.2)
        assert not left.stdout.split(), "nodes outlived their launcher"
    finally:
        subprocess.run(["pkill", "-9", "-f", run_id], capture_output=True)
    rec = open_recording(out)  # the recorder stopped through its normal path
    assert not rec.truncated
    assert rec.metadata()["recorder"]["stop_reason"] in ("interrupted", "failed")


def test_a_controller_behind_real_time_skips_to_the_newest_measurement(tmp_path):
    """At 10 kHz nodes cannot keep up (taking a message off the bus costs more than the
    0.1 ms period). A measurement read after the end of its tick is not solved at all: its
    solve is cut at once (DEADLINE_CUT), and with no accepted plan there is no tail, so the
    reply is an unused grant carrying the cut's statistics; ``ncs inspect`` counts every
    cut. When the controller is the one behind, it answers the newest measurement waiting
    and logs the older ones as SKIPPED_MEASUREMENT, never both for one tick; whether it is
    behind, or the plant (then measurements come one at a time, late, and are cut at once),
    depends on the machine's load, so the skip itself is asserted where a stall makes it
    certain (tests/test_realtime.py), and here only what holds of every skip. Nothing is
    lost either way."""
    # the plant of scenarios/soak.toml: open-loop stable, so the missed ticks' fallbacks
    # never make it diverge (from a non-finite state the controller answers at once and
    # would keep up after all)
    chain = "[[0.9, 1.0, 0.0], [0.0, 0.9, 1.0], [0.0, 0.0, 0.9]]"
    head = (
        '[run]\nticks = 8000\nseed = 3\n[channel]\nschedule = "all"\n'
        f'[models.chain]\nkind = "linear"\nA = {chain}\nB = [[0.0], [0.0], [1.0]]\n'
    )
    path = scenario_file(tmp_path, head, [{"name": "fast", "alg": 3, "M": 3, "N": 60}])
    path.write_text(slow_solves(path.read_text().replace('model = "reference"', 'model = "chain"')))
    rep = run(path, tmp_path / "fast.mcap", mode="realtime", tick_period=0.0001)
    states = [m for _, m in messages(rep.out, "/loop/fast/state")]
    assert len(states) == 8000 and all(np.isfinite(s.x).all() for s in states)
    assert open_recording(rep.out).metadata()["recorder"]["count_check"] == "ok"
    events = [m for _, m in messages(rep.out, "/channel/event")]
    skipped = {t for e in events if e.kind == ChannelEventKind.SKIPPED_MEASUREMENT for t in e.ticks}
    replied = [m.t for _, m in messages(rep.out, "/loop/fast/reply")]
    measured = {m.t for _, m in messages(rep.out, "/loop/fast/measurement")}
    assert not skipped & set(replied)
    assert skipped | set(replied) <= measured
    assert replied == sorted(replied) and len(set(replied)) == len(replied)
    replies = [m for _, m in messages(rep.out, "/loop/fast/reply")]
    cut = [r for r in replies if r.stats and r.stats.status == SolveStatus.DEADLINE_CUT]
    assert cut, "no solve was cut at 10 kHz?"
    for r in cut:  # the tail of an accepted plan, or nothing when none was accepted yet
        assert r.kind == ReplyKind.UNUSED_GRANT or r.sequence.status == SolveStatus.DEADLINE_CUT
    measured_at = {m.t: m for _, m in messages(rep.out, "/loop/fast/measurement")}
    for r in replies:  # the measurement's deadline, the end of its tick, had passed when cut
        if r in cut:
            assert r.stamp_ns >= measured_at[r.t].solve_deadline_ns - 1_000_000
    report = inspect_recording(rep.out)
    assert report["loops"]["fast"]["deadline_cuts"] == len(cut)


def test_a_reply_that_does_not_come_within_a_second_is_a_miss_then_and_only_once(tmp_path):
    """Real time: a grant whose reply has not come GIVE_UP_S after its tick is one "never
    arrived" miss, logged at that tick (not all at the end of the run: the scheduler kept
    every one of them until then); a reply that comes later still is not counted again."""
    import re

    from scheduler.realtime import GIVE_UP_S

    period = 0.0001
    horizon = round(GIVE_UP_S / period)
    chain = "[[0.9, 1.0, 0.0], [0.0, 0.9, 1.0], [0.0, 0.0, 0.9]]"
    head = (
        f'[run]\nticks = {horizon + 4000}\nseed = 3\n[channel]\nschedule = "all"\n'
        f'[models.chain]\nkind = "linear"\nA = {chain}\nB = [[0.0], [0.0], [1.0]]\n'
    )
    # a controller that cannot keep up (milliseconds per solve, see the test above)
    path = scenario_file(tmp_path, head, [{"name": "fast", "alg": 3, "M": 3, "N": 60}])
    path.write_text(slow_solves(path.read_text().replace('model = "reference"', 'model = "chain"')))
    rep = run(path, tmp_path / "giveup.mcap", mode="realtime", tick_period=period)
    events = [m for _, m in messages(rep.out, "/channel/event")]
    misses = [e for e in events if e.kind == ChannelEventKind.DEADLINE_MISS]
    grant = re.compile(r"reply of loop 0 to the grant at t=(\d+)")
    per_grant = Counter(int(m.group(1)) for e in misses if (m := grant.search(e.detail)))
    assert per_grant and max(per_grant.values()) == 1  # one miss per grant at most
    given_up = [e for e in misses if "never arrived (not within" in e.detail]
    assert given_up, "no reply was given up"
    for e in given_up:
        assert e.t - int(grant.search(e.detail).group(1)) >= horizon
    assert len({e.t for e in given_up}) > 1  # logged as they are given up, not all at the end
    # every grant whose measurement the controller skipped is one miss too. Not asserted:
    # that there are such grants. Where the lag builds up depends on the load: once (CI,
    # two busy processes beside the run) the plant fell behind the controller, its
    # measurements came one at a time and late, so replies were given up and none skipped
    skipped = {t for e in events if e.kind == ChannelEventKind.SKIPPED_MEASUREMENT for t in e.ticks}
    assert skipped <= set(per_grant)


def test_a_plant_applies_the_ticks_a_runstop_overtook(tmp_path):
    """A RunStop can reach a plant before the last Advance (another key, maybe another route:
    seen once as 3 of 360 states missing from an export while the count check passed). The
    plant applies every tick the run did first. Here the test's own session stands in for
    the other nodes (the scheduler and the recorder: it answers the plant's final status
    with a RecordAck) and sends the RunStop before the last Advance on purpose."""
    from bus.node import READY_PREFIX, run_nodes
    from schemas.messages import Advance, RecordAck, RecordBatch, RunStop, decode, encode

    path = scenario_file(
        tmp_path, '[run]\nticks = 3\n[channel]\nschedule = "all"\n', [{"name": "a"}]
    )
    scenario, run_id, port = sc.load(path), keys.new_run_id(), free_port()
    records: list = []
    with open_session(NetConfig(listen=(f"tcp/127.0.0.1:{port}",))) as s:

        def on_records(smp) -> None:
            batch = decode(RecordBatch, smp.payload.to_bytes())
            records.extend(batch.records)
            for r in batch.records:
                if r.key == keys.node_status(run_id, "plant/a"):
                    st = decode(NodeStatus, r.payload)
                    if st.state == NodeState.DONE:
                        ack = RecordAck(node="plant/a", complete=True)
                        s.put(keys.ack(run_id, "plant/a"), encode(ack))

        subs = [s.declare_subscriber(keys.record(run_id, "plant/a"), on_records)]
        others = sorted(run_nodes(scenario) - {"plant/a"})
        tokens = [
            s.liveliness().declare_token(keys.liveliness(run_id, p + n))
            for n in others
            for p in ("", READY_PREFIX)
        ]
        proc = subprocess.Popen(
            [sys.executable, "-m", "plant_node", "--scenario", str(path), "--run-id", run_id,
             "--connect", f"tcp/127.0.0.1:{port}"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            ready = keys.liveliness(run_id, READY_PREFIX + "plant/a")
            deadline = time.monotonic() + 30
            while not list(s.liveliness().get(ready, timeout=1.0)):
                assert time.monotonic() < deadline and proc.poll() is None, "plant not ready"
                time.sleep(0.05)
            time.sleep(0.2)  # the plant's subscriptions travel with its token; be generous
            now = time.time_ns()
            k_adv = keys.advance(run_id, "a")
            for t_apply, t in ((0, 0), (0, 1), (1, 2)):
                adv = Advance(loop=0, t_apply=t_apply, t=t, granted=True, stamp_ns=now)
                s.put(k_adv, encode(adv))
            stop = RunStop(stamp_ns=now, ticks_done=3, reason="completed", detail="")
            s.put(keys.run_stop(run_id), encode(stop))
            time.sleep(0.3)  # the RunStop is in; the last Advance comes late
            assert proc.poll() is None, "the plant stopped before the last Advance"
            last = Advance(loop=0, t_apply=2, t=3, granted=False, stamp_ns=time.time_ns())
            s.put(k_adv, encode(last))
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, out
        for x in (*subs, *tokens):
            x.undeclare()
    k_state = keys.state(run_id, "a")
    states = [decode(PlantState, r.payload) for r in records if r.key == k_state]
    assert [st.t for st in states] == [0, 1, 2]
    finals = [decode(NodeStatus, r.payload) for r in records if r.key.endswith("/node/plant/a")]
    done = [f for f in finals if f.state == NodeState.DONE]
    assert done and done[-1].published[k_state] == 3


def _most_entries(seen: Counter, key: str, data: bytes) -> None:
    """Keep in ``seen`` the most entries a batch of its kind (``.../batch/<kind>/...``) had."""
    from schemas.messages import Batch, decode

    kind = key.split("/batch/")[1].split("/")[0]
    seen[kind] = max(seen[kind], len(decode(Batch, data).entries))


def test_grouped_run_sends_batches_and_records_each_message_on_its_own_key(tmp_path):
    """--group: a process hosting several loops sends the messages of one kind at a tick as
    one Batch; the recording is the same as with one put each (export = simulate, counts
    hold, no batch topic). Bad batches (garbage, an entry of another kind: a smuggled
    RunStop, a garbled entry) are protocol errors, kept raw on ``<batch key>/_invalid``
    (the run left open, ``sealed=False``, so that the intruder reaches it)."""
    from schemas.messages import Batch, BatchEntry, encode

    port, run_id = free_port(), keys.new_run_id()
    path = ROOT / "scenarios" / "round-robin.toml"
    seen: Counter[str] = Counter()  # batch kind -> the most entries in one batch seen
    k_smuggle = keys.batch(run_id, "reply", "controller/intruder")
    k_garbage = keys.batch(run_id, "measurement", "plant/intruder")
    smuggled = encode(
        Batch(
            entries=(
                BatchEntry(
                    key=keys.run_stop(run_id),
                    payload=encode(RunStop(stamp_ns=1, ticks_done=1, reason="failed", detail="")),
                ),
            )
        )
    )
    garbled_entry = encode(
        Batch(entries=(BatchEntry(key=keys.measurement(run_id, "loop-b"), payload=b"\xff\x00"),))
    )

    def observe_and_garble(done: threading.Event) -> None:
        with open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",))) as s:
            sub = s.declare_subscriber(
                f"ncs/{run_id}/batch/**",
                lambda smp: (
                    _most_entries(seen, str(smp.key_expr), smp.payload.to_bytes())
                    if "intruder" not in str(smp.key_expr)
                    else None
                ),
            )
            deadline = time.monotonic() + 120
            while not done.is_set() and time.monotonic() < deadline:
                s.put(k_smuggle, smuggled)
                s.put(k_garbage, b"\xff\x00garbage\x13")
                s.put(k_garbage, garbled_entry)
                time.sleep(0.02)
            sub.undeclare()

    rep = bus_run_beside(
        observe_and_garble, path, tmp_path / "g.mcap", settings={"run.ticks": 300}, port=port,
        run_id=run_id, group=True, timeout_s=120, sealed=False,
    )  # fmt: skip
    assert rep.returncode == 0, rep.message
    assert export_csv(rep.out) == simulate_csv(path, 300)
    rec = open_recording(rep.out)
    assert rec.metadata()["recorder"]["count_check"] == "ok"
    counts = rec.summary_counts()
    assert counts[keys.topic(keys.run_stop(run_id))] == 1  # the smuggled one was not taken
    assert counts[keys.topic(keys.state(run_id, "loop-a"))] == 300
    assert not [t for t in counts if "/batch/" in t and not t.endswith("/_invalid")]
    assert counts.get(keys.topic(k_smuggle) + "/_invalid", 0) >= 1
    assert counts.get(keys.topic(k_garbage) + "/_invalid", 0) >= 2
    # the three loops' advances, measurements and replies each went as one put
    assert seen == {"advance": 3, "measurement": 3, "reply": 3}, seen
    finals = [
        m
        for _, m in messages(rep.out)
        if isinstance(m, NodeStatus) and m.role == "controller" and m.state == NodeState.DONE
    ]
    assert finals and finals[-1].protocol_errors >= 1  # the controller rejected them too


def test_a_process_hosting_one_loop_never_wakes_for_a_batch(tmp_path):
    """Without --group each plant and controller hosts one loop, so a Batch would wake every
    process of its kind for one entry each: the scheduler sends the advances of loops that
    move at once one per key instead (paper.toml: six loops at every tick; before, it sent
    them in batches, 407 in 300 ticks). An observer sees the advances and not one batch;
    the recording is simulate's."""
    from schemas.messages import Batch, decode

    port, run_id = free_port(), keys.new_run_id()
    path = ROOT / "scenarios" / "paper.toml"
    batches: list[int] = []
    advances = Counter()

    def observe(done: threading.Event) -> None:
        with open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",))) as s:
            subs = [
                s.declare_subscriber(
                    f"ncs/{run_id}/batch/**",
                    lambda smp: batches.append(len(decode(Batch, smp.payload.to_bytes()).entries)),
                ),
                s.declare_subscriber(
                    keys.every_loop(run_id, "advance"),
                    lambda smp: advances.update([str(smp.key_expr)]),
                ),
            ]
            done.wait(120)
            for sub in subs:
                sub.undeclare()

    rep = bus_run_beside(
        observe, path, tmp_path / "p.mcap", settings={"run.ticks": 100}, port=port,
        run_id=run_id, timeout_s=120, sealed=False,
    )  # fmt: skip
    assert rep.returncode == 0, rep.message
    assert export_csv(rep.out) == simulate_csv(path, 100)
    assert len(advances) == 6 and min(advances.values()) >= 90  # it saw the loops move
    assert batches == []


def test_ncs_profile_writes_a_profile_per_node_into_a_new_directory(tmp_path, monkeypatch):
    """bench/README.md, "Profiling a run": the directory need not exist (it failed at the
    end of every node with FileNotFoundError, after the work, and the run with it)."""
    import pstats

    where = tmp_path / "not" / "yet"
    monkeypatch.setenv("NCS_PROFILE", str(where))
    rep = run(ROOT / "scenarios" / "single-loop.toml", tmp_path / "s.mcap", ticks=20)
    assert rep.returncode == 0, rep.message
    profiles = sorted(p.name for p in where.iterdir())
    assert profiles == [
        "controller_reference.prof",
        "plant_reference.prof",
        "recorder.prof",
        "scheduler.prof",
    ], profiles
    assert pstats.Stats(str(where / "plant_reference.prof")).total_calls > 0


def test_a_failed_count_check_ends_the_recorder_with_one_final_status(tmp_path):
    """An outsider in a run left open forges a record batch of plant/loop-a far ahead in
    its numbering: the recorder sees batches lost, fails the count check and says so in its
    final status, once. Before, it then tried to record a second FAILED status after it had
    closed the file, and its log ended in "write to a closed recording" (seen with the
    example plant, whose record batches could leave out of order)."""
    from schemas.messages import RecordBatch, encode

    port, run_id = free_port(), keys.new_run_id()
    forged = encode(RecordBatch(node="plant/loop-a", seq=10**6, records=()))

    def forge(done: threading.Event) -> None:
        with open_session(NetConfig(connect=(f"tcp/127.0.0.1:{port}",))) as s:
            started = threading.Event()
            sub = s.declare_subscriber(keys.run_start(run_id), lambda _smp: started.set())
            while not (started.wait(0.05) or done.is_set()):
                pass
            if started.is_set():
                s.put(keys.record(run_id, "plant/loop-a"), forged)
            sub.undeclare()

    rep = bus_run_beside(
        forge, ROOT / "scenarios" / "round-robin.toml", tmp_path / "f.mcap",
        settings={"run.ticks": 200}, port=port, run_id=run_id, timeout_s=120, sealed=False,
    )  # fmt: skip
    assert rep.returncode != 0 and "record batches lost" in rep.message, rep.message
    log = (rep.logdir / "recorder.log").read_text()
    assert "Traceback" not in log and "closed recording" not in log, log
    finals = [
        m
        for _, m in messages(rep.out, "/node/recorder")
        if m.state in (NodeState.DONE, NodeState.FAILED)
    ]
    assert [f.state for f in finals] == [NodeState.FAILED], finals


def test_a_diverging_loop_over_the_bus_is_reported_as_in_process(tmp_path):
    """The plant process logs the DIVERGED event of a loop whose state overflows, the run
    goes on to the end, and the recording is the in-process one (the controller fails at
    once from a non-finite measurement, with no solver call)."""
    from test_algorithms import DIVERGING

    from ncs.analysis.report import inspect_recording

    path = tmp_path / "diverging.toml"
    path.write_text(DIVERGING)
    rep = run(path, tmp_path / "d.mcap", group=True)
    div = [m for _, m in messages(rep.out, "/channel/event") if m.kind == ChannelEventKind.DIVERGED]
    assert [(e.loop, e.t) for e in div] == [(0, div[0].t)] and 0 < div[0].t < 39
    assert inspect_recording(rep.out)["loops"]["wild"]["diverged_at"] == div[0].t + 1
    assert export_csv(rep.out) == simulate_csv(path)
