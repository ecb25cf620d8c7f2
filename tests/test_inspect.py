"""``ncs inspect``: numbers checked against an independent reading of the raw MCAP.

The oracle reads the file with the ``mcap`` library's own reader, decodes every message
into the ``schemas.messages`` dataclasses (not the raw-protobuf fast path under test),
takes M from the scenario TOML with ``tomllib`` and computes percentiles with
``statistics.quantiles(method="inclusive")`` (the same definition as numpy's default).
"""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
import time
import tomllib
import types
import typing
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
from blockutil import read_blocks
from busutil import intact_counts
from mcap.reader import make_reader
from mcap.records import Chunk

from ncs import cli
from ncs.analysis.report import inspect_recording
from ncs.analysis.schema import FORMAT, Report
from ncs.commands.argtypes import tick_window as parse_window
from recording.reader import open_recording
from recording.writer import RecordingWriter
from schemas import keys
from schemas.messages import (
    ChannelEventKind,
    ControllerReply,
    InputSource,
    Measurement,
    NodeState,
    NodeStatus,
    ReplyKind,
    SolveStatus,
    decode,
)

ROOT = Path(__file__).resolve().parents[1]
NCS = Path(sys.executable).with_name("ncs")
IMPAIRMENTS = "drop_probability = 0.2\ndelay_probability = 0.3\ndelay_ticks = 1\n"


def lossy_scenario(src: Path, dest: Path) -> Path:
    """``src`` with drops and delays added to its [channel] table."""
    text = src.read_text(encoding="utf-8").replace("[channel]\n", "[channel]\n" + IMPAIRMENTS, 1)
    assert IMPAIRMENTS in text
    dest.write_text(text, encoding="utf-8")
    return dest


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> Path:
    """In-process recording of the paper's six loops with drops and delays (36 ticks)."""
    d = tmp_path_factory.mktemp("sim")
    scen = lossy_scenario(ROOT / "scenarios" / "paper.toml", d / "paper-lossy.toml")
    out = d / "paper-lossy.mcap"
    assert (
        cli.main(["simulate", str(scen), "--ticks", "36", "--out", str(out), "--no-progress"]) == 0
    )
    return out


@pytest.fixture(scope="module")
def chunked_run(sim_run, tmp_path_factory) -> Path:
    """The same messages and metadata rewritten in 8 KiB chunks, as a long run's file is."""
    out = tmp_path_factory.mktemp("chunked") / "paper-lossy-chunked.mcap"
    with open(sim_run, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    with RecordingWriter(out, metadata=meta, chunk_size=8 * 1024) as w:
        for topic, schema, log_time, data in raw_messages(sim_run):
            w.write(topic, schema, data, log_time_ns=log_time)
    return out


def run_json(capsys, *argv: str, code: int = 0) -> dict:
    capsys.readouterr()
    assert cli.main(["inspect", *argv, "--json"]) == code
    return json.loads(capsys.readouterr().out)


# --------------------------------------------------------------------------- the oracle


def raw_messages(path: Path):
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            yield channel.topic, schema.name, message.log_time, message.data


def publish_times(path: Path) -> list[int]:
    with open(path, "rb") as f:
        return [m.publish_time for _s, _c, m in make_reader(f).iter_messages(log_time_order=False)]


def conforms(value: object, tp: object, where: str = "report") -> None:
    """``value`` (parsed JSON) has the type ``tp`` of ncs.analysis.schema: a TypedDict has
    exactly its keys, each of its type; lists, dicts, unions and scalars likewise."""
    if typing.is_typeddict(tp):
        hints = typing.get_type_hints(tp)
        assert isinstance(value, dict), where
        assert set(value) == set(hints), (where, set(value) ^ set(hints))
        for key, sub in hints.items():
            conforms(value[key], sub, f"{where}.{key}")
        return
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        errors = []
        for alt in args:
            try:
                return conforms(value, alt, where)
            except AssertionError as exc:
                errors.append(str(exc))
        raise AssertionError(f"{where}: {value!r} is none of {args}: {errors}")
    if origin is list:
        assert isinstance(value, list), where
        for i, v in enumerate(value):
            conforms(v, args[0], f"{where}[{i}]")
    elif origin is dict:
        assert isinstance(value, dict), where
        for k, v in value.items():
            assert isinstance(k, str), where
            conforms(v, args[1], f"{where}.{k}")
    elif tp is type(None):
        assert value is None, (where, value)
    elif tp is float:  # JSON does not tell 1.0 from 1
        assert isinstance(value, int | float) and not isinstance(value, bool), (where, value)
    else:
        assert isinstance(value, tp) and (tp is bool or not isinstance(value, bool)), (
            where,
            value,
            tp,
        )


def quantiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p95": None, "max": None}
    if len(values) == 1:
        return {"p50": values[0], "p95": values[0], "max": values[0]}
    q = statistics.quantiles(values, n=100, method="inclusive")
    return {"p50": q[49], "p95": q[94], "max": max(values)}


def expected(path: Path, window: tuple[int | None, int | None] | None = None) -> dict:
    """The report's numbers, computed from the raw messages."""
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    spec = tomllib.loads(meta["scenario"]["toml"])
    M = {lp["name"]: lp.get("M", 1) for lp in spec["loops"]}  # Algorithm 3: M = 1 by default
    topics: Counter[str] = Counter()
    schemas: dict[str, str] = {}
    states, replies = defaultdict(list), defaultdict(list)
    events, ticks = [], []
    names: list[str] = []
    first, last = None, None
    wall = [ns for ns in publish_times(path) if ns]
    for topic, schema, log_time, data in raw_messages(path):
        topics[topic] += 1
        schemas[topic] = schema
        first = log_time if first is None else min(first, log_time)
        last = log_time if last is None else max(last, log_time)
        msg = decode(schema, data)
        kind, loop = keys.parse_topic(topic)
        if kind == "state":
            states[loop].append(msg)
        elif kind == "reply":
            replies[loop].append(msg)
        elif kind == "channel_event":
            events.append(msg)
        elif kind == "tick":
            ticks.append(msg)
        elif kind == "run_start":
            names = list(msg.loops)
    loops = {}
    for i, name in enumerate(names):
        sts = states[name]
        start, end = window if window is not None else (M[name], None)
        start = start or 0
        in_win = [s for s in sts if s.t >= start and (end is None or s.t < end)]
        mine = [e for e in events if e.loop == i]
        rps: list[ControllerReply] = replies[name]
        solved = [r for r in rps if r.stats is not None]
        late = [
            e.lateness_ns / 1e6
            for e in mine
            if e.kind is ChannelEventKind.DEADLINE_MISS and e.lateness_ns > 0
        ]
        loops[name] = {
            "index": i,
            "M": M[name],
            "states": len(sts),
            "grants": sum(i in tk.granted for tk in ticks),
            "grants_used": sum(r.kind is ReplyKind.SEQUENCE for r in rps),
            "grants_idle": sum(r.kind is ReplyKind.UNUSED_GRANT for r in rps),
            "sequences_sent": sum(r.kind is ReplyKind.SEQUENCE for r in rps),
            "dropped": sum(e.kind is ChannelEventKind.DROP for e in mine),
            "delayed": sum(e.kind is ChannelEventKind.DELAY for e in mine),
            "preempted": sum(e.kind is ChannelEventKind.PREEMPTED for e in mine),
            "underruns": sum(
                s.source in (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD) for s in sts
            ),
            "solves": len(solved),
            "infeasible_solves": sum(
                r.stats.status not in (SolveStatus.OPTIMAL, SolveStatus.DEADLINE_CUT)
                for r in solved
            ),
            "deadline_cuts": sum(r.stats.status is SolveStatus.DEADLINE_CUT for r in solved),
            "solver_time_ms": quantiles([r.stats.solve_time_ns / 1e6 for r in solved]),
            "starts": {
                "solves": sum(r.stats.starts > 0 for r in solved),
                "mean": statistics.mean(r.stats.starts for r in solved if r.stats.starts > 0)
                if any(r.stats.starts > 0 for r in solved)
                else None,
                "max": max((r.stats.starts for r in solved), default=0) or None,
                "more_than_one": sum(r.stats.starts > 1 for r in solved),
                "extra_time_ms": quantiles(
                    [r.stats.starts_time_ns / 1e6 for r in solved if r.stats.starts > 1]
                ),
            },
            "guard_fallbacks": sum(bool(r.stats.guard) for r in solved),
            "guard_notes": [f"t={r.t}: {r.stats.guard}" for r in solved if r.stats.guard][:3],
            "max_abs_x": [max(abs(s.x[j]) for s in in_win) for j in range(len(sts[0].x))]
            if in_win
            else [],
            "cost": sum(s.v for s in sts),
            "cost_in_window": sum(s.v for s in in_win),
            "final_v": max(sts, key=lambda s: s.t).v,
            "deadline_misses": sum(e.kind is ChannelEventKind.DEADLINE_MISS for e in mine),
            "lateness_ms": quantiles(late),
        }
    return {
        "ticks": len(ticks),
        "messages": sum(topics.values()),
        "topics": {t: {"count": n, "schema": schemas[t]} for t, n in topics.items()},
        "idle_slots": sum(e.kind is ChannelEventKind.IDLE_SLOT for e in events),
        "events": Counter(e.kind.name for e in events),
        "duration_s": (last - first) / 1e9,
        "wall_duration_s": (max(wall) - min(wall)) / 1e9,
        "log_time": meta["run"].get("log_time"),
        "loops": loops,
    }


def check_against_oracle(report: dict, want: dict) -> None:
    conforms(report, Report)  # every key of the schema, of its type, and no other
    assert report["format"] == FORMAT
    assert report["ticks"] == want["ticks"]
    assert report["messages"] == want["messages"]
    assert set(report["topics"]) == set(want["topics"])
    for topic, t in want["topics"].items():
        got = report["topics"][topic]
        assert got["count"] == t["count"], topic
        assert got["schema"] == t["schema"]
        assert got["encoding"] == "protobuf"
        assert got["rate_hz"] == pytest.approx(t["count"] / want["duration_s"])
    assert report["duration_s"] == pytest.approx(want["duration_s"])
    assert report["wall_duration_s"] == pytest.approx(want["wall_duration_s"])
    assert report["log_time"] == want["log_time"]
    assert report["channel"]["idle_slots"] == want["idle_slots"]
    assert {k: v for k, v in report["channel"]["events"].items() if v} == dict(want["events"])
    assert list(report["loops"]) == list(want["loops"])
    for name, lw in want["loops"].items():
        got = report["loops"][name]
        for key, value in lw.items():
            if isinstance(value, dict):
                for q, v in value.items():
                    if isinstance(v, dict):  # starts.extra_time_ms
                        for r, w in v.items():
                            want_v = None if w is None else pytest.approx(w, rel=1e-9)
                            assert got[key][q][r] == want_v, (name, key, q, r)
                        continue
                    assert got[key][q] == (None if v is None else pytest.approx(v, rel=1e-9)), (
                        name,
                        key,
                        q,
                    )
            elif isinstance(value, float):
                assert got[key] == pytest.approx(value, rel=1e-12), (name, key)
            elif isinstance(value, list) and all(isinstance(v, str) for v in value):
                assert got[key] == value, (name, key)
            elif isinstance(value, list):
                assert got[key] == pytest.approx(value, rel=1e-12), (name, key)
            else:
                assert got[key] == value, (name, key)


# --------------------------------------------------------------------------- in-process run


def test_preemptions_drops_and_delays_of_the_channel_models(tmp_path, capsys):
    """scenarios/bursty.toml (contention, Gilbert-Elliott, delay distributions): every loop's
    counts are the raw messages', the contended loops show preemptions, and the text says
    them."""
    out = tmp_path / "bursty.mcap"
    argv = ["simulate", str(ROOT / "scenarios" / "bursty.toml"), "--ticks", "60", "--out"]
    assert cli.main([*argv, str(out), "--no-progress"]) == 0
    report = run_json(capsys, str(out))
    want = expected(out)
    check_against_oracle(report, want)
    got = {n: (lp["preempted"], lp["dropped"], lp["delayed"]) for n, lp in want["loops"].items()}
    assert got["alg1"][0] == 0 and got["alg2"][0] > 0 and got["alg3"][0] > 0, got
    assert all(d > 0 for _, _, d in got.values()) and sum(d for _, d, _ in got.values()) > 0
    capsys.readouterr()
    assert cli.main(["inspect", str(out), "--loop", "alg2"]) == 0
    text = capsys.readouterr().out
    assert f"{got['alg2'][1]} dropped, {got['alg2'][0]} preempted" in text


def test_json_matches_raw_messages(sim_run, capsys):
    report = run_json(capsys, str(sim_run))
    want = expected(sim_run)
    check_against_oracle(report, want)
    # the recording exercises what it is meant to
    loops = want["loops"].values()
    assert sum(lp["dropped"] for lp in loops) > 0
    assert sum(lp["delayed"] for lp in loops) > 0
    assert sum(lp["grants_idle"] for lp in loops) > 0
    assert sum(lp["underruns"] for lp in loops) > 0
    assert sum(lp["infeasible_solves"] for lp in loops) > 0
    assert report["file"]["truncated"] is False and report["file"]["warnings"] == []
    assert report["file"]["compression"] == ["zstd"]
    assert report["file"]["size_bytes"] == sim_run.stat().st_size
    assert report["mode"] == "lockstep" and report["kind"] == "in-process"
    assert report["ticks_done"] == report["ticks"] == 36
    assert report["versions"]["rerun-sdk"] == "0.41.0"
    lp = report["loops"]["alg3-nominal"]
    assert (lp["algorithm"], lp["M"], lp["N"], lp["c"]) == (3, 6, 6, 0.9)
    assert lp["window"] == {"start_tick": 6, "end_tick": None}


WILD = """
[run]
ticks = 12
seed = 2
[channel]
schedule = "round-robin"
capacity = 1
drop_probability = 0.95
[models.wild]
kind = "linear"
A = [[1e40]]
B = [[1.0]]
[[loops]]
name = "wild"
model = "wild"
x0 = [1.0]
P = [[1.0]]
c = 0.5
algorithm = 1
M = 1
"""


# tests/theory/test_theory_alg1.py's cubic finding: the block at t = 4 needs the phase-1
CUBIC = """
[run]
ticks = 12
[channel]
schedule = "all"
[models.cubic]
kind = "expr"
m = 1
f = ["1.1111111111111112*x0 + 0.034722222222222224*x1 - 0.25*x1^3",
     "0.5555555555555556*x0 + 0.5555555555555556*x1 + 0.5555555555555556*x2 + u0",
     "0.5555555555555556*x0 + 0.5555555555555556*x1 + 0.5555555555555556*x2"]
[[loops]]
name = "cubic"
model = "cubic"
x0 = [0.030294095992377073, 0.0, 0.0]
P = [[533.9247900840681, 19.33244814097393, 2.7649532395837912],
     [19.33244814097393, 2.5254845877429926, 0.9510664086065109],
     [2.7649532395837912, 0.9510664086065109, 1.8925539301878882]]
c = 0.5
algorithm = 1
M = 4
"""


@pytest.mark.parametrize("case", ["three-loops", "cubic", "wild"])
def test_starts_and_guard_fallbacks_match_the_raw_messages(case, tmp_path, capsys):
    """The general path's starts (three-loops: the pendulum's, one start each, beside the
    condensed loops'; the cubic finding: its block at t = 4 needs the phase-1 from a
    second start) and the guard's fallbacks (an unstable plant whose sequences are
    dropped overflows; from then on no solve has a finite plan, and the guard sends the
    zero input, saying so) as the raw replies have them."""
    if case in ("wild", "cubic"):
        scen = tmp_path / f"{case}.toml"
        scen.write_text(WILD if case == "wild" else CUBIC, encoding="utf-8")
    else:
        scen = ROOT / "scenarios" / f"{case}.toml"
    out = tmp_path / f"{case}.mcap"
    assert (
        cli.main(["simulate", str(scen), "--ticks", "12", "--out", str(out), "--no-progress"]) == 0
    )
    report = run_json(capsys, str(out))
    want = expected(out)
    if case == "wild":  # the diverged state is null in the JSON, inf in the oracle
        for lw in want["loops"].values():
            for key in ("max_abs_x", "cost", "cost_in_window", "final_v"):
                lw.pop(key)
    check_against_oracle(report, want)
    if case == "wild":
        lp = report["loops"]["wild"]
        assert lp["guard_fallbacks"] > 0 and "not sent" in lp["guard_notes"][0]
        assert "guard" in run_text(capsys, str(out), "--loop", "wild")
    elif case == "cubic":
        lp = report["loops"]["cubic"]
        assert lp["starts"]["more_than_one"] > 0 and lp["guard_fallbacks"] == 0
        assert lp["starts"]["extra_time_ms"]["max"] > 0
        assert "starts" in run_text(capsys, str(out), "--loop", "cubic")
    else:
        pend = report["loops"]["pendulum"]
        assert pend["starts"]["solves"] == pend["solves"] > 0 and pend["guard_fallbacks"] == 0
        assert report["loops"]["cart"]["starts"]["mean"] == 1.0  # the condensed path


def run_text(capsys, *argv: str) -> str:
    capsys.readouterr()
    assert cli.main(["inspect", *argv]) == 0
    return capsys.readouterr().out


def test_the_schema_check_sees_a_missing_or_extra_key_and_a_wrong_type(sim_run, capsys):
    report = run_json(capsys, str(sim_run))
    conforms(report, Report)
    for broken in (
        {**report, "extra": 1},
        {k: v for k, v in report.items() if k != "ticks"},
        {**report, "ticks": "36"},
        {**report, "file": {**report["file"], "chunks": None}},
        {**report, "loops": {"a": {**report["loops"]["alg1-nominal"], "M": 6.5}}},
    ):
        with pytest.raises(AssertionError):
            conforms(broken, Report)


def test_contraction_counts_match_an_independent_reading(sim_run, capsys):
    report = run_json(capsys, str(sim_run))
    broken = 0
    for name, lp in report["loops"].items():
        want = read_blocks(sim_run, name)
        if want.algorithm == 3:
            assert lp["contraction"] is None
            continue
        checks = want.checks()
        assert lp["contraction"] == {"checked": len(checks), "met": sum(c[4] for c in checks)}
        assert len(checks) == len(want.starts) - 1  # all but the last block end in the run
        broken += len(checks) - lp["contraction"]["met"]
    assert broken > 0  # drops, delays and the perturbation break the promise somewhere
    capsys.readouterr()
    assert cli.main(["inspect", str(sim_run), "--loop", "alg2-perturbed"]) == 0
    c = report["loops"]["alg2-perturbed"]["contraction"]
    assert (
        f"contraction  V(x(t_b+M)) <= c V(x(t_b)) met at {c['met']} of {c['checked']} block ends"
        in capsys.readouterr().out
    )


def test_window_limits_max_abs_x(sim_run, capsys):
    report = run_json(capsys, str(sim_run), "--window", "10:30")
    want = expected(sim_run, window=(10, 30))
    for name, lw in want["loops"].items():
        got = report["loops"][name]
        assert got["window"] == {"start_tick": 10, "end_tick": 30}
        assert got["max_abs_x"] == pytest.approx(lw["max_abs_x"], rel=1e-12)
        assert got["cost_in_window"] == pytest.approx(lw["cost_in_window"], rel=1e-12)
        assert got["cost"] == pytest.approx(lw["cost"], rel=1e-12)  # the whole run, always
    open_end = run_json(capsys, str(sim_run), "--window", "20:")
    assert open_end["loops"]["alg1-nominal"]["window"] == {"start_tick": 20, "end_tick": None}


@pytest.mark.parametrize("text", ["5", "a:b", "9:3", "4:4", "-1:3"])
def test_bad_window_is_a_usage_error(text, sim_run, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["inspect", str(sim_run), "--window", text])
    assert exc.value.code == 2
    with pytest.raises(Exception):  # noqa: B017 - argparse's own error type
        parse_window(text)


def loop_rows(text: str) -> dict[str, dict[str, str]]:
    """The loops table of the text report: loop -> heading -> cell."""
    lines = text.splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("Loops: "))
    heads = re.split(r"\s{2,}", lines[at + 1].strip())
    rows = {}
    for ln in lines[at + 2 :]:
        cells = re.split(r"\s{2,}", ln.strip())
        if len(cells) != len(heads):
            break
        rows[cells[0]] = dict(zip(heads, cells, strict=True))
    return rows


def test_text_summary_starts_with_the_loops(sim_run, capsys):
    report = run_json(capsys, str(sim_run))
    assert cli.main(["inspect", str(sim_run)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Run:            sim (in-process)\n")
    assert out.index("Loops: 6") < out.index("Channel events:") < out.index("File:")
    # the topics behind --topics: tick, event, run start and stop, per loop advance,
    # measurement, reply, state
    assert "Topics:         28 (ncs inspect --topics lists them)" in out
    assert "/loop/alg2-perturbed/state" not in out
    rows = loop_rows(out)
    assert list(rows) == list(report["loops"])
    for name, lp in report["loops"].items():
        row = rows[name]
        assert row["grants used"] == f"{lp['grants_used']}/{lp['grants']}"
        assert (row["drops"], row["delays"]) == (str(lp["dropped"]), str(lp["delayed"]))
        assert row["underruns"] == str(lp["underruns"])
        assert row["infeasible"] == f"{lp['infeasible_solves']}/{lp['solves']}"
        ck = lp["contraction"]
        assert row["fs-CLF met"] == ("-" if ck is None else f"{ck['met']}/{ck['checked']}")
        assert float(row["max |x|"]) == pytest.approx(max(lp["max_abs_x"]), rel=1e-2)
    assert "WARNING" not in out
    assert cli.main(["inspect", str(sim_run), "--topics"]) == 0
    out = capsys.readouterr().out
    assert "Topics:         28\n" in out and "per simulated s" in out
    assert "/loop/alg2-perturbed/state" in out
    assert cli.main(["inspect", str(sim_run), "--loop", "alg2-perturbed"]) == 0
    out = capsys.readouterr().out
    assert "Loop alg2-perturbed (index 3): algorithm 2, M 6" in out
    assert "infeasible" in out and "solver time p50" in out
    assert "over t >= 6; final V" in out  # the window is named where it is used
    one = run_json(capsys, str(sim_run), "--loop", "alg2-perturbed")
    assert list(one["loops"]) == ["alg2-perturbed"]


def test_the_nodes_warnings_and_errors_are_counted_and_quoted(sim_run, tmp_path, capsys):
    """A node's log lines of WARNING and above (a real-time node that imported a module
    inside a tick, a plant that stopped short of the run) reach nobody but the recording:
    a run's node logs are removed when it succeeds. ``ncs inspect`` counts them and quotes
    the first; INFO lines are not counted, and a run without any says nothing."""
    from schemas.foxglove import Log as FoxgloveLog
    from schemas.foxglove import LogLevel
    from schemas.messages import encode

    clean = run_json(capsys, str(sim_run))
    assert clean["node_logs"] == {"warnings": 0, "errors": 0, "first": []}
    with open(sim_run, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    out = tmp_path / "warned.mcap"
    lines = [  # node, level, message, when (after the first message)
        ("scheduler", LogLevel.INFO, "scheduler READY", 1),
        ("scheduler", LogLevel.WARNING, "scheduler imported during the run: numpy.random", 2),
        ("plant/alg1-nominal", LogLevel.ERROR, "plant/alg1-nominal: the recorder is gone", 3),
    ]
    with RecordingWriter(out, metadata=meta) as w:
        first = None
        for topic, schema, log_time, data in raw_messages(sim_run):
            first = log_time if first is None else first
            w.write(topic, schema, data, log_time_ns=log_time)
        for node, level, text, dt in lines:
            msg = FoxgloveLog(stamp_ns=first + dt, level=level, message=text, name=node)
            w.write(
                keys.topic(keys.log("sim", node)), "foxglove.Log", encode(msg),
                log_time_ns=first + dt,
            )  # fmt: skip
    logs = run_json(capsys, str(out))["node_logs"]
    assert (logs["warnings"], logs["errors"]) == (1, 1)
    assert [(x["node"], x["level"], x["message"]) for x in logs["first"]] == [
        (n, LogLevel(lv).name, text) for n, lv, text, _ in lines[1:]
    ]
    assert cli.main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Node warnings: 1, errors: 1\n" in text
    assert "  WARNING scheduler: scheduler imported during the run: numpy.random\n" in text
    assert cli.main(["inspect", str(sim_run)]) == 0
    assert "Node warnings" not in capsys.readouterr().out


def test_a_mistyped_loop_gets_a_suggestion(sim_run, capsys):
    capsys.readouterr()
    assert cli.main(["inspect", str(sim_run), "--loop", "alg2-pertrubed"]) == 2
    err = capsys.readouterr().err
    assert "no loop named 'alg2-pertrubed'; did you mean 'alg2-perturbed'?" in err
    assert "(loops: alg1-nominal, alg1-perturbed, " in err


def test_invalid_and_undecodable_messages_are_counted(sim_run, tmp_path, caplog):
    out = tmp_path / "garbage.mcap"
    with open(sim_run, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    state = "/loop/alg1-nominal/state"
    with RecordingWriter(out, metadata=meta) as w:
        for topic, schema, log_time, data in raw_messages(sim_run):
            w.write(topic, schema, data, log_time_ns=log_time)
        w.write(state + "/_invalid", "", b"\x00garbage", log_time_ns=log_time)  # as the recorder
        w.write(state, "ncs.v1.PlantState", b"\xff\xff\xff", log_time_ns=log_time)
    report = inspect_recording(out)
    assert report["invalid_messages"] == 1
    assert report["topics"][state + "/_invalid"]["schema"] == ""
    assert report["topics"][state]["undecodable"] == 1
    assert report["topics"][state]["count"] == 37
    assert report["loops"]["alg1-nominal"]["states"] == 36
    assert any("not valid" in r.getMessage() for r in caplog.records)


# --------------------------------------------------------------------------- ros2 bag info


def container(path: Path) -> dict:
    """What ``ros2 bag info`` shows of a complete file, read with the mcap library."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        names = [m.name for m in reader.iter_metadata()]
        run_meta = next((m.metadata for m in reader.iter_metadata() if m.name == "run"), {})
    stats = summary.statistics
    cis = summary.chunk_indexes
    assert stats.chunk_count == len(cis)
    comp = sum(ci.compressed_size for ci in cis)
    uncomp = sum(ci.uncompressed_size for ci in cis)
    return {
        "profile": header.profile,
        "library": header.library,
        "chunks": stats.chunk_count,
        "chunk_compression": dict(Counter(ci.compression for ci in cis)),
        "compressed_bytes": comp,
        "uncompressed_bytes": uncomp,
        "compression_ratio": uncomp / comp,
        "metadata": list(dict.fromkeys(names)),
        "attachments": stats.attachment_count,
        "start_ns": stats.message_start_time,
        "end_ns": stats.message_end_time,
        "messages": stats.message_count,
        "wall_start_ns": min(ns for ns in publish_times(path) if ns),
        "wall_end_ns": max(publish_times(path)),
        "log_time": run_meta.get("log_time"),
    }


def utc_text(ns: int) -> tuple[str, str]:
    """(ISO 8601 UTC to the ns, ``seconds.nanoseconds``) by the time module, not datetime."""
    sec, frac = ns // 10**9, ns % 10**9
    return time.strftime(
        "%Y-%m-%dT%H:%M:%S", time.gmtime(sec)
    ) + f".{frac:09d}Z", f"{sec}.{frac:09d}"


def check_container(report: dict, want: dict) -> None:
    f = report["file"]
    for key in (
        "profile",
        "library",
        "chunks",
        "chunk_compression",
        "compressed_bytes",
        "uncompressed_bytes",
        "metadata",
        "attachments",
    ):
        assert f[key] == want[key], key
    assert f["compression_ratio"] == pytest.approx(want["compression_ratio"], rel=1e-12)
    assert f["compression"] == sorted(want["chunk_compression"])
    assert report["start_ns"] == want["start_ns"] and report["end_ns"] == want["end_ns"]
    # dates are the wall clock: publish times, whatever the log time is
    assert report["start_utc"] == utc_text(want["wall_start_ns"])[0]
    assert report["end_utc"] == utc_text(want["wall_end_ns"])[0]
    assert report["messages"] == want["messages"]


def text_fields(text: str) -> dict[str, str]:
    """The ``Key: value`` lines of the text report."""
    out = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and not line.startswith(" "):
            out[key] = value.strip()
    return out


def check_container_text(text: str, want: dict) -> None:
    head = text_fields(text)
    profile = want["profile"] or "none"
    assert head["Storage"] == f"MCAP, profile {profile}, library {want['library']}"
    (kind,) = want["chunk_compression"]
    assert head["Chunks"].startswith(f"{want['chunks']} ({kind}): ")
    assert head["Chunks"].endswith(f"ratio {want['compression_ratio']:.2f}")
    assert head["Metadata"] == ", ".join(want["metadata"])
    for key in ("start", "end"):
        iso, epoch = utc_text(want[f"wall_{key}_ns"])
        assert head[key.title()] == f"{iso[:10]} {iso[11:-1]} UTC ({epoch})"
    d = want["end_ns"] - want["start_ns"]
    w = want["wall_end_ns"] - want["wall_start_ns"]
    wall = f"{w // 10**9}.{w % 10**9:09d} s"
    if want["log_time"] == "simulated":
        assert head["Duration"].startswith(f"{d // 10**9}.{d % 10**9:09d} s simulated (")
        assert head["Duration"].endswith(f", {wall} on the wall clock")
    else:
        assert head["Duration"] == f"{wall} (wall clock)"
    assert head["Messages"] == str(want["messages"])


def test_container_facts_as_ros2_bag_info(sim_run, chunked_run, capsys):
    for path in (sim_run, chunked_run):
        want = container(path)
        check_container(run_json(capsys, str(path)), want)
        capsys.readouterr()
        assert cli.main(["inspect", str(path)]) == 0
        check_container_text(capsys.readouterr().out, want)
    many = container(chunked_run)
    assert many["chunks"] > 4 and many["metadata"] == ["run", "scenario", "versions"]
    assert container(sim_run)["chunks"] == 1


# --------------------------------------------------------------------------- damaged files


def cut(src: Path, dest: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dest.write_bytes(data[: int(len(data) * fraction)])
    return dest


def test_chunked_copy_reads_the_same(sim_run, chunked_run):
    a, b = inspect_recording(sim_run), inspect_recording(chunked_run)
    assert a["loops"] == b["loops"] and a["topics"] == b["topics"]


def test_truncated_file_is_read_as_far_as_intact(chunked_run, tmp_path, capsys, caplog):
    short = cut(chunked_run, tmp_path / "cut.mcap", 0.5)  # inside the chunks, before the summary
    report = run_json(capsys, str(short), code=1)  # a file cut short: its numbers are partial
    f = report["file"]
    assert f["truncated"] is True
    assert any("stopped reading" in w for w in f["warnings"]), f["warnings"]
    assert any("footer" in r.getMessage() for r in caplog.records)  # and logged to stderr
    chunks: list[Chunk] = []
    want = intact_counts(short, chunks)
    assert 0 < sum(want.values()) < expected(chunked_run)["messages"]
    assert {t: v["count"] for t, v in report["topics"].items()} == dict(want)
    assert report["file"]["compression"] == ["zstd"]
    # the container facts of the intact part: chunks, their bytes, header, metadata
    assert 0 < f["chunks"] == len(chunks) < container(chunked_run)["chunks"]
    assert f["compressed_bytes"] == sum(len(c.data) for c in chunks)
    assert f["uncompressed_bytes"] == sum(c.uncompressed_size for c in chunks)
    whole = container(chunked_run)
    assert (f["profile"], f["library"], f["metadata"]) == (
        whole["profile"],
        whole["library"],
        whole["metadata"],
    )
    assert all(v["encoding"] == "protobuf" for v in report["topics"].values())
    assert report["ticks_done"] is None and report["stop_reason"] is None
    for name, lp in report["loops"].items():  # the loop numbers cover what was read
        assert lp["states"] == want.get(f"/loop/{name}/state", 0)
    capsys.readouterr()
    assert cli.main(["inspect", str(short)]) == 1
    text = capsys.readouterr().out
    assert text.startswith("WARNING: ") and "truncated" in text


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.999])
def test_any_cut_reads_without_error(sim_run, chunked_run, tmp_path, fraction):
    short = cut(chunked_run, tmp_path / "cut.mcap", fraction)
    report = inspect_recording(short)
    assert report["file"]["truncated"] is True
    assert report["messages"] == sum(intact_counts(short).values())
    small = cut(sim_run, tmp_path / "cut-one-chunk.mcap", fraction)  # one chunk
    assert inspect_recording(small)["messages"] == sum(intact_counts(small).values())


def test_damaged_chunk_in_indexed_file_keeps_what_came_before(chunked_run, tmp_path):
    data = bytearray(chunked_run.read_bytes())
    with open(chunked_run, "rb") as fh:
        summary = make_reader(fh).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
    assert len(chunks) > 4
    victim = chunks[len(chunks) // 2]
    mid = victim.chunk_start_offset + victim.chunk_length // 2
    data[mid : mid + 64] = bytes(64)
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    report = inspect_recording(bad)
    assert report["file"]["truncated"] is True
    assert report["file"]["warnings"]
    assert 0 < report["messages"] < expected(chunked_run)["messages"]
    assert any("damaged" in w for w in report["file"]["warnings"])


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty"),
        (os.urandom(4096), "not an MCAP file"),
        (b"PK\x03\x04" + bytes(100), "not an MCAP file"),
    ],
)
def test_not_mcap_is_exit_2(content, message, tmp_path, capsys):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    capsys.readouterr()
    assert cli.main(["inspect", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""


def test_missing_file_is_exit_2(tmp_path, capsys):
    assert cli.main(["inspect", str(tmp_path / "nope.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_magic_then_garbage_warns(tmp_path):
    path = tmp_path / "garbage.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + os.urandom(2000))
    report = inspect_recording(path)
    assert report["file"]["truncated"] is True and report["file"]["warnings"]
    assert report["messages"] == 0 and report["loops"] == {} and report["ticks"] == 0


# --------------------------------------------------------------------------- real processes


def ncs_run(scenario: Path, out: Path, *extra: str) -> Path:
    proc = subprocess.run(
        [str(NCS), "run", str(scenario), "--out", str(out), "--no-progress", *extra],
        capture_output=True,
        text=True,
        timeout=180,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    # the final summary: what the scheduler and the recorder said last, as recorded
    statuses = {
        st.node: st.detail
        for _t, _s, _ns, data in open_recording(out).iter()
        if _t in ("/node/scheduler", "/node/recorder")
        for st in [decode(NodeStatus, data)]
        if st.state == NodeState.DONE
    }
    for node, detail in statuses.items():
        assert f"  {node}: {detail.strip()}" in proc.stdout.splitlines(), proc.stdout
    assert "count check ok" in statuses.get("recorder", "")
    return out


@pytest.mark.integration
def test_bus_run_with_drops_and_delays(tmp_path, capsys):
    scen = lossy_scenario(ROOT / "scenarios" / "round-robin.toml", tmp_path / "rr-lossy.toml")
    rec = ncs_run(scen, tmp_path / "rr-lossy.mcap", "--ticks", "30")
    report = run_json(capsys, str(rec))
    want = expected(rec)
    check_against_oracle(report, want)
    check_container(report, container(rec))
    assert report["kind"] == "bus" and report["stop_reason"] == "completed"
    assert sum(lp["dropped"] + lp["delayed"] for lp in want["loops"].values()) > 0
    # lockstep: log time is simulated, tick 0 at the origin, the last tick t = ticks_done
    period = report["tick_period_ns"]
    with open(rec, "rb") as f:
        run = next(m.metadata for m in make_reader(f).iter_metadata() if m.name == "run")
    assert report["log_time"] == "simulated" and report["ticks_done"] == 30
    assert report["start_ns"] == int(run["log_time_origin_ns"])
    assert report["duration_s"] == pytest.approx(30 * period / 1e9)
    assert report["topics"]["/clock/tick"]["rate_hz"] == pytest.approx(30 / (30 * period / 1e9))
    assert report["wall_duration_s"] > 0 and report["wall_start_ns"] >= report["start_ns"]
    # the recorder counted every message but its own final status and log line
    assert report["recording"]["counted"] == report["messages"] - 2
    assert any(t.endswith("/node/scheduler") for t in report["topics"])


@pytest.mark.integration
def test_realtime_run_reports_deadline_misses(tmp_path, capsys):
    rec = ncs_run(
        ROOT / "scenarios" / "round-robin.toml",
        tmp_path / "rt.mcap",
        "--ticks",
        "20",
        "--mode",
        "realtime",
        "--tick-period",
        "0.01",
    )
    report = run_json(capsys, str(rec))
    want = expected(rec)
    check_against_oracle(report, want)
    assert report["mode"] == "realtime" and report["log_time"] == "wall"
    assert report["duration_s"] == pytest.approx(report["wall_duration_s"], abs=0.2)
    capsys.readouterr()
    assert cli.main(["inspect", str(rec)]) == 0
    rows = loop_rows(capsys.readouterr().out)
    assert {n: r["late"] for n, r in rows.items()} == {
        n: str(lp["deadline_misses"]) for n, lp in report["loops"].items()
    }
    assert cli.main(["inspect", str(rec), "--loop", "loop-a"]) == 0
    text = capsys.readouterr().out
    assert "  deadlines    " in text and "  hops         after the tick: x(t) sent p50" in text
    # the hops, from the raw messages: x(t) sent and the reply's solve done, after the tick
    # start the plant samples at (the end of the tick it was given, minus one period)
    period = report["tick_period_ns"]
    start: dict[tuple[int, int], int] = {}
    stamp: dict[tuple[int, int], int] = {}
    sent: dict[int, list[int]] = defaultdict(list)
    ready: dict[int, list[int]] = defaultdict(list)
    for topic, _schema, _ns, data in open_recording(rec).iter(log_time_order=False):
        if topic.endswith("/measurement"):
            m = decode(Measurement, data)
            start[m.loop, m.t] = m.solve_deadline_ns - period
            stamp[m.loop, m.t] = m.stamp_ns
            sent[m.loop].append(m.stamp_ns - start[m.loop, m.t])
    for topic, _schema, _ns, data in open_recording(rec).iter(log_time_order=False):
        if topic.endswith("/reply"):
            r = decode(ControllerReply, data)
            solve = r.stats.solve_time_ns if r.stats is not None else 0
            ready[r.loop].append(r.stamp_ns + solve - start[r.loop, r.t])
            # taken up after it was sent (one clock on one machine)
            assert r.stamp_ns >= stamp[r.loop, r.t], (r.loop, r.t)
    for lp in report["loops"].values():
        hops, i = lp["hops_ms"], lp["index"]
        assert hops["deadline_ms"] == pytest.approx(period / 1e6)
        for got, want in ((hops["measurement"], sent[i]), (hops["reply"], ready[i])):
            assert got["n"] == len(want) > 0
            p50, p99 = np.percentile(np.array(want) / 1e6, [50, 99])
            assert (got["p50"], got["p99"]) == pytest.approx((p50, p99), rel=1e-12)
