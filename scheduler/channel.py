"""The channel without a bus: grants of the slot table, seeded impairments, per-loop delivery
queues, and when a loop's plant must be told to advance (spec §5).

Impairments are drawn per packet from a generator seeded by ``(seed, loop, t_sent)``, so a
packet's fate does not depend on the order in which replies arrive (real time) nor on how
far other loops have got (lockstep), and the in-process run draws exactly what the scheduler
process draws. A sequence sent at ``t`` goes through three stages (:meth:`ChannelCore.submit`):

1. *contention* (``contention = "priority"``): of the loops the slot of ``t`` grants, the
   ``capacity`` of highest priority get through, ties drawn from ``(seed, t)``; the others'
   sequences are lost (``PREEMPTED``). Decided on the slot table, never on who sends, so no
   loop's fate depends on another loop's state;
2. *loss*: independently with ``drop_probability``, or by the loop's Gilbert-Elliott chain,
   whose state at ``t`` is a function of ``(seed, chain, t)`` (:mod:`scheduler.impairments`)
   and whose loss draw is the packet's (``DROP``);
3. *delay*: fixed (``delay_ticks`` with ``delay_probability``) or drawn from the loop's
   distribution (``DELAY``).

**Why each loop is its own group.** A loop's grants come from a static slot table (a
function of the tick alone) and the fate of its packets from ``(seed, loop, t_sent)`` (and
a contention decided on the slot table, with ties drawn from ``(seed, t)``); its plant,
controller and delivery queue are its own. So nothing in loop ``i``'s evolution
depends on another loop, and in lockstep loop ``i``'s tick ``t + 1`` may begin as soon as
its own tick ``t`` is done (spec §5, "Time in a co-simulation run"). :attr:`ChannelCore.groups`
is the partition of the loops into groups whose grants depend on each other; a channel whose
grants at ``t`` depend on several loops' states (contention, event-triggered access) must put
those loops in one group, which the scheduler then advances together.

**When an Advance is due.** A loop's plant applies ticks only when the scheduler sends it an
``Advance`` (apply ``t_apply .. t-1``, then tick ``t`` begins). In lockstep
(:meth:`ChannelCore.next_stop`) a loop is advanced straight to its next grant: between grants
nothing reaches its plant but deliveries, and all of those come from replies already
submitted, so one message carries them all. In real time (:meth:`ChannelCore.due_now`) a
loop is advanced at the start of every tick that grants it or that follows a tick with a
delivery for it, so a plant applies a sequence one tick after it was delivered at the latest.
"""

from __future__ import annotations

from collections import defaultdict

from numpy.random import Generator, default_rng

from scheduler.impairments import SHARED_CHAIN, GilbertElliott, delay_ticks, winners
from schemas.messages import (
    Advance,
    ChannelEvent,
    ChannelEventKind,
    ControllerReply,
    ControlSequence,
    Delivery,
    ReplyKind,
    Tick,
)
from schemas.scenario import ChannelSpec

IMPAIRMENT_STREAM = 2


class ChannelCore:
    def __init__(self, channel: ChannelSpec, *, seed: int, n_loops: int) -> None:
        self.spec = channel
        self.seed = seed
        self.n_loops = n_loops
        # loop -> due tick -> sequences
        self._queue: list[defaultdict[int, list[ControlSequence]]] = [
            defaultdict(list) for _ in range(n_loops)
        ]
        # the next tick at which each loop is granted, per slot (for next_stop)
        self._granted_slots: list[list[int]] = [
            [s for s, slot in enumerate(channel.slots) if i in slot] for i in range(n_loops)
        ]
        # each loop's Gilbert-Elliott chain (None: drop_probability), one object if shared
        shared: GilbertElliott | None = None
        self._chains: list[GilbertElliott | None] = []
        for i in range(n_loops):
            spec = channel.loss_of(i)
            if spec is None:
                self._chains.append(None)
            elif spec.shared:
                shared = shared or GilbertElliott(spec, seed=seed, key=SHARED_CHAIN)
                self._chains.append(shared)
            else:
                self._chains.append(GilbertElliott(spec, seed=seed, key=i))

    @property
    def groups(self) -> list[list[int]]:
        """Loops whose grants depend on each other; with a static slot table, each loop alone."""
        return [[i] for i in range(self.n_loops)]

    # -- the slot table

    def tick(self, t: int, stamp_ns: int) -> tuple[Tick, list[ChannelEvent]]:
        """The record of tick ``t`` (its slot's grants) and its idle-slot event, if any."""
        slot = t % self.spec.period
        granted = self.spec.slots[slot]
        events = []
        if not granted:
            events.append(
                event(t, stamp_ns, -1, ChannelEventKind.IDLE_SLOT, f"slot {slot} is idle")
            )
        return Tick(t=t, stamp_ns=stamp_ns, granted=tuple(granted), slot=slot), events

    def granted(self, loop: int, t: int) -> bool:
        return loop in self.spec.slots[t % self.spec.period]

    def next_grant(self, loop: int, t: int) -> int | None:
        """The first tick ``>= t`` at which ``loop`` is granted (None: never)."""
        slots = self._granted_slots[loop]
        if not slots:
            return None
        period = self.spec.period
        base, s = divmod(t, period)
        for g in slots:
            if g >= s:
                return base * period + g
        return (base + 1) * period + slots[0]

    def next_stop(self, loop: int, start: int, limit: int) -> tuple[int, bool]:
        """Lockstep: the tick the next Advance of ``loop`` begins, and whether it is a grant:
        the loop's first grant at or after ``start`` (the tick after the last grant it used,
        0 at first), or ``limit`` (the end of the run, or the lead bound) if that comes
        first."""
        g = self.next_grant(loop, start)
        if g is not None and g < limit:
            return g, True
        return limit, False

    def due_now(self, loop: int, pos: int, t: int) -> bool:
        """Real time: whether ``loop`` (applied up to ``pos``) must be advanced at the start
        of tick ``t``: it is granted at ``t``, or a sequence is due for it before ``t``."""
        if self.granted(loop, t):
            return True
        q = self._queue[loop]
        return any(pos <= due < t for due in q)

    # -- replies and deliveries

    def submit(self, reply: ControllerReply, t: int, stamp_ns: int) -> list[ChannelEvent]:
        """A controller's reply to the grant of tick ``reply.t``, handled at tick ``t``:
        contention, loss, delay (module docstring), each drawn from ``seq.t_sent``.

        A grant left unused makes no event: the reply (kind ``UNUSED_GRANT``) already says so
        in the recording. ``DELAY`` is the channel's drawn delay only: a late reply handled
        at ``t > seq.t_sent`` is delivered at ``t`` at the earliest, and its lateness is the
        ``DEADLINE_MISS`` the real-time clock records, so every drop, delay and preemption
        is a function of ``(seed, loop, t_sent)`` in either clock.
        """
        if reply.kind == ReplyKind.UNUSED_GRANT:
            return []
        seq = reply.sequence
        sent = f"sequence of loop {seq.loop} sent at t={seq.t_sent}"
        if (lost := self._preempted(seq.loop, seq.t_sent)) is not None:
            return [event(t, stamp_ns, seq.loop, ChannelEventKind.PREEMPTED, f"{sent} {lost}")]
        rng = default_rng([self.seed, IMPAIRMENT_STREAM, seq.loop, seq.t_sent])
        if (why := self._dropped(seq.loop, seq.t_sent, rng)) is not None:
            return [event(t, stamp_ns, seq.loop, ChannelEventKind.DROP, f"{sent} dropped{why}")]
        drawn = self._delay(seq.loop, rng)
        due = max(t, seq.t_sent + drawn)
        self._queue[seq.loop][due].append(seq)
        if drawn:
            late = (
                f" (the reply came late; the channel's delay is {drawn})"
                if due > seq.t_sent + drawn
                else ""
            )
            return [
                event(
                    t,
                    stamp_ns,
                    seq.loop,
                    ChannelEventKind.DELAY,
                    f"{sent} delivered at t={due}{late}",
                    delay_ticks=drawn,
                )
            ]
        return []

    def _preempted(self, loop: int, t: int) -> str | None:
        """Contention: why ``loop``'s sequence of tick ``t`` lost the slot, or None."""
        sp = self.spec
        if sp.contention != "priority":
            return None
        granted = sp.granted(t)
        through = winners(granted, capacity=sp.capacity, priority=sp.priority, seed=self.seed, t=t)
        if loop in through:
            return None
        return (
            f"lost the slot to loops {', '.join(map(str, sorted(through)))} (capacity "
            f"{sp.capacity} shared by priority among {len(granted)} granted)"
        )

    def _dropped(self, loop: int, t: int, rng: Generator) -> str | None:
        """Loss: None if the sequence gets through, else the words after "dropped"."""
        chain = self._chains[loop]
        if chain is None:
            p = self.spec.drop_probability
            return "" if p and rng.random() < p else None
        bad = chain.bad(t)
        p = chain.spec.loss_bad if bad else chain.spec.loss_good
        if rng.random() < p:
            return f" (Gilbert-Elliott, {'bad' if bad else 'good'} state)"
        return None

    def _delay(self, loop: int, rng: Generator) -> int:
        spec = self.spec.delay_of(loop)
        if spec is not None:
            return delay_ticks(spec, rng.random())
        sp = self.spec
        return sp.delay_ticks if sp.delay_ticks and rng.random() < sp.delay_probability else 0

    def take(self, loop: int, t_from: int, t_to: int) -> list[Delivery]:
        """The sequences due for ``loop`` at ticks ``t_from <= t < t_to``, out of the queue,
        by tick, then by the tick they were sent."""
        q = self._queue[loop]
        out = []
        for due in sorted(d for d in q if t_from <= d < t_to):
            for seq in sorted(q.pop(due), key=lambda s: s.t_sent):
                out.append(Delivery(t=due, sequence=seq))
        return out

    def advance(
        self, loop: int, t_apply: int, t: int, granted: bool, stamp_ns: int, deadline_ns: int = 0
    ) -> Advance:
        """The Advance of ``loop``: apply ``t_apply .. t-1`` with what is due, then ``t``;
        ``deadline_ns``: when a granted tick's solve must be done (wall clock; 0 = none)."""
        return Advance(
            loop=loop,
            t_apply=t_apply,
            t=t,
            granted=granted,
            deliveries=tuple(self.take(loop, t_apply, t)),
            stamp_ns=stamp_ns,
            solve_deadline_ns=deadline_ns if granted else 0,
        )

    def pending(self) -> int:
        return sum(len(v) for q in self._queue for v in q.values())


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
