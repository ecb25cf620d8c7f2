"""How a run looks in Rerun: entity paths, colours, markers (shared by the offline and the
live logger, so that a recording and a live run look the same).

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
"""

from __future__ import annotations

import numpy as np

from schemas import messages as m

APPLICATION_ID = "ncs-cosim"
TICK = "tick"
WALL = "wall_time"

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

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix.strip("/")  # "" (stable topics) or "ncs/<run>" (older files)

    def _at(self, *parts: str) -> str:
        return "/".join(p for p in (self.prefix, *parts) if p)

    def state(self, loop: str) -> str:
        return self._at("loop", loop, "state")

    def reply(self, loop: str) -> str:
        return self._at("loop", loop, "reply")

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
        return self._at("clock", "tick")

    def grant(self, loop: str) -> str:
        return f"{self.tick}/{loop}"

    @property
    def event(self) -> str:
        return self._at("channel", "event")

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
