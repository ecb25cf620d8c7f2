"""The plant side of one loop, without a bus: true plant, sequence buffer, fallbacks (§5).

``PlantLoop`` is what a plant process runs per loop and what the in-process
simulation calls directly, so both produce the same numbers: :meth:`PlantLoop.advance`
applies an ``Advance`` (the ticks ``t_apply .. t-1``, each with its deliveries).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from dynamics.lyapunov import make_V
from dynamics.models import PlantSim, compile_model
from dynamics.numeric import NumericFunction
from plant_node.buffer import Offer, SequenceBuffer
from schemas.messages import (
    Advance,
    ChannelEvent,
    ChannelEventKind,
    ControlSequence,
    InputSource,
    Measurement,
    PlantState,
    SolveStatus,
)
from schemas.scenario import LoopSpec

log = logging.getLogger(__name__)

NOISE_STREAM = 1  # rng stream id of plant noise (see plant_rng)


def plant_rng(seed: int, loop_index: int) -> np.random.Generator:
    """The seeded noise generator of one loop's plant, independent of other loops."""
    return np.random.default_rng([seed, NOISE_STREAM, loop_index])


class PlantLoop:
    def __init__(self, loop: LoopSpec, *, seed: int) -> None:
        self.loop = loop
        self.sim = PlantSim(compile_model(loop.plant), loop.x0, plant_rng(seed, loop.index))
        self.buffer = SequenceBuffer(loop.m, underrun=loop.underrun)
        self.V = NumericFunction(make_V(loop))
        self.diverged_at: int | None = None  # first t with a non-finite x(t)
        self.pos = 0  # every tick before this one is applied

    @property
    def x(self) -> np.ndarray:
        return self.sim.x

    def measurement(self, t: int, stamp_ns: int, deadline_ns: int = 0) -> Measurement:
        """``x(t)``; ``deadline_ns``: the Advance's ``solve_deadline_ns`` (0 = none)."""
        return Measurement(
            loop=self.loop.index,
            t=t,
            stamp_ns=stamp_ns,
            x=tuple(self.sim.x.tolist()),
            solve_deadline_ns=deadline_ns,
        )

    def apply(
        self, t: int, deliveries: Sequence[ControlSequence], stamp_ns: int
    ) -> tuple[PlantState, list[ChannelEvent]]:
        """Take the sequences delivered at ``t``, apply ``u(t)``, step to ``x(t+1)``."""
        events: list[ChannelEvent] = []
        fresh = False
        for seq in sorted(deliveries, key=lambda s: s.t_sent):
            if self.buffer.offer(seq) is Offer.ACCEPTED:
                fresh = True
            else:
                events.append(
                    self._event(
                        t,
                        stamp_ns,
                        ChannelEventKind.STALE_SEQUENCE,
                        f"sequence sent at t={seq.t_sent} is older than the "
                        f"buffered one (t={self.buffer.seq.t_sent})",
                    )
                )
        u, source = self.buffer.input_at(t)
        seq = self.buffer.seq
        if source is InputSource.BUFFER and fresh:  # the buffer holds a sequence of this tick
            source = InputSource.NEW_SEQUENCE
        if source in (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD):
            events.append(
                self._event(
                    t,
                    stamp_ns,
                    ChannelEventKind.BUFFER_UNDERRUN,
                    f"no buffered input for t={t}, fallback {self.loop.underrun}",
                )
            )
        from_buffer = source in (InputSource.BUFFER, InputSource.NEW_SEQUENCE)
        x = self.sim.x
        state = PlantState(
            loop=self.loop.index,
            t=t,
            stamp_ns=stamp_ns,
            x=tuple(x.tolist()),
            u=tuple(np.asarray(u, dtype=float).tolist()),
            v=self.V.scalar(x),
            source=source,
            seq_t0=seq.t0 if from_buffer else -1,
            seq_status=seq.status if from_buffer else SolveStatus.UNSPECIFIED,
        )
        self.sim.step(u, t)
        if self.diverged_at is None and not np.isfinite(self.sim.x).all():
            # nothing after this is a trajectory any more: say so once, where it happened
            self.diverged_at = t + 1
            detail = (
                f"x({t + 1}) = {_fmt(self.sim.x)} is not finite: the loop diverged "
                f"(x({t}) = {_fmt(x)}, u({t}) = {_fmt(u)})"
            )
            log.warning("loop %s: %s", self.loop.name, detail)
            events.append(self._event(t, stamp_ns, ChannelEventKind.DIVERGED, detail))
        return state, events

    def advance(self, adv: Advance, stamp_ns: int) -> list[tuple[PlantState, list[ChannelEvent]]]:
        """Apply the ticks ``adv.t_apply .. adv.t - 1``, each with the sequences delivered at
        it: the state and events of each tick. ``adv`` must start where the last one ended."""
        if adv.t_apply != self.pos:
            raise ValueError(
                f"loop {self.loop.name}: an advance from t={adv.t_apply}, but every tick "
                f"before t={self.pos} (and none after) is applied"
            )
        by_t: dict[int, list[ControlSequence]] = {}
        for d in adv.deliveries:
            by_t.setdefault(d.t, []).append(d.sequence)
        out = [self.apply(t, by_t.get(t, ()), stamp_ns) for t in range(adv.t_apply, adv.t)]
        self.pos = adv.t
        return out

    def _event(self, t: int, stamp_ns: int, kind: ChannelEventKind, detail: str) -> ChannelEvent:
        return ChannelEvent(t=t, stamp_ns=stamp_ns, loop=self.loop.index, kind=kind, detail=detail)


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(a):.6g}" for a in v) + "]"
