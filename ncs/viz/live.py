"""A run in Rerun while it goes on: :class:`LiveLogger`, fed message by message by the recorder.

It logs the entities of :func:`ncs.viz.rerun.log_run`, with the same names and styles
(:mod:`ncs.viz.style`), and only queues data on the Rerun stream (Rerun sends in a background
thread), so it cannot change the loops' timing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ncs.analysis.columns import BLOCK_START_PROBLEM
from ncs.viz.rerun import blueprint
from ncs.viz.style import (
    _WARN_EVENTS,
    TICK,
    WALL,
    Paths,
    _event_styles,
    _series_styles,
)
from schemas import keys
from schemas import messages as m
from schemas import scenario as sc
from schemas.errors import NcsError

if TYPE_CHECKING:
    import rerun as rr

log = logging.getLogger(__name__)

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
        self._run_id: str | None = None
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

    def _paths_for(self, run_id: str | None) -> Paths | None:
        """The entity paths (stable: no run id in them) for messages of ``run_id``; None for
        a message of another run than the first one seen."""
        if self._paths is None:
            self._paths = Paths("")
            self._run_id = run_id
            for entity, style in _event_styles(self._paths):
                self.stream.log(entity, style, static=True)
        return self._paths if run_id == self._run_id else None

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
            run_id, _kind, loop_name = keys.parse_topic(topic)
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
