"""Recordings made by earlier versions still read: inspect, export and view of a file that
the code of commit 83c7658 recorded (tests/data/README.md)."""

from __future__ import annotations

import csv
import io
import json
import math
import time
from pathlib import Path

from busutil import export_csv, simulate_csv
from mcap.reader import make_reader

from ncs import cli

DATA = Path(__file__).resolve().parent / "data"
ROOT = Path(__file__).resolve().parents[1]
OLD_RR = DATA / "round-robin-12-v0.mcap"


# The recording was made with the SQP solver of its day, which stopped at a tolerance; the
# exact QCQP path of controller_node/qcqp.py moves the states it computes by up to ~1e-9.
STATE_TOL = 1e-7


def _rows(text: str) -> list[list[str]]:
    return list(csv.reader(io.StringIO(text)))


def _same_cell(old: str, new: str) -> bool:
    try:
        a, b = float(old), float(new)
    except ValueError:
        return old == new
    return math.isclose(a, b, rel_tol=STATE_TOL, abs_tol=STATE_TOL)


def test_old_recording_exports_what_simulate_computes_today() -> None:
    old = _rows(export_csv(OLD_RR))
    new = _rows(simulate_csv(ROOT / "scenarios" / "round-robin.toml", 12))
    assert old[0] == new[0] and len(old) == len(new) > 30
    bad = [
        (i, o, n)
        for i, (ro, rn) in enumerate(zip(old, new, strict=True))
        for o, n in zip(ro, rn, strict=True)
        if not _same_cell(o, n)
    ]
    assert not bad, bad[:5]


def test_old_recording_inspects(capsys) -> None:
    assert cli.main(["inspect", str(OLD_RR), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["run_id"] == "r20261216000000-0ld000"
    assert report["ticks"] == 12 and report["stop_reason"] == "completed"
    assert list(report["loops"]) == ["loop-a", "loop-b", "loop-c"]
    assert [lp["grants"] for lp in report["loops"].values()] == [4, 4, 4]
    assert not report["file"]["truncated"]
    with open(OLD_RR, "rb") as f:  # the container facts, as the mcap library reads them
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        names = [m.name for m in reader.iter_metadata()]
    assert report["file"]["library"] == header.library
    assert report["file"]["profile"] == header.profile
    assert report["file"]["metadata"] == names == ["run", "scenario", "versions", "recorder"]
    assert report["file"]["chunks"] == summary.statistics.chunk_count
    assert report["file"]["uncompressed_bytes"] == sum(
        ci.uncompressed_size for ci in summary.chunk_indexes
    )
    assert report["start_ns"] == summary.statistics.message_start_time
    assert report["end_ns"] == summary.statistics.message_end_time
    sec = summary.statistics.message_start_time // 10**9
    assert report["start_utc"].startswith(time.strftime("%Y-%m-%dT%H:%M:%S.", time.gmtime(sec)))


def test_old_recording_views(tmp_path) -> None:
    out = tmp_path / "old.rrd"
    assert cli.main(["view", str(OLD_RR), "--save", str(out)]) == 0
    assert out.stat().st_size > 1000
