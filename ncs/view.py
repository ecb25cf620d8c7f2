"""``ncs view RUN.mcap``: a recording in the Rerun viewer, and :class:`LiveLogger` for live runs.

Timelines: ``tick`` (sequence: the message's tick ``t``) and ``wall_time`` (timestamp: the
MCAP ``log_time``, when the recorder got the message; a live logger uses the time it is
handed the message). Entity paths are the topics (key expressions) with a suffix::

    ncs/<run>/loop/<loop>/state/x          Scalars, one series per state component x1..xn
    ncs/<run>/loop/<loop>/state/u          Scalars, the applied input u1..um
    ncs/<run>/loop/<loop>/state/V          Scalars, V(x(t)) = PlantState.v
    ncs/<run>/loop/<loop>/state/V_bound    Scalars, alpha(V(x(t_b))) = c * V(x(t_b)) of the
                                           current block; t_b = ticks of SEQUENCE replies
                                           whose stats.problem is "OCP-1" (block starts)
    ncs/<run>/loop/<loop>/reply/solve_time_ms   Scalars (points), stats.solve_time_ns / 1e6
    ncs/<run>/loop/<loop>/reply/infeasible      Scalars (points) at solves not OPTIMAL
    ncs/<run>/clock/tick/<loop>            Scalars = loop index at the ticks the loop
                                           holds the slot (channel lane)
    ncs/<run>/channel/event/<kind>         Scalars = loop index (-1: no loop) of each
                                           ChannelEvent: idle_slot, drop, delay, ...
    ncs/<run>/channel/event                TextLog of every ChannelEvent's detail

The default blueprint has an overview tab (V of every loop, the channel lane, solver times,
the event log) and one tab per loop (states, input, V with its bound, solver time).

Reading a recording goes through :func:`ncs.inspect.read_run` (raw protobuf into numpy
columns) and every entity is sent with one ``send_columns`` call, so converting is
10^5 messages per second or more. :class:`LiveLogger` logs message by message for a live
run; it is fed by the recorder and only queues data on the Rerun stream (Rerun sends in a
background thread), so it cannot change the loops' timing.
"""

from __future__ import annotations

import argparse
import logging
import math
import shutil
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ncs.inspect import RunData, read_run
from schemas import keys
from schemas import messages as m
from schemas import scenario as sc
from schemas.errors import ConfigError, NcsError

if TYPE_CHECKING:  # rerun is imported where it is used: `ncs --help` need not load it
    import rerun as rr
    import rerun.blueprint as rrb

log = logging.getLogger(__name__)

APPLICATION_ID = "ncs-cosim"
TICK = "tick"
WALL = "wall_time"
BLOCK_START_PROBLEM = "OCP-1"

_PALETTE = (  # matplotlib tab10
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
_EVENT_STYLE: dict[m.ChannelEventKind, tuple[str, tuple[int, int, int], float]] = {
    m.ChannelEventKind.IDLE_SLOT: ("square", (150, 150, 150), 4.0),
    m.ChannelEventKind.DROP: ("cross", (214, 39, 40), 6.0),
    m.ChannelEventKind.DELAY: ("up", (255, 127, 14), 6.0),
    m.ChannelEventKind.UNUSED_GRANT: ("circle", (200, 200, 200), 2.5),
    m.ChannelEventKind.BUFFER_UNDERRUN: ("diamond", (148, 103, 189), 5.0),
    m.ChannelEventKind.DEADLINE_MISS: ("asterisk", (0, 0, 0), 6.0),
    m.ChannelEventKind.PROTOCOL_ERROR: ("plus", (227, 119, 194), 6.0),
    m.ChannelEventKind.STALE_SEQUENCE: ("down", (140, 86, 75), 5.0),
    m.ChannelEventKind.SKIPPED_MEASUREMENT: ("left", (188, 189, 34), 5.0),
    m.ChannelEventKind.DIVERGED: ("cross", (0, 0, 0), 9.0),
}
_WARN_EVENTS = {
    m.ChannelEventKind.DROP,
    m.ChannelEventKind.DEADLINE_MISS,
    m.ChannelEventKind.PROTOCOL_ERROR,
    m.ChannelEventKind.BUFFER_UNDERRUN,
    m.ChannelEventKind.DIVERGED,
}


def color(index: int) -> tuple[int, int, int]:
    return _PALETTE[index % len(_PALETTE)]


# --------------------------------------------------------------------------- entity paths


class Paths:
    """Entity paths of a run (the topics plus a suffix); one place for batch and live logging."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix.strip("/")
        run = self.prefix.split("/")[1] if "/" in self.prefix else self.prefix
        self.run_id = run

    def state(self, loop: str) -> str:
        return f"{self.prefix}/loop/{loop}/state"

    def reply(self, loop: str) -> str:
        return f"{self.prefix}/loop/{loop}/reply"

    def x(self, loop: str) -> str:
        return self.state(loop) + "/x"

    def u(self, loop: str) -> str:
        return self.state(loop) + "/u"

    def v(self, loop: str) -> str:
        return self.state(loop) + "/V"

    def bound(self, loop: str) -> str:
        return self.state(loop) + "/V_bound"

    def solve_time(self, loop: str) -> str:
        return self.reply(loop) + "/solve_time_ms"

    def infeasible(self, loop: str) -> str:
        return self.reply(loop) + "/infeasible"

    @property
    def tick(self) -> str:
        return f"{self.prefix}/clock/tick"

    def grant(self, loop: str) -> str:
        return f"{self.tick}/{loop}"

    @property
    def event(self) -> str:
        return f"{self.prefix}/channel/event"

    def event_kind(self, kind: m.ChannelEventKind) -> str:
        return f"{self.event}/{kind.name.lower()}"


def _series_styles(paths: Paths, name: str, index: int, n: int, mu: int) -> list[tuple]:
    """``(entity, static archetype)`` pairs that name and colour a loop's series."""
    import rerun as rr

    return [
        (
            paths.x(name),
            rr.SeriesLines(
                names=[f"x{i + 1}" for i in range(n)], colors=[color(i) for i in range(n)]
            ),
        ),
        (
            paths.u(name),
            rr.SeriesLines(
                names=[f"u{j + 1}" for j in range(mu)], colors=[color(n + j) for j in range(mu)]
            ),
        ),
        (paths.v(name), rr.SeriesLines(names=f"V {name}", colors=color(index), widths=2.0)),
        (
            paths.bound(name),
            rr.SeriesLines(names=f"c·V(x(t_block)) {name}", colors=(230, 190, 40), widths=1.5),
        ),
        (
            paths.solve_time(name),
            rr.SeriesPoints(names=f"solve time {name}", colors=color(index), marker_sizes=3.0),
        ),
        (
            paths.infeasible(name),
            rr.SeriesPoints(
                markers="cross", colors=(214, 39, 40), marker_sizes=6.0, names="infeasible"
            ),
        ),
        (
            paths.grant(name),
            rr.SeriesPoints(
                names=f"{name} holds the slot",
                colors=color(index),
                markers="circle",
                marker_sizes=3.0,
            ),
        ),
    ]


def _event_styles(paths: Paths) -> list[tuple]:
    import rerun as rr

    return [
        (
            paths.event_kind(k),
            rr.SeriesPoints(names=k.name.lower(), markers=marker, colors=rgb, marker_sizes=size),
        )
        for k, (marker, rgb, size) in _EVENT_STYLE.items()
    ]


def block_bound(
    t: np.ndarray, v: np.ndarray, block_starts: np.ndarray, c: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(mask, bound)``: ``bound[i] = c * V(x(t_b))`` of the block holding tick ``t[mask][i]``.

    ``t``, ``v`` are a loop's state ticks (sorted) and V values, ``block_starts`` the ticks
    where a block starts. Ticks before the first block start, or whose block start has no
    recorded state, are left out (``mask`` False).
    """
    starts = np.unique(block_starts)
    if len(starts) == 0 or len(t) == 0:
        return np.zeros(len(t), bool), v[:0]
    k = np.searchsorted(starts, t, side="right") - 1
    t_b = starts[np.maximum(k, 0)]
    pos = np.minimum(np.searchsorted(t, t_b), len(t) - 1)
    mask = (k >= 0) & (t[pos] == t_b)
    return mask, c * v[pos[mask]]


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

    paths = Paths(run.prefix or f"{keys.ROOT}/{run.run_id or 'run'}")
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
            starts = np.array(
                [
                    t
                    for t, k, p in zip(rp.t.tolist(), rp.kind.tolist(), rp.problem, strict=True)
                    if k == m.ReplyKind.SEQUENCE and p == BLOCK_START_PROBLEM
                ],
                dtype=np.int64,
            )
            mask, bound = block_bound(st.t, st.v, starts, lp.spec.c)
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


def viewer_executable() -> str | None:
    """The ``rerun`` viewer on PATH, else the one installed beside this Python (a venv that
    is not activated), else None (Rerun then reports where to get one)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() else None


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
    paths = Paths(run.prefix or f"{keys.ROOT}/{run.run_id or 'run'}")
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
        rr.spawn(executable_path=viewer_executable(), default_blueprint=bp, recording=rec)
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


# --------------------------------------------------------------------------- live logging


class LiveLogger:
    """Log a run to Rerun while it goes on, one decoded message at a time.

    ``LiveLogger(stream).on_message(topic, msg)`` with ``topic`` the key expression and
    ``msg`` a ``schemas.messages`` dataclass (or :meth:`on_bytes` with the encoded bytes).
    It logs the entities of :func:`log_run`, with the same names, styles and timelines
    (``wall_time`` = ``log_time_ns`` if given, else now). The RunStart message (or
    ``scenario_toml``) provides the loop names, ``c`` for the bound and the blueprint, which
    is sent once with ``send_blueprint``. Unknown topics and message types are ignored.
    Every call only queues data on the stream (Rerun batches and sends in the background),
    so feeding it from the recorder's callback does not slow the loops down. Thread-safe:
    calls from several Zenoh callback threads are serialised by an internal lock. Messages of
    another run id than the first one seen are ignored.
    """

    def __init__(
        self,
        stream: rr.RecordingStream,
        *,
        scenario_toml: str | None = None,
        loops: Sequence[str] | None = None,
        send_blueprint: bool = True,
    ) -> None:
        self.stream = stream
        self.send_blueprint = send_blueprint
        self._lock = threading.Lock()
        self._paths: Paths | None = None
        self._names: list[str] = list(loops or [])
        self._seen: dict[int, str] = {}  # loop index -> name, from the loops' own topics
        self._c: dict[str, float] = {}
        self._styled: set[str] = set()
        self._v_at: dict[str, dict[int, float]] = {}  # loop -> tick -> V, recent ticks
        self._block: dict[str, tuple[int, float | None]] = {}  # loop -> (t_b, bound)
        self._blueprint_sent = False
        self.messages = 0
        if scenario_toml:
            self._use_scenario(scenario_toml)

    # -- set-up

    def _use_scenario(self, text: str) -> None:
        try:
            scenario = sc.loads(text, source="<live run>")
        except NcsError as exc:
            log.warning("live view: scenario not valid, no contraction bound: %s", exc)
            return
        self._c = {lp.name: lp.c for lp in scenario.loops}
        if not self._names:
            self._names = [lp.name for lp in scenario.loops]

    def _paths_for(self, run_id: str) -> Paths | None:
        if self._paths is None:
            self._paths = Paths(f"{keys.ROOT}/{run_id}")
            for entity, style in _event_styles(self._paths):
                self.stream.log(entity, style, static=True)
        return self._paths if self._paths.run_id == run_id else None

    def _maybe_blueprint(self) -> None:
        if self.send_blueprint and not self._blueprint_sent and self._paths and self._names:
            self.stream.send_blueprint(blueprint(self._paths, self._names))
            self._blueprint_sent = True

    def _style_loop(self, name: str, index: int, n: int, mu: int) -> None:
        if name in self._styled:
            return
        self._styled.add(name)
        for entity, style in _series_styles(self._paths_for_loops(), name, index, n, mu):
            self.stream.log(entity, style, static=True)

    def _paths_for_loops(self) -> Paths:
        assert self._paths is not None
        return self._paths

    def _name(self, index: int) -> str | None:
        if 0 <= index < len(self._names):
            return self._names[index]
        return self._seen.get(index)

    def _time(self, t: int, log_time_ns: int | None) -> None:
        self.stream.set_time(TICK, sequence=t)
        self.stream.set_time(
            WALL,
            timestamp=np.datetime64(
                log_time_ns if log_time_ns is not None else time.time_ns(), "ns"
            ),
        )

    # -- messages

    def on_bytes(
        self, topic: str, schema_name: str, data: bytes, log_time_ns: int | None = None
    ) -> None:
        """Decode and log encoded bytes (schema ``ncs.v1.<Type>``)."""
        self.on_message(topic, m.decode(schema_name, data), log_time_ns)

    def on_message(self, topic: str, msg: Any, log_time_ns: int | None = None) -> None:
        """Log one decoded message published on ``topic``."""
        try:
            run_id, _kind, loop_name = keys.parse(topic)
        except NcsError:
            return
        with self._lock:
            paths = self._paths_for(run_id)
            if paths is not None:
                self._log(paths, loop_name, msg, log_time_ns)

    def _log(self, paths: Paths, loop_name: str | None, msg: Any, log_time_ns: int | None) -> None:
        import rerun as rr

        self.messages += 1
        rec = self.stream
        if isinstance(msg, m.PlantState):
            name = loop_name or self._name(msg.loop)
            if name is None:
                return
            self._seen.setdefault(msg.loop, name)
            self._style_loop(name, msg.loop, len(msg.x), len(msg.u))
            self._time(msg.t, log_time_ns)
            if msg.x:
                rec.log(paths.x(name), rr.Scalars(msg.x))
            if msg.u:
                rec.log(paths.u(name), rr.Scalars(msg.u))
            rec.log(paths.v(name), rr.Scalars(msg.v))
            recent = self._v_at.setdefault(name, {})
            recent[msg.t] = msg.v
            for old in [t for t in recent if t < msg.t - 64]:
                del recent[old]
            self._log_bound(name, msg.t)
        elif isinstance(msg, m.ControllerReply):
            name = loop_name or self._name(msg.loop)
            if name is None or msg.stats is None:
                return
            self._time(msg.t, log_time_ns)
            ms = msg.stats.solve_time_ns / 1e6
            rec.log(paths.solve_time(name), rr.Scalars(ms))
            if msg.stats.status != m.SolveStatus.OPTIMAL:
                rec.log(paths.infeasible(name), rr.Scalars(ms))
            if msg.kind == m.ReplyKind.SEQUENCE and msg.stats.problem == BLOCK_START_PROBLEM:
                self._block[name] = (msg.t, None)
                self._log_bound(name, msg.t)
        elif isinstance(msg, m.Tick):
            self._time(msg.t, log_time_ns)
            for i in msg.granted:
                name = self._name(i)
                if name is not None:
                    rec.log(paths.grant(name), rr.Scalars(float(i)))
        elif isinstance(msg, m.ChannelEvent):
            self._time(msg.t, log_time_ns)
            rec.log(paths.event_kind(msg.kind), rr.Scalars(float(msg.loop)))
            level = rr.TextLogLevel.WARN if msg.kind in _WARN_EVENTS else rr.TextLogLevel.INFO
            name = self._name(msg.loop)
            rec.log(
                paths.event,
                rr.TextLog(
                    f"{msg.kind.name}{f' [{name}]' if name else ''}: {msg.detail}", level=level
                ),
            )
        elif isinstance(msg, m.RunStart):
            self._names = list(msg.loops) or self._names
            if msg.scenario_toml:
                self._use_scenario(msg.scenario_toml)
            rec.send_recording_name(f"{msg.run_id} (live)")
        self._maybe_blueprint()

    def _log_bound(self, name: str, t: int) -> None:
        """Log c * V(x(t_b)) at tick ``t`` once the block start's V is known."""
        import rerun as rr

        block = self._block.get(name)
        c = self._c.get(name)
        if block is None or c is None or t < block[0]:
            return
        t_b, bound = block
        if bound is None:
            v_b = self._v_at.get(name, {}).get(t_b)
            if v_b is None:
                return  # the state of the block start comes later
            bound = c * v_b
            self._block[name] = (t_b, bound)
            # a state that came before the reply: its bound is logged now
        v_t = self._v_at.get(name, {})
        if t in v_t and math.isfinite(bound):
            self.stream.set_time(TICK, sequence=t)
            self.stream.log(self._paths_for_loops().bound(name), rr.Scalars(bound))


# --------------------------------------------------------------------------- command line


def register(sub: Any) -> None:
    p = sub.add_parser("view", help="show a recording in the Rerun viewer (or save an .rrd)")
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    p.add_argument(
        "--save",
        type=Path,
        metavar="OUT.rrd",
        help="write a Rerun recording instead of spawning a viewer (headless)",
    )
    p.add_argument(
        "--connect",
        metavar="URL",
        help="send to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    if args.save is not None and args.save.suffix != ".rrd":
        raise ConfigError(f"--save {args.save}: the file name must end in .rrd")
    info = view_recording(args.recording, save=args.save, connect=args.connect)
    rows = sum(info["rows"].values())
    where = (
        ", ".join(x for x in (str(args.save) if args.save else "", args.connect or "") if x)
        or "a spawned viewer"
    )
    print(
        f"{info['messages']} messages -> {rows} rows in {len(info['rows'])} entities, "
        f"{info['seconds']:.2f} s, to {where}"
    )
    return 0


__all__ = [
    "APPLICATION_ID",
    "TICK",
    "WALL",
    "LiveLogger",
    "Paths",
    "block_bound",
    "blueprint",
    "log_run",
    "register",
    "view_recording",
]
