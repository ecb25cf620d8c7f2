"""What a loop's run counts: solves, infeasible solves, buffer underruns (spec §4, §5).

The one place these are counted, from a loop's columns, whether they come from a
recording (``ncs inspect``, a ``--bus`` sweep point) or from an in-process run
(``ncs simulate``, a sweep point): the figures cannot drift apart.

* a *solve* is a controller reply that carries SolverStats;
* an *infeasible* solve is one whose status is neither ``OPTIMAL`` nor ``DEADLINE_CUT`` (the
  controller then sent the tail of its plan, the soft problem's solution or zeros, spec §4);
* a *deadline cut* is a solve stopped at the end of its tick in real time (the tail of
  the plan went out, or nothing): it says nothing about feasibility;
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
    deadline_cuts: int
    underruns: int
    fallback_zero: int
    fallback_hold: int


def loop_counts(states: StateColumns, replies: ReplyColumns) -> LoopCounts:
    """The counts of one loop (see the module docstring)."""
    solved = replies.has_stats
    cut = solved & (replies.status == SolveStatus.DEADLINE_CUT)
    zero = int(np.sum(states.source == InputSource.FALLBACK_ZERO))
    hold = int(np.sum(states.source == InputSource.FALLBACK_HOLD))
    return LoopCounts(
        solves=int(solved.sum()),
        infeasible=int(np.sum(solved & ~cut & (replies.status != SolveStatus.OPTIMAL))),
        deadline_cuts=int(cut.sum()),
        underruns=zero + hold,
        fallback_zero=zero,
        fallback_hold=hold,
    )
