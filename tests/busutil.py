"""Helpers for tests that run real processes over Zenoh and read their MCAP back."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
from collections import Counter, defaultdict
from pathlib import Path

from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from ncs.analysis.load import read_run
from ncs.analysis.table import write_csv
from recording.reader import open_recording
from schemas.messages import decode

ROOT = Path(__file__).resolve().parents[1]


def messages(path: Path, suffix: str | None = None) -> list[tuple[str, object]]:
    """(topic, decoded message) of a recording, in log-time order, optionally by topic suffix."""
    rec = open_recording(path)
    out = []
    for topic, schema, _t, data in rec.iter():
        if suffix is not None and not topic.endswith(suffix):
            continue
        if not schema:
            continue
        out.append((topic, decode(schema, data)))
    return out


def by_loop(path: Path, suffix: str) -> dict[str, list]:
    out: dict[str, list] = defaultdict(list)
    for topic, msg in messages(path, suffix):
        out[topic.split("/")[-2]].append(msg)
    return out


def export_csv(path: Path) -> str:
    """What ``ncs export PATH --csv -`` prints."""
    import contextlib

    run = read_run(path, kinds={"state", "run_start"})
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        write_csv("-", [(lp.index, name, lp.states) for name, lp in run.loops.items()])
    return buf.getvalue()


def simulate_csv(scenario: Path, ticks: int | None = None) -> str:
    argv = [sys.executable, "-m", "ncs.cli", "simulate", str(scenario), "--csv", "-"]
    if ticks:
        argv += ["--ticks", str(ticks)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return r.stdout


def bus_run(scenario, out: Path, *, settings=None, run_id=None, on_start=None, **options):
    """``launch`` of ``scenario`` (a Scenario or a path) with ``settings`` over its ``[run]``
    (``{"run.ticks": 40}``) and the LaunchOptions ``options``; its RunReport."""
    from ncs.launch.launcher import launch
    from ncs.launch.plan import LaunchOptions
    from schemas import scenario as sc

    if not isinstance(scenario, sc.Scenario):
        scenario = sc.load(scenario)
    scenario = sc.with_settings(scenario, settings or {})
    return launch(
        scenario, out=out, run_id=run_id, options=LaunchOptions(**options), on_start=on_start
    )


def bus_run_beside(beside, scenario, out: Path, **kw):
    """``bus_run(scenario, out, **kw)`` with ``beside(done)`` in a thread of its own for the
    length of the run (an observer, an outsider): ``done`` is set once the run has ended, and
    the thread gets 10 s to leave."""
    done = threading.Event()
    th = threading.Thread(target=beside, args=(done,), daemon=True)
    th.start()
    try:
        return bus_run(scenario, out, **kw)
    finally:
        done.set()
        th.join(10)


def intact_counts(path: Path, chunks: list | None = None) -> Counter[str]:
    """Messages per topic before the first damage, by the mcap library's stream reader;
    the intact Chunk records are appended to ``chunks``."""
    counts: Counter[str] = Counter()
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk) and chunks is not None:
                    chunks.append(record)
                inner = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
                for r in inner:
                    if isinstance(r, Channel):
                        channels[r.id] = r.topic
                    elif isinstance(r, Message):
                        counts[channels[r.channel_id]] += 1
        except Exception:  # noqa: BLE001 - the damage: stop there
            pass
    return counts
