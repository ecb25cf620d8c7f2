"""Pacing of ticks, in one object (spec §5, "Time in a co-simulation run").

Lockstep (period 0): as fast as the nodes are, deterministic. Real time: tick ``t`` starts
at ``t0 + t * period``; replies are due ``deadline_fraction`` of a period after the tick.
All times are ``time.monotonic_ns()``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass


@dataclass
class Clock:
    """Pacing of ticks: lockstep (period 0) or real time with a period in ns."""

    period_ns: int = 0
    deadline_fraction: float = 1.0
    t0_ns: int = 0

    @property
    def realtime(self) -> bool:
        return self.period_ns > 0

    def start(self) -> None:
        self.t0_ns = time.monotonic_ns()

    def tick_start_ns(self, t: int) -> int:
        return self.t0_ns + t * self.period_ns

    def wait_until(self, t_ns: int, *, stop: threading.Event | None = None) -> None:
        """Sleep until ``t_ns`` (monotonic), or until ``stop`` is set."""
        while (left := t_ns - time.monotonic_ns()) > 0:
            if stop is not None:
                if stop.wait(min(left / 1e9, 0.05)):
                    return
            else:
                time.sleep(min(left / 1e9, 0.05))

    def reply_deadline_ns(self, t: int) -> int:
        return self.tick_start_ns(t) + int(self.period_ns * self.deadline_fraction)

    def first_deadline_after(self, t_ns: int) -> int:
        """The first tick whose reply deadline is at or after ``t_ns`` (monotonic)."""
        off = self.t0_ns + int(self.period_ns * self.deadline_fraction)
        return max(0, -((off - t_ns) // self.period_ns))
