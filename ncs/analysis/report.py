"""The report of a recording (``ncs inspect``, ``--json``): what a control engineer asks next.

Per control loop: channel use, impairments, solver effort, closed-loop quality and the fs-CLF
checks; around them the run (mode, ticks, time) and, in the spirit of ``ros2 bag info``, the
file and its topics. :func:`summarize` returns the JSON object, whose every key is typed and
explained in :mod:`ncs.analysis.schema`; :mod:`ncs.analysis.text` prints it for people.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from datetime import UTC, datetime
from typing import Any, TypedDict

import numpy as np

from ncs.analysis.columns import LoopData, RunData
from ncs.analysis.contraction import block_checks, is_checked
from ncs.analysis.counts import loop_counts
from ncs.analysis.load import ALL_KINDS, read_run
from ncs.analysis.schema import (
    FORMAT,
    ChannelReport,
    Contraction,
    FileReport,
    HopPercentiles,
    Hops,
    LoopReport,
    NodeLogs,
    Percentiles,
    RecordingCheck,
    Report,
    TopicReport,
)
from schemas import keys
from schemas.errors import PartialRecording
from schemas.foxglove import LogLevel
from schemas.messages import ChannelEventKind, ReplyKind

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- summary


def percentiles(values: np.ndarray) -> Percentiles:
    """``{"p50", "p95", "max"}`` of ``values`` (numpy "linear"), ``None`` when empty."""
    if len(values) == 0:
        return {"p50": None, "p95": None, "max": None}
    p50, p95 = np.percentile(values, [50, 95])
    return {"p50": float(p50), "p95": float(p95), "max": float(np.max(values))}


def _hop_percentiles(ns: np.ndarray) -> HopPercentiles:
    if len(ns) == 0:
        return {"n": 0, "p50": None, "p99": None}
    p50, p99 = np.percentile(ns / 1e6, [50, 99])
    return {"n": int(len(ns)), "p50": float(p50), "p99": float(p99)}


def _hops(run: RunData, lp: LoopData) -> Hops | None:
    """When a real-time run's grants of ``lp`` went out, after the start of their tick (the
    end of the tick its measurement carries, minus a period); None in lockstep."""
    ms, rp = lp.measurements, lp.replies
    period = run.run_start.tick_period_ns if run.run_start is not None else 0
    live = ms.deadline_ns > 0
    if not period or not live.any():
        return None
    t, start = ms.t[live], ms.deadline_ns[live] - period
    at = np.searchsorted(t, rp.t).clip(0, len(t) - 1)
    mine = t[at] == rp.t  # replies to a measurement of the run (every one, normally)
    ready = rp.stamp_ns[mine] + rp.solve_time_ns[mine]  # solve_time 0 without a solve
    fraction = run.scenario.run.deadline_fraction if run.scenario is not None else 1.0
    return {
        "measurement": _hop_percentiles(ms.stamp_ns[live] - start),
        "reply": _hop_percentiles(ready - start[at[mine]]),
        "deadline_ms": period * fraction / 1e6,
    }


def _diverged_at(ev: Any, mine: np.ndarray) -> int | None:
    """The first tick whose state is not finite: the plant's DIVERGED event is logged at the
    tick whose step produced it."""
    sel = mine & (ev.kind == ChannelEventKind.DIVERGED)
    return int(ev.t[sel].min()) + 1 if sel.any() else None


def utc(ns: int | None) -> str | None:
    """``ns`` since the epoch as ISO 8601 UTC to the nanosecond, ``None`` for ``None``."""
    if ns is None:
        return None
    s, frac = divmod(ns, 1_000_000_000)
    return datetime.fromtimestamp(s, UTC).strftime("%Y-%m-%dT%H:%M:%S") + f".{frac:09d}Z"


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _contraction(lp: LoopData) -> Contraction | None:
    if not is_checked(lp.spec):
        return None
    ck = block_checks(lp)
    return {"checked": len(ck), "met": int(ck.met.sum())}


def _starts(rp: Any) -> dict[str, Any]:
    """The ``starts`` object of a loop (:class:`ncs.analysis.schema.Starts`)."""
    n = rp.starts if len(rp.starts) == len(rp) else np.zeros(len(rp), np.int64)
    sel = rp.has_stats & (n > 0)
    more = sel & (n > 1)
    extra = rp.starts_time_ns[more] if len(rp.starts_time_ns) == len(rp) else np.zeros(0)
    return {
        "solves": int(sel.sum()),
        "mean": float(n[sel].mean()) if sel.any() else None,
        "max": int(n[sel].max()) if sel.any() else None,
        "more_than_one": int(more.sum()),
        "extra_time_ms": percentiles(extra / 1e6),
    }


def _guard_notes(rp: Any) -> list[str]:
    return [f"t={t}: {note}" for t, note in zip(rp.t.tolist(), rp.guard, strict=True) if note]


def loop_summary(
    run: RunData, lp: LoopData, window: tuple[int | None, int | None] | None = None
) -> LoopReport:
    """The ``loops.<name>`` object of the JSON report (see the module docstring)."""
    spec, st, rp, ev = lp.spec, lp.states, lp.replies, run.events
    start, end = window if window is not None else (None, None)
    if start is None and window is None:
        start = spec.M if spec is not None else 0
    in_window = np.ones(len(st), bool)
    if start is not None:
        in_window &= st.t >= start
    if end is not None:
        in_window &= st.t < end
    xw = st.x[in_window] if len(st) else st.x
    mine = ev.loop == lp.index
    kinds = Counter(ev.kind[mine].tolist())
    miss = mine & (ev.kind == ChannelEventKind.DEADLINE_MISS)
    late = ev.lateness_ns[miss & (ev.lateness_ns > 0)]
    solved = rp.has_stats
    counts = loop_counts(st, rp)
    grants = sum(lp.index in g for g in run.ticks.granted)
    last = int(np.argmax(st.t)) if len(st) else None
    notes = _guard_notes(rp)
    return {
        "index": lp.index,
        "algorithm": spec.algorithm if spec else None,
        "M": spec.M if spec else None,
        "N": spec.N if spec else None,
        "c": spec.c if spec else None,
        "states": len(st),
        "grants": grants,
        "grants_used": int(np.sum(rp.kind == ReplyKind.SEQUENCE)),
        "grants_idle": int(np.sum(rp.kind == ReplyKind.UNUSED_GRANT)),
        "sequences_sent": int(np.sum(rp.kind == ReplyKind.SEQUENCE)),
        "dropped": kinds.get(int(ChannelEventKind.DROP), 0),
        "delayed": kinds.get(int(ChannelEventKind.DELAY), 0),
        "preempted": kinds.get(int(ChannelEventKind.PREEMPTED), 0),
        "stale_sequences": kinds.get(int(ChannelEventKind.STALE_SEQUENCE), 0),
        "skipped_measurements": int(
            ev.covered()[mine & (ev.kind == ChannelEventKind.SKIPPED_MEASUREMENT)].sum()
        ),
        "diverged_at": _diverged_at(ev, mine),
        "underruns": counts.underruns,
        "fallback_zero": counts.fallback_zero,
        "fallback_hold": counts.fallback_hold,
        "solves": counts.solves,
        "infeasible_solves": counts.infeasible,
        "deadline_cuts": counts.deadline_cuts,
        "solver_time_ms": percentiles(rp.solve_time_ns[solved] / 1e6),
        "starts": _starts(rp),
        "guard_fallbacks": len(notes),
        "guard_notes": notes[:3],
        "window": {"start_tick": start if start is not None else 0, "end_tick": end},
        "max_abs_x": [float(v) for v in np.abs(xw).max(axis=0)] if len(xw) else [],
        "cost": float(st.v.sum()),
        "cost_in_window": float(st.v[in_window].sum()),
        "final_tick": int(st.t[last]) if last is not None else None,
        "final_v": _finite(st.v[last]) if last is not None else None,
        "contraction": _contraction(lp),
        "deadline_misses": int(miss.sum()),
        "lateness_ms": percentiles(late / 1e6),
        "hops_ms": _hops(run, lp),
    }


def summarize(run: RunData, *, window: tuple[int | None, int | None] | None = None) -> Report:
    """The JSON report of a recording (:class:`~ncs.analysis.schema.Report`)."""
    meta = run.metadata.get("run", {})
    rs = run.run_start

    def meta_int(key: str, fallback: int | None) -> int | None:
        try:
            return int(meta[key])
        except (KeyError, ValueError):
            return fallback

    times = _times(run)
    stop = run.run_stop
    versions = dict(run.metadata.get("versions", {})) or (
        dict(rs.versions) if rs is not None else {}
    )
    return {
        "format": FORMAT,
        "file": _file_report(run),
        "run_id": run.run_id,
        "kind": meta.get("kind"),
        "scenario": meta.get("scenario_path") or (rs.scenario_path if rs is not None else None),
        "mode": run.mode,
        "seed": meta_int("seed", rs.seed if rs is not None else None),
        "tick_period_ns": meta_int("tick_period_ns", rs.tick_period_ns if rs is not None else None),
        "deadline_fraction": run.scenario.run.deadline_fraction if run.scenario else None,
        "max_lead": run.scenario.run.max_lead if run.scenario else None,
        "settings": dict(run.scenario.settings) if run.scenario else {},
        "ticks": len(run.ticks) if len(run.ticks) else run.count("tick"),
        "ticks_planned": meta_int("ticks", rs.ticks if rs is not None else None),
        "ticks_done": stop.ticks_done if stop is not None else None,
        "stop_reason": stop.reason if stop is not None else None,
        **times,
        "messages": run.messages,
        "invalid_messages": sum(
            td.count for td in run.topics.values() if keys.is_invalid(td.topic)
        ),
        "versions": versions,
        "recording": recording_check(run.metadata, damaged=run.truncated),
        "topics": _topics(run, times["duration_s"]),
        "channel": _channel(run),
        "node_logs": _node_logs(run),
        "loops": {name: loop_summary(run, lp, window) for name, lp in run.loops.items()},
    }


NODE_LINES = 10  # the node log lines of WARNING and above a report quotes


def _node_logs(run: RunData) -> NodeLogs:
    bad = [r for r in run.logs if r[2] >= LogLevel.WARNING]
    return {
        "warnings": sum(1 for r in bad if r[2] == LogLevel.WARNING),
        "errors": sum(1 for r in bad if r[2] > LogLevel.WARNING),
        "first": [
            {"node": node, "level": _level_name(level), "wall_ns": stamp, "message": text}
            for node, stamp, level, text, _ in bad[:NODE_LINES]
        ],
    }


def _level_name(level: int) -> str:
    try:
        return LogLevel(level).name
    except ValueError:
        return str(level)


class _Times(TypedDict):
    log_time: str | None
    start_ns: int | None
    end_ns: int | None
    duration_s: float
    wall_start_ns: int | None
    wall_end_ns: int | None
    wall_duration_s: float
    start_utc: str | None
    end_utc: str | None


def _times(run: RunData) -> _Times:
    """When the run happened: its log-time span (simulated in lockstep) and, from publish
    times, its wall clock (a file without publish times: its log times)."""
    rule = run.metadata.get("run", {}).get("log_time")
    wall_start, wall_end = run.wall_start_ns, run.wall_end_ns
    if wall_start is None or wall_end is None:
        wall_start, wall_end = run.start_ns, run.end_ns

    def span(a: int | None, b: int | None) -> float:
        return (b - a) / 1e9 if a is not None and b is not None else 0.0

    return {
        "log_time": rule,
        "start_ns": run.start_ns,
        "end_ns": run.end_ns,
        "duration_s": span(run.start_ns, run.end_ns),
        "wall_start_ns": wall_start,
        "wall_end_ns": wall_end,
        "wall_duration_s": span(wall_start, wall_end),
        "start_utc": utc(wall_start),
        "end_utc": utc(wall_end),
    }


def _file_report(run: RunData) -> FileReport:
    info = run.file_info
    return {
        "path": run.path,
        "size_bytes": run.size_bytes,
        "compression": run.compression,
        "truncated": run.truncated,
        "warnings": list(run.warnings),
        "profile": info.profile,
        "library": info.library,
        "chunks": info.chunks,
        "chunk_compression": dict(sorted(info.compression.items())),
        "compressed_bytes": info.compressed_bytes,
        "uncompressed_bytes": info.uncompressed_bytes,
        "compression_ratio": info.compression_ratio,
        "metadata": list(info.metadata_names),
        "attachments": info.attachments,
    }


def _topics(run: RunData, duration_s: float) -> dict[str, TopicReport]:
    out: dict[str, TopicReport] = {}
    for name in sorted(run.topics):
        td = run.topics[name]
        out[name] = {
            "count": td.count,
            "rate_hz": td.count / duration_s if duration_s > 0 else None,
            "schema": td.schema,
            "encoding": td.encoding,
            "first_ns": min(td.log_ns) if td.log_ns else None,
            "last_ns": max(td.log_ns) if td.log_ns else None,
            "undecodable": td.undecodable,
        }
    return out


def _channel(run: RunData) -> ChannelReport:
    kinds = Counter(run.events.kind.tolist())
    return {
        "idle_slots": kinds.get(int(ChannelEventKind.IDLE_SLOT), 0),
        "deadline_misses": kinds.get(int(ChannelEventKind.DEADLINE_MISS), 0),
        "events": {k.name: kinds.get(int(k), 0) for k in ChannelEventKind if k},
    }


def recording_check(
    metadata: dict[str, dict[str, str]], *, damaged: bool = False
) -> RecordingCheck:
    """The ``recording`` object of the report: what the recorder said of its file, and
    whether the file still reads whole (``damaged``: never complete then, whatever the
    recorder's check said when it closed the file)."""
    rec = metadata.get("recorder")
    if rec is None:
        return {
            "complete": False if damaged else None,
            "damaged": damaged,
            "count_check": None,
            "missing": [],
            "nodes_without_final_status": [],
            "stop_reason": None,
            "counted": None,
        }
    check = rec.get("count_check") or None
    counted = rec.get("messages", "")
    return {
        "counted": int(counted) if counted.isdigit() else None,
        "complete": check == "ok" and not damaged,
        "damaged": damaged,
        "count_check": check,
        "missing": [m for m in rec.get("missing", "").split("; ") if m],
        "nodes_without_final_status": [
            n for n in rec.get("nodes_without_final_status", "").split(",") if n
        ],
        "stop_reason": rec.get("stop_reason") or None,
    }


def partial_reasons(run: RunData) -> list[str]:
    """Why ``run`` does not hold its whole run: the file is cut short or damaged (what
    reading it found), or its recorder's check failed; empty when it is whole."""
    reasons = []
    if run.truncated:
        where = run.warnings[-1].removeprefix(f"{run.path}: ") if run.warnings else ""
        reasons.append("the file is truncated or damaged" + (f" ({where})" if where else ""))
    check = recording_check(run.metadata)
    if check["complete"] is False:
        why = "; ".join(check["missing"][:2] + check["nodes_without_final_status"][:2])
        reasons.append(
            f"its recorder's count check is {check['count_check'] or 'missing'}"
            + (f" ({why})" if why else "")
        )
    return reasons


def require_whole(run: RunData, *, partial: bool, doing: str) -> None:
    """PartialRecording naming why ``run`` is not whole, unless ``partial``: then the
    reasons are logged as a warning and ``doing`` goes on with the intact part."""
    reasons = partial_reasons(run)
    if not reasons:
        return
    text = f"{run.path}: not the whole run: {'; '.join(reasons)}"
    if partial:
        log.warning("%s; %s covers only its intact part (--partial)", text, doing)
        return
    raise PartialRecording(
        f"{text}. The {doing} would cover only part of the run: give --partial to "
        f"accept that, or see `ncs inspect {run.path}`"
    )


def json_safe(obj: Any) -> Any:
    """``obj`` with non-finite floats (a diverged loop) replaced by ``None`` (JSON null)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def inspect_recording(
    path: str | os.PathLike[str], *, window: tuple[int | None, int | None] | None = None
) -> Report:
    """Read ``path`` and return its JSON report (the work behind ``ncs inspect``)."""
    return summarize(read_run(path, kinds=ALL_KINDS | {"measurement"}), window=window)
