"""Pacing of ticks, in one object (spec §5, "Time in a co-simulation run").

Lockstep (period 0): as fast as the nodes are, deterministic. Real time: tick ``t`` starts
at ``t0 + t * period``; replies are due ``deadline_fraction`` of a period after the tick.
All times are ``time.monotonic_ns()``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from schemas.scenario import RunSpec


@dataclass
class Clock:
    """Pacing of ticks: lockstep (period 0) or real time with a period in ns."""

    period_ns: int = 0
    deadline_fraction: float = 1.0
    t0_ns: int = 0  # the start of tick 0, monotonic
    t0_wall_ns: int = 0  # the same on the wall clock (read once: one offset for the run)

    @classmethod
    def of(cls, run: RunSpec) -> Clock:
        """The clock of ``[run]``: its period in real time, lockstep otherwise."""
        return cls(
            period_ns=run.tick_period_ns if run.realtime else 0,
            deadline_fraction=run.deadline_fraction,
        )

    @property
    def realtime(self) -> bool:
        return self.period_ns > 0

    def start(self, lead_ns: int = 0) -> None:
        """Tick 0 starts ``lead_ns`` from now."""
        self.t0_ns = time.monotonic_ns() + lead_ns
        self.t0_wall_ns = time.time_ns() + lead_ns

    def wall_ns(self, mono_ns: int) -> int:
        """A monotonic time on the wall clock, with the offset read at the start."""
        return self.t0_wall_ns + (mono_ns - self.t0_ns)

    def tick_start_ns(self, t: int) -> int:
        return self.t0_ns + t * self.period_ns

    def reply_deadline_ns(self, t: int) -> int:
        return self.tick_start_ns(t) + int(self.period_ns * self.deadline_fraction)

    def first_deadline_after(self, t_ns: int) -> int:
        """The first tick whose reply deadline is at or after ``t_ns`` (monotonic)."""
        off = self.t0_ns + int(self.period_ns * self.deadline_fraction)
        return max(0, -((off - t_ns) // self.period_ns))
