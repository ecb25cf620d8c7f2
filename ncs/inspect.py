"""``ncs inspect RUN.mcap``: what a recording holds, and what a control engineer asks next.

A summary in the spirit of ``ros2 bag info`` (file, run, topics) followed by one block per
control loop: channel use, impairments, solver effort and closed-loop quality. ``--json``
prints the same numbers as one JSON object whose shape is documented below and kept stable
(new keys may be added; existing keys keep their name, type and meaning).

This module also holds the columnar reader that ``ncs view`` and ``ncs plot`` share:
:func:`read_run` makes one pass over the recording, keeps every message's bytes per topic and
decodes the types it needs with :func:`schemas.messages.decode_proto` (raw protobuf, no
dataclasses) straight into numpy columns (:class:`RunData`).

Damaged files: a recording without footer (writer killed, e.g. SIGKILL) or with a damaged
chunk is read as far as it is intact; ``truncated`` is set and ``warnings`` says where reading
stopped (the text output starts with it, JSON has it under ``file``). A file that is not MCAP
raises :class:`~schemas.errors.ProtocolError` (exit code 2 from the command line), a missing
file :class:`~schemas.errors.ConfigError` (also 2).

JSON object (``"format": "ncs-inspect/1"``). Times are integer ns unless the key says ``_s``
or ``_ms``; absent values are ``null``; percentiles are numpy's default ("linear"
interpolation between closest ranks) and ``null`` when there is no sample.

=================================  ==========================================================
key                                meaning
=================================  ==========================================================
``format``                         ``"ncs-inspect/1"``
``file``                           ``{"path", "size_bytes", "compression": [str],
                                   "truncated": bool, "warnings": [str]}``; compression is
                                   the set of chunk compressions (``"zstd"``, ``""`` = none)
``run_id``, ``kind``, ``mode``     metadata record ``run`` (kind: ``bus`` | ``in-process``;
                                   mode: ``lockstep`` | ``realtime``), else the RunStart
``scenario``                       path of the scenario file the run was started with
``seed``, ``tick_period_ns``       from the metadata / RunStart
``ticks``                          number of ``Tick`` messages recorded (ticks started)
``ticks_planned``                  ticks the run was asked for (metadata ``run.ticks``)
``ticks_done``, ``stop_reason``    from the ``RunStop`` message (``null`` if none recorded)
``start_ns``, ``end_ns``           first and last MCAP ``log_time`` of any message
``wall_duration_s``                ``(end_ns - start_ns) / 1e9``
``messages``                       number of messages read
``invalid_messages``               messages the recorder kept raw on ``<key>/_invalid``
                                   topics (bytes that were not a valid message)
``versions``                       package versions (metadata record ``versions``)
``topics.<topic>``                 ``{"count", "rate_hz", "schema", "encoding", "first_ns",
                                   "last_ns", "undecodable"}``; rate = count /
                                   wall_duration_s; undecodable = messages whose bytes do not
                                   parse as the topic's schema (only for decoded types)
``channel``                        ``{"idle_slots", "deadline_misses", "events": {KIND: n}}``
                                   over the whole run; idle_slots = ChannelEvent
                                   ``IDLE_SLOT``; events counts every ChannelEvent kind
``loops.<name>.index``             loop index (position in RunStart.loops)
``.algorithm``, ``.M``, ``.N``,    from the scenario TOML in the metadata record
``.c``                             ``scenario`` (``null`` if absent or invalid)
``.states``                        PlantState messages of the loop
``.grants``                        ticks whose ``Tick.granted`` holds the loop
``.grants_used``                   ControllerReply of kind ``SEQUENCE`` (a grant answered
                                   with a sequence)
``.grants_idle``                   ControllerReply of kind ``UNUSED_GRANT``
``.sequences_sent``                ControllerReply of kind ``SEQUENCE`` (= grants_used)
``.dropped``, ``.delayed``         ChannelEvent ``DROP`` / ``DELAY`` of the loop
``.stale_sequences``               ChannelEvent ``STALE_SEQUENCE`` of the loop
``.skipped_measurements``          ChannelEvent ``SKIPPED_MEASUREMENT`` of the loop (real
                                   time: the controller was behind and answered a newer one)
``.diverged_at``                   first tick whose state is not finite (the plant's
                                   ChannelEvent ``DIVERGED``), ``null`` if none
``.underruns``                     PlantState with source ``FALLBACK_ZERO`` or
                                   ``FALLBACK_HOLD`` (split in ``.fallback_zero``,
                                   ``.fallback_hold``)
``.solves``                        replies that carry SolverStats
``.infeasible_solves``             replies whose ``stats.status`` is not ``OPTIMAL``
``.solver_time_ms``                ``{"p50", "p95", "max"}`` of ``stats.solve_time_ns``
``.window``                        ``{"start_tick", "end_tick"}``: ticks ``start <= t < end``
                                   (end ``null`` = to the end); default start = M (after
                                   the first block), ``--window A:B`` overrides
``.max_abs_x``                     per state component, max ``|x_i(t)|`` over the window
                                   (``[]`` if the window holds no state)
``.cost``                          closed-loop cost: sum of ``PlantState.v`` = V(x(t)) over
                                   every recorded tick
``.cost_in_window``                the same sum over the window
``.final_tick``, ``.final_v``      tick and V(x) of the loop's last PlantState
``.deadline_misses``               ChannelEvent ``DEADLINE_MISS`` of the loop (real time)
``.lateness_ms``                   ``{"p50", "p95", "max"}`` of ``lateness_ns`` over the
                                   loop's DEADLINE_MISS events that measured a lateness
                                   (``lateness_ns > 0``; "no reply by the deadline" events
                                   carry none)
=================================  ==========================================================
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import os
import sys
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np

from ncs.mcapio import open_recording
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ConfigError, NcsError, ProtocolError
from schemas.messages import (
    ChannelEventKind,
    InputSource,
    ReplyKind,
    SolveStatus,
    decode_proto,
)

log = logging.getLogger(__name__)

FORMAT = "ncs-inspect/1"
ALL_KINDS = frozenset({"tick", "reply", "state", "channel_event", "run_start", "run_stop"})
"""Message kinds :func:`read_run` decodes by default (measurements and Apply are counted)."""

_FALLBACKS = (int(InputSource.FALLBACK_ZERO), int(InputSource.FALLBACK_HOLD))
_EVENT_NAMES = {int(k): k.name for k in ChannelEventKind}


# --------------------------------------------------------------------------- columns


def _i64(values: Iterable[int], n: int) -> np.ndarray:
    return np.fromiter(values, np.int64, n)


def _f64(values: Iterable[float], n: int) -> np.ndarray:
    return np.fromiter(values, np.float64, n)


@dataclass
class TopicData:
    """One topic's messages as recorded: bytes and log times, in file order."""

    topic: str
    schema: str
    kind: str | None  # keys.parse kind ("state", "tick", ...); None: not an ncs key
    name: str | None  # loop or node name for loop/node keys
    data: list[bytes] = field(default_factory=list)
    log_ns: list[int] = field(default_factory=list)
    encoding: str = ""
    undecodable: int = 0

    @property
    def count(self) -> int:
        return len(self.data)


@dataclass
class StateColumns:
    """A loop's PlantStates, sorted by tick: ``x`` is (T, n), ``u`` (T, m)."""

    t: np.ndarray
    log_ns: np.ndarray
    x: np.ndarray
    u: np.ndarray
    v: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class ReplyColumns:
    """A loop's ControllerReplies, sorted by tick. ``has_stats`` marks rows with SolverStats."""

    t: np.ndarray
    log_ns: np.ndarray
    kind: np.ndarray
    has_stats: np.ndarray
    status: np.ndarray
    solve_time_ns: np.ndarray
    iterations: np.ndarray
    problem: list[str]

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class EventColumns:
    """Every ChannelEvent of the run, in file order (``loop`` -1: no loop)."""

    t: np.ndarray
    log_ns: np.ndarray
    loop: np.ndarray
    kind: np.ndarray
    delay_ticks: np.ndarray
    lateness_ns: np.ndarray
    detail: list[str]

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class TickColumns:
    """Every Tick, sorted by tick: ``granted[i]`` are the loop indices granted at ``t[i]``."""

    t: np.ndarray
    log_ns: np.ndarray
    slot: np.ndarray
    granted: list[tuple[int, ...]]

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class LoopData:
    name: str
    index: int
    spec: sc.LoopSpec | None
    states: StateColumns
    replies: ReplyColumns
    topics: dict[str, str] = field(default_factory=dict)  # kind -> topic


@dataclass
class RunData:
    """Everything :func:`read_run` got out of a recording."""

    path: str
    size_bytes: int
    truncated: bool
    warnings: list[str]
    compression: list[str]
    metadata: dict[str, dict[str, str]]
    run_id: str | None
    prefix: str | None  # "ncs/<run>", the common start of the run's topics
    scenario: sc.Scenario | None
    run_start: Any | None  # protobuf RunStart
    run_stop: Any | None  # protobuf RunStop
    topics: dict[str, TopicData]
    loops: dict[str, LoopData]  # in loop-index order
    ticks: TickColumns
    events: EventColumns
    messages: int
    start_ns: int | None
    end_ns: int | None

    def loop_name(self, index: int) -> str | None:
        for lp in self.loops.values():
            if lp.index == index:
                return lp.name
        return None

    def count(self, kind: str) -> int:
        """Messages recorded of one kind (``"tick"``, ``"state"``...)."""
        return sum(td.count for td in self.topics.values() if td.kind == kind)

    @property
    def mode(self) -> str | None:
        mode = self.metadata.get("run", {}).get("mode")
        if mode is None and self.run_start is not None:
            mode = self.run_start.mode or None
        return mode


# --------------------------------------------------------------------------- reading


@contextmanager
def _no_gc() -> Iterator[None]:
    """Pause the cyclic GC while bulk decoding creates (and drops) 10^5 small objects.

    The objects made here hold no reference cycles; without the pause, generation-2
    collections traverse every live message object again and again (about 2x slower).
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _decoded(schema: str, td: TopicData, log_ns: list[int]) -> Iterator[tuple[Any, int]]:
    """``(protobuf, log_ns)`` for each message of ``td`` that parses; counts those that don't."""
    for data, ns in zip(td.data, log_ns, strict=True):
        try:
            yield decode_proto(schema, data), ns
        except ProtocolError as exc:
            if not td.undecodable:
                log.warning("%s: %s (further errors on this topic are only counted)", td.topic, exc)
            td.undecodable += 1


def _matrix(rows: list[Any], what: str, warnings: list[str]) -> np.ndarray:
    """(T, n) float array from repeated fields; ragged rows are padded with NaN."""
    T = len(rows)
    if T == 0:
        return np.zeros((0, 0))
    lengths = _i64(map(len, rows), T)
    n = int(lengths.max())
    if int(lengths.min()) == n:
        return _f64(chain.from_iterable(rows), T * n).reshape(T, n)
    warnings.append(
        f"{what}: rows of different lengths ({int(lengths.min())}..{n}); short rows padded with NaN"
    )
    out = np.full((T, n), np.nan)
    for i, r in enumerate(rows):
        out[i, : len(r)] = tuple(r)
    return out


def _sorted_by(t: np.ndarray, *cols: Any) -> tuple[Any, ...]:
    if len(t) < 2 or bool(np.all(t[1:] >= t[:-1])):
        return (t, *cols)
    order = np.argsort(t, kind="stable")
    return (
        t[order],
        *(c[order] if isinstance(c, np.ndarray) else [c[i] for i in order] for c in cols),
    )


def _states(tds: list[TopicData], warnings: list[str]) -> tuple[StateColumns, list[int]]:
    """State columns of the topics (normally one) and the loop index their messages carry."""
    t: list[int] = []
    ns: list[int] = []
    v: list[float] = []
    src: list[int] = []
    xs: list[Any] = []
    us: list[Any] = []
    loops: set[int] = set()
    for td in tds:
        p = None
        for p, log_ns in _decoded("ncs.v1.PlantState", td, td.log_ns):
            t.append(p.t)
            ns.append(log_ns)
            v.append(p.v)
            src.append(p.source)
            xs.append(p.x)
            us.append(p.u)
        if p is not None:
            loops.add(p.loop)
    T = len(t)
    where = tds[0].topic if tds else "state"
    cols = _sorted_by(
        _i64(t, T),
        _i64(ns, T),
        _matrix(xs, where + " x", warnings),
        _matrix(us, where + " u", warnings),
        _f64(v, T),
        _i64(src, T),
    )
    return StateColumns(*cols), sorted(loops)


def _replies(tds: list[TopicData]) -> ReplyColumns:
    t: list[int] = []
    ns: list[int] = []
    kind: list[int] = []
    has: list[bool] = []
    status: list[int] = []
    time_ns: list[int] = []
    iters: list[int] = []
    problem: list[str] = []
    for td in tds:
        for p, log_ns in _decoded("ncs.v1.ControllerReply", td, td.log_ns):
            t.append(p.t)
            ns.append(log_ns)
            kind.append(p.kind)
            if p.HasField("stats"):
                s = p.stats
                has.append(True)
                status.append(s.status)
                time_ns.append(s.solve_time_ns)
                iters.append(s.iterations)
                problem.append(s.problem)
            else:
                has.append(False)
                status.append(0)
                time_ns.append(0)
                iters.append(0)
                problem.append("")
    T = len(t)
    cols = _sorted_by(
        _i64(t, T),
        _i64(ns, T),
        _i64(kind, T),
        np.array(has, dtype=bool),
        _i64(status, T),
        _i64(time_ns, T),
        _i64(iters, T),
        problem,
    )
    return ReplyColumns(*cols)


def _events(tds: list[TopicData]) -> EventColumns:
    rows = [
        (p.t, ns, p.loop, p.kind, p.delay_ticks, p.lateness_ns, p.detail)
        for td in tds
        for p, ns in _decoded("ncs.v1.ChannelEvent", td, td.log_ns)
    ]
    T = len(rows)
    cols = list(zip(*rows, strict=True)) if rows else [()] * 7
    return EventColumns(*(_i64(c, T) for c in cols[:6]), detail=list(cols[6]))


def _ticks(tds: list[TopicData]) -> TickColumns:
    rows = [
        (p.t, ns, p.slot, tuple(p.granted))
        for td in tds
        for p, ns in _decoded("ncs.v1.Tick", td, td.log_ns)
    ]
    T = len(rows)
    cols = list(zip(*rows, strict=True)) if rows else [()] * 4
    t, ns, slot, granted = _sorted_by(
        _i64(cols[0], T), _i64(cols[1], T), _i64(cols[2], T), list(cols[3])
    )
    return TickColumns(t, ns, slot, list(granted))


def _first(schema: str, tds: list[TopicData]) -> Any | None:
    for td in tds:
        for p, _ns in _decoded(schema, td, td.log_ns):
            return p
    return None


def _file_layout(path: str, summary_ok: bool) -> tuple[list[str], dict[str, str]]:
    """Chunk compressions and topic -> message encoding, from the summary or by streaming."""
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    compression: set[str] = set()
    encoding: dict[str, str] = {}
    with open(path, "rb") as f:
        if summary_ok:
            try:
                summary = SeekingReader(f).get_summary()
            except Exception:  # the Recording already warned about the summary
                summary = None
            if summary is not None and summary.chunk_indexes:
                compression = {ci.compression for ci in summary.chunk_indexes}
                encoding = {ch.topic: ch.message_encoding for ch in summary.channels.values()}
                return sorted(compression), encoding
            f.seek(0)
        try:  # the recording's warnings already say where and why this stops
            for record in StreamReader(f, emit_chunks=True, validate_crcs=False).records:
                if isinstance(record, Chunk):
                    compression.add(record.compression)
                    for inner in breakup_chunk(record):
                        if isinstance(inner, Channel):
                            encoding[inner.topic] = inner.message_encoding
                elif isinstance(record, Channel):
                    encoding[record.topic] = record.message_encoding
        except Exception as exc:
            log.debug("%s: layout scan stopped: %s", path, exc)
    return sorted(compression), encoding


def _classify(topic: str, schema: str) -> TopicData:
    try:
        _run, kind, name = keys.parse(topic)
    except ProtocolError:
        return TopicData(topic, schema, None, None)
    expected = keys.KIND_SCHEMA.get(kind)
    if expected is None or expected.schema_name != schema:  # type: ignore[attr-defined]
        return TopicData(topic, schema, None, name)  # e.g. raw bytes kept on <key>/_invalid
    return TopicData(topic, schema, kind, name)


def _scenario(
    metadata: dict[str, dict[str, str]], run_start: Any | None, path: str, warnings: list[str]
) -> sc.Scenario | None:
    text = metadata.get("scenario", {}).get("toml")
    if text is None and run_start is not None and run_start.scenario_toml:
        text = run_start.scenario_toml
    if text is None:
        warnings.append(f"{path}: no scenario in the metadata: algorithm, M, N and c unknown")
        return None
    try:
        return sc.loads(text, source=f"{path} (scenario metadata)")
    except NcsError as exc:
        warnings.append(f"scenario in the metadata is not valid: {exc}")
        return None


def _empty_states() -> StateColumns:
    z = np.zeros(0, np.int64)
    return StateColumns(z, z, np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0), z)


def _empty_replies() -> ReplyColumns:
    z = np.zeros(0, np.int64)
    return ReplyColumns(z, z, z, np.zeros(0, bool), z, z, z, [])


def read_run(
    path: str | os.PathLike[str],
    *,
    kinds: Collection[str] = ALL_KINDS,
    loops: Collection[str] | None = None,
) -> RunData:
    """Read a recording in one pass into :class:`RunData`.

    ``kinds`` are the message kinds to decode (keys of :data:`schemas.keys.KIND_SCHEMA`);
    every message is counted. ``loops`` limits which loops' states and replies are decoded.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: no such file")
    try:
        rec = open_recording(path)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None
    metadata = rec.metadata()
    topics: dict[str, TopicData] = {}
    n = 0
    stop_warning: str | None = None
    with _no_gc():
        it = rec.iter(log_time_order=False)
        try:
            for topic, schema, log_ns, data in it:
                td = topics.get(topic)
                if td is None:
                    td = topics[topic] = _classify(topic, schema)
                td.data.append(data)
                td.log_ns.append(log_ns)
                n += 1
        except ProtocolError as exc:  # a damaged chunk in an indexed file: keep what came before
            stop_warning = f"{exc}: stopped reading there; the {n} messages before it are kept"
            log.warning("%s", stop_warning)
        warnings = list(rec.warnings)
        truncated = rec.truncated
        if stop_warning is not None:
            warnings.append(stop_warning)
            truncated = True
        compression, encodings = _file_layout(path, summary_ok=not rec.truncated)
        for td in topics.values():
            td.encoding = encodings.get(td.topic, "")
        by_kind: dict[str, list[TopicData]] = {}
        for td in topics.values():
            if td.kind is not None:
                by_kind.setdefault(td.kind, []).append(td)
        run_start = (
            _first("ncs.v1.RunStart", by_kind.get("run_start", []))
            if "run_start" in kinds
            else None
        )
        run_stop = (
            _first("ncs.v1.RunStop", by_kind.get("run_stop", [])) if "run_stop" in kinds else None
        )
        scenario = _scenario(metadata, run_start, path, warnings)
        run_meta = metadata.get("run", {})
        run_id = run_meta.get("run_id") or (run_start.run_id if run_start is not None else None)
        # loop names in index order: RunStart, metadata, scenario; then what the topics say
        if run_start is not None and len(run_start.loops):
            names = list(run_start.loops)
        elif run_meta.get("loops"):
            names = run_meta["loops"].split(",")
        elif scenario is not None:
            names = [lp.name for lp in scenario.loops]
        else:
            names = []
        loop_topics: dict[str, dict[str, list[TopicData]]] = {}
        for kind in ("state", "reply", "measurement"):
            for td in by_kind.get(kind, []):
                loop_topics.setdefault(td.name or "", {}).setdefault(kind, []).append(td)
        specs = {lp.name: lp for lp in scenario.loops} if scenario is not None else {}
        index_of = {name: i for i, name in enumerate(names)}
        loop_data: dict[str, LoopData] = {}
        for name in [*names, *sorted(set(loop_topics) - set(names))]:
            if loops is not None and name not in loops:
                continue
            tk = loop_topics.get(name, {})
            if "state" in kinds and tk.get("state"):
                states, carried = _states(tk["state"], warnings)
            else:
                states, carried = _empty_states(), []
            replies = (
                _replies(tk["reply"])
                if "reply" in kinds and tk.get("reply")
                else (_empty_replies())
            )
            index = index_of.get(name, carried[0] if carried else -1)
            loop_data[name] = LoopData(
                name=name,
                index=index,
                spec=specs.get(name),
                states=states,
                replies=replies,
                topics={k: v[0].topic for k, v in tk.items()},
            )
        ticks = _ticks(by_kind.get("tick", [])) if "tick" in kinds else _ticks([])
        events = (
            _events(by_kind.get("channel_event", [])) if "channel_event" in kinds else _events([])
        )
    start_ns = min((min(td.log_ns) for td in topics.values() if td.log_ns), default=None)
    end_ns = max((max(td.log_ns) for td in topics.values() if td.log_ns), default=None)
    prefix = f"{keys.ROOT}/{run_id}" if run_id else _common_prefix(topics)
    return RunData(
        path=path,
        size_bytes=rec.size_bytes,
        truncated=truncated,
        warnings=warnings,
        compression=compression,
        metadata=metadata,
        run_id=run_id,
        prefix=prefix,
        scenario=scenario,
        run_start=run_start,
        run_stop=run_stop,
        topics=topics,
        loops=dict(sorted(loop_data.items(), key=lambda kv: (kv[1].index < 0, kv[1].index))),
        ticks=ticks,
        events=events,
        messages=n,
        start_ns=start_ns,
        end_ns=end_ns,
    )


def _common_prefix(topics: dict[str, TopicData]) -> str | None:
    parts = {"/".join(t.split("/")[:2]) for t in topics if t.startswith(keys.ROOT + "/")}
    return parts.pop() if len(parts) == 1 else None


# --------------------------------------------------------------------------- summary


def percentiles(values: np.ndarray) -> dict[str, float | None]:
    """``{"p50", "p95", "max"}`` of ``values`` (numpy "linear"), ``None`` when empty."""
    if len(values) == 0:
        return {"p50": None, "p95": None, "max": None}
    p50, p95 = np.percentile(values, [50, 95])
    return {"p50": float(p50), "p95": float(p95), "max": float(np.max(values))}


def parse_window(text: str) -> tuple[int | None, int | None]:
    """``"A:B"``, ``"A:"`` or ``":B"`` -> ticks ``(A, B)`` of the half-open window ``[A, B)``."""
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        start = int(a) if a.strip() else None
        end = int(b) if b.strip() else None
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a tick window A:B (A: or :B for open ends), got {text!r}"
        ) from None
    if start is not None and end is not None and end <= start:
        raise argparse.ArgumentTypeError(f"window {text!r} is empty: B must be greater than A")
    if (start is not None and start < 0) or (end is not None and end < 0):
        raise argparse.ArgumentTypeError(f"window {text!r}: ticks are not negative")
    return start, end


def _diverged_at(ev: Any, mine: np.ndarray) -> int | None:
    """The first tick whose state is not finite: the plant's DIVERGED event is logged at the
    tick whose step produced it."""
    sel = mine & (ev.kind == ChannelEventKind.DIVERGED)
    return int(ev.t[sel].min()) + 1 if sel.any() else None


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def loop_summary(
    run: RunData, lp: LoopData, window: tuple[int | None, int | None] | None = None
) -> dict[str, Any]:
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
    grants = sum(lp.index in g for g in run.ticks.granted)
    last = int(np.argmax(st.t)) if len(st) else None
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
        "stale_sequences": kinds.get(int(ChannelEventKind.STALE_SEQUENCE), 0),
        "skipped_measurements": kinds.get(int(ChannelEventKind.SKIPPED_MEASUREMENT), 0),
        "diverged_at": _diverged_at(ev, mine),
        "underruns": int(np.isin(st.source, _FALLBACKS).sum()),
        "fallback_zero": int(np.sum(st.source == InputSource.FALLBACK_ZERO)),
        "fallback_hold": int(np.sum(st.source == InputSource.FALLBACK_HOLD)),
        "solves": int(solved.sum()),
        "infeasible_solves": int(np.sum(solved & (rp.status != SolveStatus.OPTIMAL))),
        "solver_time_ms": percentiles(rp.solve_time_ns[solved] / 1e6),
        "window": {"start_tick": start if start is not None else 0, "end_tick": end},
        "max_abs_x": [float(v) for v in np.abs(xw).max(axis=0)] if len(xw) else [],
        "cost": float(st.v.sum()),
        "cost_in_window": float(st.v[in_window].sum()),
        "final_tick": int(st.t[last]) if last is not None else None,
        "final_v": _finite(st.v[last]) if last is not None else None,
        "deadline_misses": int(miss.sum()),
        "lateness_ms": percentiles(late / 1e6),
    }


def summarize(
    run: RunData, *, window: tuple[int | None, int | None] | None = None
) -> dict[str, Any]:
    """The JSON report of a recording (shape in the module docstring)."""
    meta = run.metadata.get("run", {})
    rs, stop = run.run_start, run.run_stop

    def meta_int(key: str, fallback: int | None) -> int | None:
        try:
            return int(meta[key])
        except (KeyError, ValueError):
            return fallback

    duration_s = (
        (run.end_ns - run.start_ns) / 1e9
        if run.start_ns is not None and run.end_ns is not None
        else 0.0
    )
    topics = {}
    for name in sorted(run.topics):
        td = run.topics[name]
        topics[name] = {
            "count": td.count,
            "rate_hz": td.count / duration_s if duration_s > 0 else None,
            "schema": td.schema,
            "encoding": td.encoding,
            "first_ns": min(td.log_ns) if td.log_ns else None,
            "last_ns": max(td.log_ns) if td.log_ns else None,
            "undecodable": td.undecodable,
        }
    kinds = Counter(run.events.kind.tolist())
    versions = dict(run.metadata.get("versions", {})) or (
        dict(rs.versions) if rs is not None else {}
    )
    return {
        "format": FORMAT,
        "file": {
            "path": run.path,
            "size_bytes": run.size_bytes,
            "compression": run.compression,
            "truncated": run.truncated,
            "warnings": list(run.warnings),
        },
        "run_id": run.run_id,
        "kind": meta.get("kind"),
        "scenario": meta.get("scenario_path") or (rs.scenario_path if rs is not None else None),
        "mode": run.mode,
        "seed": meta_int("seed", rs.seed if rs is not None else None),
        "tick_period_ns": meta_int("tick_period_ns", rs.tick_period_ns if rs is not None else None),
        "ticks": len(run.ticks) if len(run.ticks) else run.count("tick"),
        "ticks_planned": meta_int("ticks", rs.ticks if rs is not None else None),
        "ticks_done": stop.ticks_done if stop is not None else None,
        "stop_reason": stop.reason if stop is not None else None,
        "start_ns": run.start_ns,
        "end_ns": run.end_ns,
        "wall_duration_s": duration_s,
        "messages": run.messages,
        "invalid_messages": sum(
            td.count for td in run.topics.values() if td.topic.endswith("/_invalid")
        ),
        "versions": versions,
        "topics": topics,
        "channel": {
            "idle_slots": kinds.get(int(ChannelEventKind.IDLE_SLOT), 0),
            "deadline_misses": kinds.get(int(ChannelEventKind.DEADLINE_MISS), 0),
            "events": {k.name: kinds.get(int(k), 0) for k in ChannelEventKind if k},
        },
        "loops": {name: loop_summary(run, lp, window) for name, lp in run.loops.items()},
    }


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
) -> dict[str, Any]:
    """Read ``path`` and return its JSON report (the work behind ``ncs inspect``)."""
    return summarize(read_run(path), window=window)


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


def format_text(report: dict[str, Any]) -> str:
    """The human summary of a report from :func:`summarize`."""
    f = report["file"]
    lines: list[str] = []
    for w in f["warnings"]:
        lines.append(f"WARNING: {w}")
    if f["truncated"]:
        lines.append(
            "WARNING: the file is truncated or damaged: the numbers below cover only "
            "its intact part"
        )
    if lines:
        lines.append("")
    comp = ", ".join(c or "none" for c in f["compression"]) or "-"
    done = report["ticks_done"]
    ticks = f"{report['ticks']}"
    if report["ticks_planned"] is not None:
        ticks += f" of {report['ticks_planned']} planned"
    if report["stop_reason"] is not None:
        ticks += f" (stopped: {report['stop_reason']}, {done} done)"
    else:
        ticks += " (no RunStop recorded)"
    head = [
        ("File", f"{f['path']}"),
        (
            "Size",
            f"{_size(f['size_bytes'])} ({f['size_bytes']} bytes), compression {comp}"
            f"{', TRUNCATED' if f['truncated'] else ''}",
        ),
        ("Run id", f"{report['run_id'] or '-'} ({report['kind'] or '?'})"),
        ("Scenario", f"{report['scenario'] or '-'} (seed {_g(report['seed'], 'd')})"),
        (
            "Mode",
            (report["mode"] or "-")
            + (
                f", tick period {report['tick_period_ns'] / 1e6:g} ms"
                if report["mode"] == "realtime" and report["tick_period_ns"]
                else ""
            ),
        ),
        ("Ticks", ticks),
        ("Wall duration", f"{report['wall_duration_s']:.3f} s"),
        (
            "Messages",
            f"{report['messages']}"
            + (
                f" ({report['invalid_messages']} invalid, kept raw on */_invalid)"
                if report["invalid_messages"]
                else ""
            ),
        ),
        ("Versions", ", ".join(f"{k} {v}" for k, v in sorted(report["versions"].items())) or "-"),
    ]
    lines += [f"{k + ':':<15} {v}" for k, v in head]
    lines.append("")
    width = max((len(t) for t in report["topics"]), default=5)
    lines.append(f"Topics: {len(report['topics'])}")
    lines.append(f"  {'topic':<{width}}  {'count':>7}  {'rate/s':>8}  {'schema':<22} encoding")
    for name, t in report["topics"].items():
        bad = f"  ({t['undecodable']} undecodable)" if t["undecodable"] else ""
        lines.append(
            f"  {name:<{width}}  {t['count']:>7}  {_g(t['rate_hz'], '8.1f'):>8}  "
            f"{t['schema'] or '-':<22} {t['encoding'] or '-'}{bad}"
        )
    ch = report["channel"]
    ev = ", ".join(f"{k.lower()} {v}" for k, v in ch["events"].items() if v) or "none"
    lines += ["", f"Channel events: {ev}"]
    realtime = report["mode"] == "realtime"
    for name, lp in report["loops"].items():
        w = lp["window"]
        win = (
            f"t >= {w['start_tick']}"
            if w["end_tick"] is None
            else (f"{w['start_tick']} <= t < {w['end_tick']}")
        )
        mx = "[" + ", ".join(f"{v:.3g}" for v in lp["max_abs_x"]) + "]"
        lines += [
            "",
            f"Loop {name} (index {lp['index']}): algorithm {_g(lp['algorithm'], 'd')}, "
            f"M {_g(lp['M'], 'd')}, N {_g(lp['N'], 'd')}, c {_g(lp['c'])}",
            f"  grants       {lp['grants']} granted: {lp['grants_used']} used, "
            f"{lp['grants_idle']} left unused",
            f"  sequences    {lp['sequences_sent']} sent, {lp['dropped']} dropped, "
            f"{lp['delayed']} delayed, {lp['stale_sequences']} stale",
            f"  underruns    {lp['underruns']} (fallback zero {lp['fallback_zero']}, "
            f"hold {lp['fallback_hold']}) in {lp['states']} ticks",
            f"  solves       {lp['solves']}, {lp['infeasible_solves']} infeasible; "
            f"solver time {_pct(lp['solver_time_ms'], 'ms')}",
            f"  max |x_i|    {mx} over {win}",
            f"  cost         sum V(x(t)) = {lp['cost']:.6g} ({lp['cost_in_window']:.6g} over "
            f"the window); final V = {_g(lp['final_v'])} at t = {_g(lp['final_tick'], 'd')}",
        ]
        if lp["diverged_at"] is not None:
            lines.append(f"  DIVERGED     the state is not finite from t = {lp['diverged_at']} on")
        if realtime or lp["deadline_misses"]:
            lines.append(
                f"  deadlines    {lp['deadline_misses']} missed; lateness "
                f"{_pct(lp['lateness_ms'], 'ms')}"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------- command line


def register(sub: Any) -> None:
    p = sub.add_parser("inspect", help="summarise a recording: topics, channel, loops (--json)")
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (format ncs-inspect/1, see ncs/inspect.py)",
    )
    p.add_argument(
        "--window",
        type=parse_window,
        metavar="A:B",
        help="ticks A <= t < B for max |x_i| (default: t >= M, after the first "
        "block); A: or :B leave an end open",
    )
    p.set_defaults(func=cmd_inspect)


def cmd_inspect(args: argparse.Namespace, *, out: Callable[[str], Any] | None = None) -> int:
    report = inspect_recording(args.recording, window=args.window)
    write = out or (lambda s: print(s, file=sys.stdout))
    write(
        json.dumps(json_safe(report), indent=2, allow_nan=False)
        if args.json
        else format_text(report)
    )
    return 0


__all__ = [
    "ALL_KINDS",
    "FORMAT",
    "EventColumns",
    "LoopData",
    "ReplyColumns",
    "RunData",
    "StateColumns",
    "TickColumns",
    "TopicData",
    "inspect_recording",
    "json_safe",
    "loop_summary",
    "parse_window",
    "percentiles",
    "read_run",
    "register",
    "summarize",
]
