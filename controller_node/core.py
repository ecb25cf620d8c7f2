"""The controller side of one loop, without a bus: measurement in, reply out (§4, §5).

In real time a measurement carries ``solve_deadline_ns`` (the end of its tick, wall
clock): the solve is cut there (``controller_node.algorithms``, "Deadlines"). A reply
whose solve was cut and that has no tail to send is an ``UNUSED_GRANT`` carrying the
``DEADLINE_CUT`` statistics, so that every cut is counted.

The statistics say how the solve went (its starts among them) and, where the guard sent
the fallback instead of the solve's plan (``controller_node/guard.py``), why (``guard``),
with the slack of the fallback sent; :func:`guard_event` makes that a ``PLAN_GUARDED``
channel event, the same in a bus run and in ``ncs simulate``.
"""

from __future__ import annotations

import time

import numpy as np

from controller_node.algorithms import Decision, make_policy
from schemas.messages import (
    ChannelEvent,
    ChannelEventKind,
    ControllerReply,
    ControlSequence,
    Measurement,
    ReplyKind,
    SolverStats,
)
from schemas.scenario import LoopSpec


class ControllerLoop:
    def __init__(self, loop: LoopSpec, *, solver: str = "sqp", deadlines: bool = False) -> None:
        """``deadlines``: measurements will carry deadlines (a real-time run)."""
        self.loop = loop
        self.policy = make_policy(loop, solver=solver, deadlines=deadlines)

    def prime(self) -> None:
        """Solve the first two blocks of a nominal run once, before the run (real time: the
        first solves of a loop built its solver's caches inside their ticks; see
        :meth:`~controller_node.algorithms.Policy.prime`)."""
        self.policy.prime(np.asarray(self.loop.x0, dtype=float), 2 * self.loop.M)

    def on_measurement(self, meas: Measurement, stamp_ns: int) -> ControllerReply:
        deadline = None
        if meas.solve_deadline_ns:  # the wall-clock deadline on this process's perf counter
            deadline = time.perf_counter_ns() + (meas.solve_deadline_ns - time.time_ns())
        d = self.policy.on_grant(meas.t, np.asarray(meas.x, dtype=float), deadline_ns=deadline)
        return reply_of(self.loop, d, stamp_ns)


def reply_of(loop: LoopSpec, d: Decision, stamp_ns: int) -> ControllerReply:
    stats = None
    if d.solution is not None:
        s = d.solution
        stats = SolverStats(
            status=s.status,
            iterations=s.iterations,
            solve_time_ns=s.solve_time_ns,
            objective=s.cost,
            slack=s.slack if d.slack is None else d.slack,
            problem=s.problem,
            horizon=s.u.shape[0],
            starts=s.starts,
            starts_time_ns=s.starts_time_ns,
            guard=d.guard,
        )
    if d.unused:
        return ControllerReply(
            loop=loop.index,
            t=d.t,
            stamp_ns=stamp_ns,
            kind=ReplyKind.UNUSED_GRANT,
            sequence=None,
            stats=stats,  # None, except for a solve cut at its deadline with no tail
        )
    seq = ControlSequence(
        loop=loop.index,
        t_sent=d.t,
        t0=d.t,
        m=loop.m,
        u=tuple(np.asarray(d.u, dtype=float).reshape(-1).tolist()),
        status=d.status,
    )
    return ControllerReply(
        loop=loop.index,
        t=d.t,
        stamp_ns=stamp_ns,
        kind=ReplyKind.SEQUENCE,
        sequence=seq,
        stats=stats,
    )


def guard_event(reply: ControllerReply) -> ChannelEvent | None:
    """The ``PLAN_GUARDED`` event of ``reply`` when its guard sent the fallback instead of
    the solve's plan (the reason as detail), else None."""
    if reply.stats is None or not reply.stats.guard:
        return None
    return ChannelEvent(
        t=reply.t,
        stamp_ns=reply.stamp_ns,
        loop=reply.loop,
        kind=ChannelEventKind.PLAN_GUARDED,
        detail=reply.stats.guard,
    )
