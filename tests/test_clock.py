"""The real-time clock's arithmetic (spec §5, "Time in a co-simulation run")."""

from __future__ import annotations

import pytest

from scheduler.clock import Clock
from schemas import scenario as sc
from schemas.errors import ConfigError


@pytest.mark.parametrize("fraction", [0.25, 0.5, 1.0])
def test_a_late_reply_is_due_at_the_first_tick_whose_deadline_it_met(fraction):
    clock = Clock(period_ns=1000, deadline_fraction=fraction, t0_ns=50_000)
    for t in range(5):
        deadline = clock.reply_deadline_ns(t)
        assert deadline == 50_000 + t * 1000 + int(1000 * fraction)
        assert clock.first_deadline_after(deadline) == t  # on the deadline: in time for t
        assert clock.first_deadline_after(deadline + 1) == t + 1  # just after: the next one
        assert clock.first_deadline_after(deadline - 999) == t
    assert clock.first_deadline_after(0) == 0  # before the run: tick 0


LOOP = """
[[loops]]
name = "a"
model = "reference"
x0 = [-1.0, 1.0, 1.0]
P = [[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]]
c = 0.9
algorithm = 1
M = 3
"""


def test_the_deadline_fraction_is_read_and_checked():
    assert sc.loads("[run]\n" + LOOP).run.deadline_fraction == 1.0  # the end of the tick
    assert sc.loads("[run]\ndeadline_fraction = 0.5\n" + LOOP).run.deadline_fraction == 0.5
    for bad in ("0", "1.5", '"half"'):
        with pytest.raises(ConfigError, match="run.deadline_fraction"):
            sc.loads(f"[run]\ndeadline_fraction = {bad}\n" + LOOP)
