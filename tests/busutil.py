"""Helpers for tests that run real processes over Zenoh and read their MCAP back."""

from __future__ import annotations

import io
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from ncs.cli import write_csv
from ncs.export import read_states
from ncs.mcapio import open_recording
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
    names, states = read_states(path)
    buf = io.StringIO()
    _write(buf, names, states)
    return buf.getvalue()


def _write(buf, names, states) -> None:
    import contextlib

    with contextlib.redirect_stdout(buf):
        write_csv("-", names, states)


def simulate_csv(scenario: Path, ticks: int | None = None) -> str:
    argv = [sys.executable, "-m", "ncs.cli", "simulate", str(scenario), "--csv", "-"]
    if ticks:
        argv += ["--ticks", str(ticks)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    return r.stdout
