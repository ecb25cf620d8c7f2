"""A recording in the Rerun viewer: every entity sent with one ``send_columns`` call, and a
blueprint with an overview tab (V of every loop, the channel lane, solver times, the event
log) and one tab per loop (states, input, V with its bound, solver time).

Reading goes through :func:`ncs.analysis.run.read_run` (raw protobuf into numpy columns), so
converting is 10^5 messages per second or more. Entity paths and styles:
:mod:`ncs.viz.style`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ncs.analysis.columns import RunData, block_starts
from ncs.analysis.run import read_run
from ncs.viz.style import (
    _WARN_EVENTS,
    APPLICATION_ID,
    TICK,
    WALL,
    Paths,
    _event_styles,
    _series_styles,
    block_bound,
)
from ncs.viz.viewer import spawn_viewer
from schemas import messages as m

if TYPE_CHECKING:  # rerun is imported where it is used: `ncs --help` need not load it
    import rerun as rr
    import rerun.blueprint as rrb

# --------------------------------------------------------------------------- batch logging


def _indexes(ticks: np.ndarray, log_ns: np.ndarray) -> list[Any]:
    import rerun as rr

    return [
        rr.TimeColumn(TICK, sequence=ticks),
        rr.TimeColumn(WALL, timestamp=log_ns.astype("datetime64[ns]")),
    ]


def log_run(run: RunData, rec: rr.RecordingStream) -> dict[str, int]:
    """Send a whole run to ``rec`` with one ``send_columns`` per entity; rows per entity."""
    import rerun as rr

    paths = Paths(run.prefix or "")
    rows: dict[str, int] = {}

    def send(entity: str, ticks: np.ndarray, log_ns: np.ndarray, columns: Any) -> None:
        if len(ticks) == 0:
            return
        rec.send_columns(entity, indexes=_indexes(ticks, log_ns), columns=columns)
        rows[entity] = rows.get(entity, 0) + len(ticks)

    for entity, style in _event_styles(paths):
        rec.log(entity, style, static=True)
    for name, lp in run.loops.items():
        st, rp = lp.states, lp.replies
        n = st.x.shape[1] if st.x.ndim == 2 else 0
        mu = st.u.shape[1] if st.u.ndim == 2 else 0
        for entity, style in _series_styles(paths, name, max(lp.index, 0), n, mu):
            rec.log(entity, style, static=True)
        if n:
            send(paths.x(name), st.t, st.log_ns, rr.Scalars.columns(scalars=st.x))
        if mu:
            send(paths.u(name), st.t, st.log_ns, rr.Scalars.columns(scalars=st.u))
        send(paths.v(name), st.t, st.log_ns, rr.Scalars.columns(scalars=st.v))
        if lp.spec is not None and len(rp):
            mask, bound = block_bound(st.t, st.v, block_starts(rp), lp.spec.c)
            send(paths.bound(name), st.t[mask], st.log_ns[mask], rr.Scalars.columns(scalars=bound))
        solved = rp.has_stats
        ms = rp.solve_time_ns / 1e6
        send(
            paths.solve_time(name),
            rp.t[solved],
            rp.log_ns[solved],
            rr.Scalars.columns(scalars=ms[solved]),
        )
        bad = solved & (rp.status != m.SolveStatus.OPTIMAL)
        send(paths.infeasible(name), rp.t[bad], rp.log_ns[bad], rr.Scalars.columns(scalars=ms[bad]))
    # channel lane: who holds each slot, and every event at its loop's height
    tk = run.ticks
    if len(tk):
        for name, lp in run.loops.items():
            held = np.fromiter((lp.index in g for g in tk.granted), bool, len(tk))
            send(
                paths.grant(name),
                tk.t[held],
                tk.log_ns[held],
                rr.Scalars.columns(scalars=np.full(int(held.sum()), float(lp.index))),
            )
    ev = run.events
    if len(ev):
        for kind in m.ChannelEventKind:
            sel = ev.kind == kind
            if kind and sel.any():
                send(
                    paths.event_kind(kind),
                    ev.t[sel],
                    ev.log_ns[sel],
                    rr.Scalars.columns(scalars=ev.loop[sel].astype(np.float64)),
                )
        levels = [
            rr.TextLogLevel.WARN if k in _WARN_EVENTS else rr.TextLogLevel.INFO
            for k in ev.kind.tolist()
        ]
        texts = [
            _event_text(run, k, lo, d)
            for k, lo, d in zip(ev.kind.tolist(), ev.loop.tolist(), ev.detail, strict=True)
        ]
        send(paths.event, ev.t, ev.log_ns, rr.TextLog.columns(text=texts, level=levels))
    return rows


def _event_text(run: RunData, kind: int, loop: int, detail: str) -> str:
    name = run.loop_name(loop) if loop >= 0 else None
    try:
        label = m.ChannelEventKind(kind).name
    except ValueError:
        label = f"event kind {kind}"
    return f"{label}{f' [{name}]' if name else ''}: {detail}"


def blueprint(paths: Paths, loops: Sequence[str]) -> rrb.Blueprint:
    """Overview tab (V of all loops, channel lane, solver times, events), one tab per loop."""
    import rerun.blueprint as rrb

    overview = rrb.Vertical(
        rrb.TimeSeriesView(
            name="V(x(t)) of every loop", origin="/", contents=[f"+ /{paths.v(n)}" for n in loops]
        ),
        rrb.TimeSeriesView(
            name="channel: slot holder and events (y = loop index, -1 = none)",
            origin="/",
            contents=[f"+ /{paths.tick}/**", f"+ /{paths.event}/**"],
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(
                name="solver time [ms]",
                origin="/",
                contents=[f"+ /{paths.solve_time(n)}" for n in loops]
                + [f"+ /{paths.infeasible(n)}" for n in loops],
            ),
            rrb.TextLogView(name="channel events", origin=f"/{paths.event}", contents="$origin"),
        ),
        row_shares=[3, 2, 2],
        name="overview",
    )
    tabs = [overview]
    for n in loops:
        tabs.append(
            rrb.Vertical(
                rrb.TimeSeriesView(name=f"{n}: states x(t)", origin=f"/{paths.x(n)}"),
                rrb.TimeSeriesView(name=f"{n}: applied input u(t)", origin=f"/{paths.u(n)}"),
                rrb.TimeSeriesView(
                    name=f"{n}: V(x(t)) and the block's bound c·V(x(t_block))",
                    origin="/",
                    contents=[f"+ /{paths.v(n)}", f"+ /{paths.bound(n)}"],
                ),
                rrb.TimeSeriesView(
                    name=f"{n}: solver time [ms]",
                    origin="/",
                    contents=[f"+ /{paths.solve_time(n)}", f"+ /{paths.infeasible(n)}"],
                ),
                name=n,
            )
        )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TICK),
    )


def view_recording(
    path: str | Path,
    *,
    save: str | Path | None = None,
    connect: str | None = None,
    spawn: bool | None = None,
    recording: rr.RecordingStream | None = None,
) -> dict[str, Any]:
    """Convert a recording for Rerun: to ``save`` (.rrd), a viewer at ``connect``, or a
    spawned viewer (default when neither is given). Returns counts and timings."""
    import rerun as rr

    t0 = time.perf_counter()
    run = read_run(path)
    t_read = time.perf_counter() - t0
    paths = Paths(run.prefix or "")
    bp = blueprint(paths, list(run.loops))
    rec = recording or rr.RecordingStream(APPLICATION_ID, recording_id=run.run_id or None)
    sinks: list[Any] = []
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if connect is not None:
        sinks.append(rr.GrpcSink(connect))
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=bp)
    elif spawn is not False:
        rec.set_sinks(rr.GrpcSink(spawn_viewer()), default_blueprint=bp)
    rec.send_recording_name(f"{run.run_id or Path(path).stem} ({Path(path).name})")
    rows = log_run(run, rec)
    rec.flush()
    if save is not None and connect is None:
        rec.disconnect()
    elapsed = time.perf_counter() - t0
    return {
        "messages": run.messages,
        "rows": rows,
        "seconds": elapsed,
        "read_seconds": t_read,
        "warnings": run.warnings,
        "truncated": run.truncated,
    }
