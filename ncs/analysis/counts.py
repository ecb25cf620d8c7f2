"""What a loop's run counts: solves, infeasible solves, buffer underruns (spec §4, §5).

The one place these are counted, from a loop's columns, whether they come from a
recording (``ncs inspect``, a ``--bus`` sweep point) or from an in-process run
(``ncs simulate``, a sweep point): the figures cannot drift apart.

* a *solve* is a controller reply that carries SolverStats;
* an *infeasible* solve is one whose status is not ``OPTIMAL`` (the controller then sent the
  tail of its plan, the soft problem's solution or zeros, spec §4);
* an *underrun* is a tick whose input came from the plant's fallback (``FALLBACK_ZERO`` or
  ``FALLBACK_HOLD``: the buffer had nothing for it, spec §5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ncs.analysis.columns import ReplyColumns, StateColumns
from schemas.messages import InputSource, SolveStatus


@dataclass(frozen=True, slots=True)
class LoopCounts:
    solves: int
    infeasible: int
    underruns: int
    fallback_zero: int
    fallback_hold: int


def loop_counts(states: StateColumns, replies: ReplyColumns) -> LoopCounts:
    """The counts of one loop (see the module docstring)."""
    solved = replies.has_stats
    zero = int(np.sum(states.source == InputSource.FALLBACK_ZERO))
    hold = int(np.sum(states.source == InputSource.FALLBACK_HOLD))
    return LoopCounts(
        solves=int(solved.sum()),
        infeasible=int(np.sum(solved & (replies.status != SolveStatus.OPTIMAL))),
        underruns=zero + hold,
        fallback_zero=zero,
        fallback_hold=hold,
    )
