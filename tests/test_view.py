"""``ncs view --save`` read back with Rerun's own reader, and :class:`LiveLogger`.

The .rrd is opened with ``rerun.chunk.RrdReader`` (Rerun 0.41's reader of RRD files): its
recording store must hold the entities named after the topics, both timelines, and as many
rows per loop as the raw MCAP holds messages; its blueprint store the overview and the
per-loop views.
"""

from __future__ import annotations

import os
import tomllib
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from mcap.reader import make_reader
from rerun.chunk import RrdReader

from ncs import cli
from ncs.viz.live import LiveLogger
from ncs.viz.style import Paths, block_bound
from schemas import keys
from schemas.messages import ChannelEventKind, ReplyKind, SolveStatus, decode

ROOT = Path(__file__).resolve().parents[1]
IMPAIRMENTS = "drop_probability = 0.2\ndelay_probability = 0.3\ndelay_ticks = 1\n"
TICKS = 30


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sim")
    text = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")
    scen = d / "paper-lossy.toml"
    scen.write_text(text.replace("[channel]\n", "[channel]\n" + IMPAIRMENTS, 1), encoding="utf-8")
    out = d / "paper-lossy.mcap"
    assert (
        cli.main(["simulate", str(scen), "--ticks", str(TICKS), "--out", str(out), "--no-progress"])
        == 0
    )
    return out


@pytest.fixture(scope="module")
def rrd(sim_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rrd") / "paper-lossy.rrd"
    assert cli.main(["view", str(sim_run), "--save", str(out)]) == 0
    return out


def raw(path: Path) -> dict:
    """Decoded messages of the recording grouped as the view groups them."""
    out = {
        "states": defaultdict(list),
        "replies": defaultdict(list),
        "events": [],
        "ticks": [],
        "names": [],
        "ordered": [],
    }
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            msg = decode(schema.name, message.data)
            out["ordered"].append((channel.topic, msg, message.log_time))
            kind, loop = keys.parse_topic(channel.topic)[1:]
            if kind == "state":
                out["states"][loop].append(msg)
            elif kind == "reply":
                out["replies"][loop].append(msg)
            elif kind == "channel_event":
                out["events"].append(msg)
            elif kind == "tick":
                out["ticks"].append(msg)
            elif kind == "run_start":
                out["names"] = list(msg.loops)
    out["c"] = {lp["name"]: lp["c"] for lp in tomllib.loads(meta["scenario"]["toml"])["loops"]}
    return out


def rows_and_timelines(path: Path) -> tuple[Counter, dict[str, set[str]]]:
    """Non-static rows per entity and the timelines they are on, by Rerun's reader."""
    rows: Counter[str] = Counter()
    timelines: dict[str, set[str]] = defaultdict(set)
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
            timelines[chunk.entity_path.lstrip("/")].update(chunk.timeline_names)
    return rows, timelines


def expected_rows(r: dict) -> Counter:
    """Rows per entity the view must write, from the raw messages."""
    p = Paths("")
    want: Counter[str] = Counter()
    for i, name in enumerate(r["names"]):
        sts = r["states"][name]
        solved = [x for x in r["replies"][name] if x.stats is not None]
        starts = [
            x.t for x in solved if x.kind is ReplyKind.SEQUENCE and x.stats.problem == "OCP-1"
        ]
        for entity in (p.x(name), p.u(name), p.v(name)):
            want[entity] = len(sts)
        if starts:
            have = {s.t for s in sts}
            want[p.bound(name)] = sum(
                1
                for s in sts
                if any(b <= s.t for b in starts) and max(b for b in starts if b <= s.t) in have
            )
        want[p.solve_time(name)] = len(solved)
        n_bad = sum(x.stats.status is not SolveStatus.OPTIMAL for x in solved)
        if n_bad:
            want[p.infeasible(name)] = n_bad
        want[p.grant(name)] = sum(i in t.granted for t in r["ticks"])
    for kind, n in Counter(e.kind for e in r["events"]).items():
        want[p.event_kind(kind)] = n
    want[p.event] = len(r["events"])
    return +want


def test_rrd_holds_entities_timelines_and_rows(sim_run, rrd):
    r = raw(sim_run)
    rows, timelines = rows_and_timelines(rrd)
    rows.pop("__properties", None)
    want = expected_rows(r)
    assert dict(rows) == dict(want)
    for entity in want:
        assert timelines[entity] == {"tick", "wall_time"}, entity
    for name in r["names"]:  # one row per tick per loop
        assert rows[f"loop/{name}/state/x"] == TICKS
    kinds = {e.kind for e in r["events"]}
    assert {ChannelEventKind.DROP, ChannelEventKind.DELAY} <= kinds


def test_rrd_values_are_the_recorded_ones(sim_run, rrd):
    r = raw(sim_run)
    name = "alg2-perturbed"
    p = Paths("")
    got: dict[str, dict[int, list[float]]] = defaultdict(dict)
    for chunk in RrdReader(rrd).stream():
        path = chunk.entity_path.lstrip("/")
        if chunk.is_static or path not in (p.x(name), p.v(name), p.bound(name)):
            continue
        batch = chunk.to_record_batch()
        for t, vals in zip(
            batch.column("tick").to_pylist(),
            batch.column("Scalars:scalars").to_pylist(),
            strict=True,
        ):
            got[path][t] = vals
    states = {s.t: s for s in r["states"][name]}
    assert {t: tuple(v) for t, v in got[p.x(name)].items()} == {t: s.x for t, s in states.items()}
    assert {t: v[0] for t, v in got[p.v(name)].items()} == {t: s.v for t, s in states.items()}
    starts = sorted(
        x.t
        for x in r["replies"][name]
        if x.kind is ReplyKind.SEQUENCE and x.stats is not None and x.stats.problem == "OCP-1"
    )
    assert starts == list(range(0, TICKS, 6))  # Algorithm 2: OCP-1 at every block start
    c = r["c"][name]
    for t, v in got[p.bound(name)].items():
        t_b = max(b for b in starts if b <= t)
        assert v[0] == pytest.approx(c * states[t_b].v, rel=1e-15)


def test_block_bound_skips_ticks_without_block():
    t = np.array([0, 1, 2, 3, 4, 5, 7])
    v = np.array([10.0, 9, 8, 7, 6, 5, 4])
    mask, bound = block_bound(t, v, np.array([2, 6, 2]), 0.5)
    # ticks 0, 1: before the first block; 7: its block start (6) has no state
    assert mask.tolist() == [False, False, True, True, True, True, False]
    assert bound.tolist() == [4.0, 4.0, 4.0, 4.0]
    mask, bound = block_bound(t, v, np.array([], dtype=np.int64), 0.5)
    assert not mask.any() and len(bound) == 0


def test_blueprint_has_overview_and_one_tab_per_loop(sim_run, rrd):
    reader = RrdReader(rrd)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    summary = reader.stream(store=reader.blueprints()[0]).collect().summary()
    views = [
        line
        for line in summary.splitlines()
        if line.startswith("/view/") and "ViewContents" not in line.split()[0]
    ]
    containers = [line for line in summary.splitlines() if line.startswith("/container/")]
    loops = len(raw(sim_run)["names"])
    assert len(views) == 4 + 4 * loops  # overview: V, channel, solver time, event log
    assert any("active_tab" in line for line in containers)  # the tabs, overview first
    assert len(containers) == 1 + 1 + 1 + loops  # tabs, overview + its row, a tab per loop
    assert "TimePanelBlueprint:timeline" in summary


def test_truncated_and_foreign_files(sim_run, tmp_path, capsys):
    data = sim_run.read_bytes()
    short = tmp_path / "cut.mcap"
    short.write_bytes(data[: int(len(data) * 0.7)])
    out = tmp_path / "cut.rrd"
    assert cli.main(["view", str(short), "--save", str(out)]) == 0
    assert sum(rows_and_timelines(out)[0].values()) > 0
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(1000))
    capsys.readouterr()
    assert cli.main(["view", str(junk), "--save", str(tmp_path / "junk.rrd")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert cli.main(["view", str(sim_run), "--save", str(tmp_path / "x.png")]) == 2


def test_live_logger_logs_the_same_entities(sim_run, rrd, tmp_path):
    r = raw(sim_run)
    out = tmp_path / "live.rrd"
    stream = rr.RecordingStream("ncs-cosim-test", recording_id="live-test")
    stream.set_sinks(rr.FileSink(str(out)))
    live = LiveLogger(stream)
    for topic, msg, log_time in r["ordered"]:  # as the recorder gets them
        live.on_message(topic, msg, log_time)
    stream.flush()
    stream.disconnect()
    assert live.messages == len(r["ordered"])
    live_rows, live_timelines = rows_and_timelines(out)
    batch_rows, _ = rows_and_timelines(rrd)
    for rows in (live_rows, batch_rows):
        rows.pop("__properties", None)
    assert dict(live_rows) == dict(batch_rows)
    # Rerun adds its own log_time / log_tick to what is logged row by row
    assert all({"tick", "wall_time"} <= tl for tl in live_timelines.values())
    reader = RrdReader(out)
    assert len(reader.blueprints()) == 1  # sent once RunStart named the loops


def test_live_logger_takes_bytes_and_ignores_foreign_topics(tmp_path):
    from schemas.messages import PlantState, encode

    out = tmp_path / "bytes.rrd"
    stream = rr.RecordingStream("ncs-cosim-test", recording_id="bytes-test")
    stream.set_sinks(rr.FileSink(str(out)))
    live = LiveLogger(stream, loops=["a"], send_blueprint=False)
    live.on_message("not/an/ncs/key", object())
    st = PlantState(loop=0, t=3, stamp_ns=1, x=(1.0, 2.0), u=(0.5,), v=5.0, source=1)
    live.on_bytes(keys.state("r1", "a"), st.schema_name, encode(st), 1_000)
    stream.flush()
    stream.disconnect()
    rows, _ = rows_and_timelines(out)
    # stable entity paths: the run id is not in them
    assert rows["loop/a/state/x"] == 1 and rows["loop/a/state/V"] == 1
