"""The channel without a bus: periodic grants, seeded impairments, delivery queue (§5).

Impairments are drawn per packet from a generator seeded by ``(seed, loop,
t_sent)``, so a packet's fate does not depend on the order in which replies
arrive (real time mode) and the in-process run draws exactly what the
scheduler process draws.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from schemas.messages import (
    Apply,
    ChannelEvent,
    ChannelEventKind,
    ControllerReply,
    ControlSequence,
    ReplyKind,
    Tick,
)
from schemas.scenario import ChannelSpec

IMPAIRMENT_STREAM = 2


class ChannelCore:
    def __init__(self, channel: ChannelSpec, *, seed: int) -> None:
        self.spec = channel
        self.seed = seed
        self._queue: dict[int, list[ControlSequence]] = defaultdict(list)

    def begin(self, t: int, stamp_ns: int) -> tuple[Tick, list[ChannelEvent]]:
        slot = t % self.spec.period
        granted = self.spec.slots[slot]
        events = []
        if not granted:
            events.append(
                event(t, stamp_ns, -1, ChannelEventKind.IDLE_SLOT, f"slot {slot} is idle")
            )
        return Tick(t=t, stamp_ns=stamp_ns, granted=tuple(granted), slot=slot), events

    def submit(self, reply: ControllerReply, t: int, stamp_ns: int) -> list[ChannelEvent]:
        """A controller's reply to the grant of tick ``reply.t``, handled at tick ``t``.

        A grant left unused makes no event: the reply (kind ``UNUSED_GRANT``) already says
        so in the recording, and the event was one more message on the bus per loop and
        tick for Algorithm 1 loops inside a block (recordings made before still hold them).
        """
        if reply.kind == ReplyKind.UNUSED_GRANT:
            return []
        seq = reply.sequence
        rng = np.random.default_rng([self.seed, IMPAIRMENT_STREAM, seq.loop, seq.t_sent])
        sp = self.spec
        if sp.drop_probability and rng.random() < sp.drop_probability:
            return [
                event(
                    t,
                    stamp_ns,
                    seq.loop,
                    ChannelEventKind.DROP,
                    f"sequence of loop {seq.loop} sent at t={seq.t_sent} dropped",
                )
            ]
        delay = 0
        if sp.delay_ticks and rng.random() < sp.delay_probability:
            delay = sp.delay_ticks
        due = max(t, seq.t_sent + delay)
        self._queue[due].append(seq)
        if due > seq.t_sent:
            return [
                event(
                    t,
                    stamp_ns,
                    seq.loop,
                    ChannelEventKind.DELAY,
                    f"sequence of loop {seq.loop} sent at t={seq.t_sent} delivered at t={due}",
                    delay_ticks=due - seq.t_sent,
                )
            ]
        return []

    def apply(self, t: int, stamp_ns: int) -> Apply:
        due = sorted(self._queue.pop(t, []), key=lambda s: (s.loop, s.t_sent))
        return Apply(t=t, stamp_ns=stamp_ns, deliveries=tuple(due))

    def pending(self) -> int:
        return sum(len(v) for v in self._queue.values())


def event(
    t: int,
    stamp_ns: int,
    loop: int,
    kind: ChannelEventKind,
    detail: str,
    *,
    delay_ticks: int = 0,
    lateness_ns: int = 0,
) -> ChannelEvent:
    return ChannelEvent(
        t=t,
        stamp_ns=stamp_ns,
        loop=loop,
        kind=kind,
        delay_ticks=delay_ticks,
        lateness_ns=lateness_ns,
        detail=detail,
    )
