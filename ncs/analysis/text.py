"""The human text of an ``ncs inspect`` report (:func:`ncs.analysis.report.summarize`)."""

from __future__ import annotations

import textwrap
from typing import Any

from ncs.analysis.schema import FileReport, LoopReport, Report

# --------------------------------------------------------------------------- text


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n} B"  # pragma: no cover


def _g(v: float | None, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def _pct(d: dict[str, float | None], unit: str) -> str:
    if d["max"] is None:
        return "-"
    return f"p50 {d['p50']:.3g} / p95 {d['p95']:.3g} / max {d['max']:.3g} {unit}"


def _storage(f: dict[str, Any]) -> str:
    if f["library"] is None:
        return "MCAP, header unreadable"
    return f"MCAP, profile {f['profile'] or 'none'}, library {f['library'] or '-'}"


def _chunks(f: dict[str, Any]) -> str:
    if not f["chunks"]:
        return "0" + (f", {f['attachments']} attachments" if f["attachments"] else "")
    kinds = ", ".join(
        f"{n} {c or 'uncompressed'}" if len(f["chunk_compression"]) > 1 else (c or "uncompressed")
        for c, n in f["chunk_compression"].items()
    )
    out = (
        f"{f['chunks']} ({kinds}): {_size(f['uncompressed_bytes'])} of records in "
        f"{_size(f['compressed_bytes'])}, ratio {f['compression_ratio']:.2f}"
    )
    if f["attachments"]:
        out += f"; {f['attachments']} attachments"
    return out


def _when(iso: str | None, ns: int | None) -> str:
    """``2026-12-16 10:52:31.123456789 UTC (1797424351.123456789)``, as ros2 bag info does."""
    if iso is None or ns is None:
        return "-"
    s, frac = divmod(ns, 1_000_000_000)
    return f"{iso[:10]} {iso[11:-1]} UTC ({s}.{frac:09d})"


def _seconds(start_ns: int | None, end_ns: int | None) -> str:
    if start_ns is None or end_ns is None:
        return "-"
    s, frac = divmod(end_ns - start_ns, 1_000_000_000)
    return f"{s}.{frac:09d} s"


def _duration(report: dict[str, Any]) -> str:
    """The run's length in simulated time (lockstep) and on the wall clock."""
    wall = _seconds(report["wall_start_ns"], report["wall_end_ns"])
    if report["log_time"] != "simulated":
        return f"{wall} (wall clock)"
    sim = _seconds(report["start_ns"], report["end_ns"])
    return f"{sim} simulated ({_ticks_of(report)}), {wall} on the wall clock"


def _ticks_of(report: dict[str, Any]) -> str:
    period = report["tick_period_ns"]
    done = report["ticks_done"] if report["ticks_done"] is not None else report["ticks"]
    return f"{done} ticks of {period / 1e6:g} ms" if period else f"{done} ticks"


def _recording_line(rec: dict[str, Any]) -> str:
    if rec.get("damaged"):
        said = (
            f"; the recorder's count check said {rec['count_check']} when it closed the file"
            if rec["count_check"]
            else ""
        )
        return f"DAMAGED: the file does not read whole (the warnings above say where){said}"
    if rec["complete"] is None:
        return "no recorder's check (in-process, or an older file)"
    if rec["complete"]:
        return "complete: every message every node counted is in the file"
    parts = [f"INCOMPLETE (count check {rec['count_check']})"]
    if rec["nodes_without_final_status"]:
        parts.append("no final status from " + ", ".join(rec["nodes_without_final_status"]))
    parts += rec["missing"]
    return "; ".join(parts)


def _settings(report: dict) -> str:
    """What the command line set over the scenario file, or that nothing did."""
    given = report.get("settings") or {}
    return ", ".join(f"{k} = {v!r}" for k, v in given.items()) or "as in the file"


def _mode(report: dict) -> str:
    mode = report["mode"] or "-"
    period = report["tick_period_ns"]
    if period:
        mode += f", tick period {period / 1e6:g} ms" + (
            " (simulated)" if mode == "lockstep" else ""
        )
    if mode.startswith("realtime") and report.get("deadline_fraction") not in (None, 1.0):
        mode += f", replies due {report['deadline_fraction']:g} of a period after the tick"
    if mode.startswith("lockstep") and report.get("max_lead") is not None:
        mode += f", loops lead by at most {report['max_lead']} ticks"
    return mode


def format_text(report: Report, *, topics: bool = False, loop: str | None = None) -> str:
    """The human summary of a report from :func:`summarize`: what run it is, the loops (one
    row each; ``loop``: that loop in full), the channel, the file; its topics with
    ``topics``."""
    lines = _warnings(report["file"])
    lines += _pairs(_run_head(report))
    lines += [""]
    if loop is not None:
        lines += _loop_details(report, loop)
    else:
        lines += _loop_table(report)
    ch = report["channel"]
    events = ", ".join(f"{k.lower()} {v}" for k, v in ch["events"].items() if v) or "none"
    lines += ["", f"Channel events: {events}", *_node_lines(report), ""]
    lines += _pairs(_file_head(report, topics))
    if topics:
        lines += ["", *_topic_table(report)]
    return "\n".join(lines)


def _node_lines(report: Report) -> list[str]:
    """The nodes' warnings and errors, if any: how many, and the first of them."""
    logs = report.get("node_logs")
    if not logs or not logs["warnings"] + logs["errors"]:
        return []
    shown = logs["first"]
    total = logs["warnings"] + logs["errors"]
    more = f"; the first {len(shown)}" if total > len(shown) else ""
    head = f"Node warnings: {logs['warnings']}, errors: {logs['errors']}{more}"
    return [head] + [
        f"  {line['level']} {line['node']}: {_clip(line['message'], 200)}" for line in shown
    ]


def _clip(text: str, width: int) -> str:
    text = " ".join(text.split())
    return text if len(text) <= width else text[: width - 3] + "..."


def _pairs(rows: list[tuple[str, str]]) -> list[str]:
    return [f"{k + ':':<15} {v}" for k, v in rows]


def _warnings(f: FileReport) -> list[str]:
    lines = [f"WARNING: {w}" for w in f["warnings"]]
    if f["truncated"]:
        lines.append(
            "WARNING: the file is truncated or damaged: the numbers below cover only "
            "its intact part"
        )
    return lines + [""] if lines else []


def _run_head(report: Report) -> list[tuple[str, str]]:
    """What run this is: id, scenario, clock, ticks, how long, whether it is all there."""
    ticks = f"{report['ticks']}"
    if report["ticks_planned"] is not None:
        ticks += f" of {report['ticks_planned']} planned"
    if report["stop_reason"] is not None:
        ticks += f" (stopped: {report['stop_reason']}, {report['ticks_done']} done)"
    else:
        ticks += " (no RunStop recorded)"
    return [
        ("Run", f"{report['run_id'] or '-'} ({report['kind'] or '?'})"),
        ("Scenario", f"{report['scenario'] or '-'} (seed {_g(report['seed'], 'd')})"),
        ("Settings", _settings(report)),
        ("Mode", _mode(report)),
        ("Ticks", ticks),
        ("Duration", _duration(report)),
        ("Recording", _recording_line(report["recording"])),
    ]


def _file_head(report: Report, topics: bool) -> list[tuple[str, str]]:
    """The container, as ``ros2 bag info`` describes it, and the wall-clock dates."""
    f = report["file"]
    size = f"{_size(f['size_bytes'])} ({f['size_bytes']} bytes)"
    n = len(report["topics"])
    return [
        ("File", f"{f['path']}"),
        ("Size", size + (", TRUNCATED" if f["truncated"] else "")),
        ("Storage", _storage(f)),
        ("Chunks", _chunks(f)),
        ("Metadata", ", ".join(f["metadata"]) or "none"),
        ("Start", _when(report["start_utc"], report["wall_start_ns"])),
        ("End", _when(report["end_utc"], report["wall_end_ns"])),
        ("Messages", _messages(report)),
        ("Topics", f"{n}" + ("" if topics else " (ncs inspect --topics lists them)")),
        ("Versions", ", ".join(f"{k} {v}" for k, v in sorted(report["versions"].items())) or "-"),
    ]


def _messages(report: Report) -> str:
    """How many messages, and how that number meets the recorder's own count."""
    text = f"{report['messages']}"
    if report["invalid_messages"]:
        text += f" ({report['invalid_messages']} invalid, kept raw on */_invalid)"
    counted = report["recording"]["counted"]
    if counted is not None and counted != report["messages"]:
        text += (
            f"; the recorder's check counted {counted}: it writes its own final status "
            "and the log line of it after counting"
        )
    return text


def _topic_table(report: Report) -> list[str]:
    width = max((len(t) for t in report["topics"]), default=5)
    per = "per simulated s" if report["log_time"] == "simulated" else "per s"
    lines = [f"  {'topic':<{width}}  {'count':>7}  {per:>15}  {'schema':<22} encoding"]
    for name, t in report["topics"].items():
        bad = f"  ({t['undecodable']} undecodable)" if t["undecodable"] else ""
        lines.append(
            f"  {name:<{width}}  {t['count']:>7}  {_g(t['rate_hz'], '15.1f'):>15}  "
            f"{t['schema'] or '-':<22} {t['encoding'] or '-'}{bad}"
        )
    return lines


_TABLE = (  # heading, the cell of a loop
    ("alg", lambda lp: _g(lp["algorithm"], "d")),
    ("M/N", lambda lp: _g(lp["N"] if lp["algorithm"] == 3 else lp["M"], "d")),
    ("c", lambda lp: _g(lp["c"], "g")),
    ("grants used", lambda lp: f"{lp['grants_used']}/{lp['grants']}"),
    ("drops", lambda lp: str(lp["dropped"] + lp["preempted"])),
    ("delays", lambda lp: str(lp["delayed"])),
    ("underruns", lambda lp: str(lp["underruns"])),
    ("infeasible", lambda lp: f"{lp['infeasible_solves']}/{lp['solves']}"),
    ("solve ms", lambda lp: _g(lp["solver_time_ms"]["p50"])),
    ("fs-CLF met", lambda lp: _contraction_cell(lp)),
    ("max |x|", lambda lp: _g(max(lp["max_abs_x"], default=None))),
    ("final V", lambda lp: _g(lp["final_v"])),
)
_LATE = ("late", lambda lp: str(lp["deadline_misses"]))


def _hop_cell(lp: LoopReport, which: str) -> str:
    h = (lp.get("hops_ms") or {}).get(which)
    if not h or not h["n"]:
        return "-"
    return f"{h['p50']:.2g}/{h['p99']:.2g}"


_HOPS = (  # real time: when the tool's messages went out after the tick, p50/p99 ms
    ("x sent ms", lambda lp: _hop_cell(lp, "measurement")),
    ("reply ms", lambda lp: _hop_cell(lp, "reply")),
)


def _contraction_cell(lp: LoopReport) -> str:
    ck = lp["contraction"]
    return "-" if ck is None else f"{ck['met']}/{ck['checked']}"


def _loop_table(report: Report) -> list[str]:
    """One row per loop: what a control engineer opens a recording for."""
    loops = report["loops"]
    realtime = report["mode"] == "realtime" or any(lp["deadline_misses"] for lp in loops.values())
    cols = list(_TABLE)
    if realtime:
        cols[8:8] = [_LATE, *(_HOPS if any(lp.get("hops_ms") for lp in loops.values()) else ())]
    rows = {name: [cell(lp) for _h, cell in cols] for name, lp in loops.items()}
    widths = [max([len(h)] + [len(r[i]) for r in rows.values()]) for i, (h, _) in enumerate(cols)]
    width = max([len(n) for n in loops] + [4])
    heads = zip([h for h, _ in cols], widths, strict=True)
    head = f"  {'loop':<{width}}" + "".join(f"  {h:>{w}}" for h, w in heads)
    lines = [f"Loops: {len(loops)} (ncs inspect --loop NAME: one in full)", head]
    for name, lp in loops.items():
        cells = "".join(f"  {c:>{w}}" for c, w in zip(rows[name], widths, strict=True))
        lines.append(f"  {name:<{width}}{cells}")
        if lp["diverged_at"] is not None:
            lines.append(f"  {'':<{width}}  DIVERGED: not finite from t = {lp['diverged_at']}")
    windows = {_window(lp) for lp in loops.values()}
    legend = (
        "grants used: answered with a sequence, of the ticks granted; infeasible: solves that "
        "fell back, of all; solve ms: the median solver time; fs-CLF met: blocks whose "
        "V(x(t_b+M)) <= c V(x(t_b)), of those checked; max |x|: the largest state component over "
        + (windows.pop() if len(windows) == 1 else "each loop's window (t >= M)")
        + ("; late: replies past their deadline" if realtime else "")
        + (
            "; x sent ms, reply ms: p50/p99 after the start of the tick, when the plant sent "
            "x(t) and when the controller's solve was done (the tool's own part of the lateness)"
            if realtime and any(lp.get("hops_ms") for lp in loops.values())
            else ""
        )
    )
    return lines + textwrap.wrap(legend, 96, initial_indent="  ", subsequent_indent="  ")


def _window(lp: LoopReport) -> str:
    w = lp["window"]
    if w["end_tick"] is None:
        return f"t >= {w['start_tick']}"
    return f"{w['start_tick']} <= t < {w['end_tick']}"


def _starts_and_guard(lp: LoopReport) -> list[str]:
    """The general path's extra starts and the plans the guard kept back, when there are."""
    out = []
    sts = lp["starts"]
    if sts["solves"] and sts["more_than_one"]:
        out.append(
            f"  starts       {sts['more_than_one']} of {sts['solves']} solves tried more "
            f"than one (mean {sts['mean']:.3g}, max {sts['max']}); time after the first "
            + _pct(sts["extra_time_ms"], "ms")
        )
    if lp["guard_fallbacks"]:
        out.append(
            f"  guard        {lp['guard_fallbacks']} plans not sent, the fallback instead; "
            f"first: {lp['guard_notes'][0]}"
        )
    return out


def _loop_details(report: Report, name: str) -> list[str]:
    """Every figure of one loop."""
    lp = report["loops"][name]
    win = _window(lp)
    mx = "[" + ", ".join(f"{v:.3g}" for v in lp["max_abs_x"]) + "]"
    cuts = f", {lp['deadline_cuts']} cut at their deadline" if lp["deadline_cuts"] else ""
    lines = [
        f"Loop {name} (index {lp['index']}): algorithm {_g(lp['algorithm'], 'd')}, "
        f"M {_g(lp['M'], 'd')}, N {_g(lp['N'], 'd')}, c {_g(lp['c'])}",
        f"  grants       {lp['grants']} granted: {lp['grants_used']} used, "
        f"{lp['grants_idle']} left unused",
        f"  sequences    {lp['sequences_sent']} sent, {lp['dropped']} dropped, "
        + (f"{lp['preempted']} preempted, " if lp["preempted"] else "")
        + f"{lp['delayed']} delayed, {lp['stale_sequences']} stale",
        f"  underruns    {lp['underruns']} (fallback zero {lp['fallback_zero']}, "
        f"hold {lp['fallback_hold']}) in {lp['states']} ticks",
        f"  solves       {lp['solves']}, {lp['infeasible_solves']} infeasible{cuts}; "
        f"solver time {_pct(lp['solver_time_ms'], 'ms')}",
        f"  max |x_i|    {mx} over {win}",
        f"  cost         sum V(x(t)) = {lp['cost']:.6g} over every tick, "
        f"{lp['cost_in_window']:.6g} over {win}; final V = {_g(lp['final_v'])} "
        f"at t = {_g(lp['final_tick'], 'd')}",
    ]
    lines += _starts_and_guard(lp)
    ck = lp["contraction"]
    if ck is not None:
        lines.append(
            f"  contraction  V(x(t_b+M)) <= c V(x(t_b)) met at {ck['met']} of "
            f"{ck['checked']} block ends"
        )
    if lp["diverged_at"] is not None:
        lines.append(f"  DIVERGED     the state is not finite from t = {lp['diverged_at']} on")
    if report["mode"] == "realtime" or lp["deadline_misses"]:
        lines.append(
            f"  deadlines    {lp['deadline_misses']} missed; lateness "
            f"{_pct(lp['lateness_ms'], 'ms')}"
        )
    hops = lp.get("hops_ms")
    if hops:
        m, r = hops["measurement"], hops["reply"]
        lines.append(
            f"  hops         after the tick: x(t) sent p50 {_g(m['p50'])} / p99 {_g(m['p99'])} "
            f"ms, the reply's solve done p50 {_g(r['p50'])} / p99 {_g(r['p99'])} ms "
            f"(due {_g(hops['deadline_ms'])} ms after the tick; {r['n']} replies)"
        )
    return lines
