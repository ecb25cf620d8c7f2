"""What a sweep measures per loop and point (maths in ../shared/spec/fsclf-mpc.md §2-§5).

Metrics of one loop in one run of ``T`` ticks (``V`` the loop's fs-CLF, ``p`` the period):

* ``certified``: ``controller_node.fsclf.is_fsclf(loop, p)``, i.e. ``V`` is a ``p``-step fs-CLF
  with the loop's rate ``c`` (spec §2: exact formula when it applies, else sampled evidence);
* ``solves`` / ``infeasible_solves`` / ``underruns``: :mod:`ncs.analysis.counts`;
* ``max_abs_x``: ``max |x_i(t)|`` over ``t >= transient`` (default ``T // 2``);
* ``cost``: ``sum_{t<T} V(x(t))`` (closed-loop cost);
* ``stable``: the criterion in :data:`CRITERION` (the number it uses is ``v_end_ratio``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ncs.analysis.columns import StateColumns
from ncs.analysis.counts import LoopCounts
from schemas import scenario as sc
from schemas.errors import RunError

DEFAULT_SETTLE = 1e-3
CRITERION = (
    "stable = max V(x(t)) over the last period-aligned window of the run "
    "(ticks [(q-1)p, qp), q = T div p) <= {settle:g} * V(x(0)); "
    "infeasible solves do not enter the verdict"
)


def criterion_text(settle: float) -> str:
    return CRITERION.format(settle=settle)


@dataclass
class LoopMetrics:
    algorithm: int
    M: int
    certified: bool
    solves: int
    infeasible_solves: int
    underruns: int
    max_abs_x: float
    cost: float
    v0: float
    v_end: float
    v_end_ratio: float
    stable: bool

    @property
    def feasible_solves(self) -> int:
        return self.solves - self.infeasible_solves

    def to_json(self) -> dict[str, Any]:
        return {
            "algorithm": self.algorithm,
            "M": self.M,
            "certified": self.certified,
            "solves": self.solves,
            "feasible_solves": self.feasible_solves,
            "infeasible_solves": self.infeasible_solves,
            "underruns": self.underruns,
            "max_abs_x": self.max_abs_x,
            "cost": self.cost,
            "v0": self.v0,
            "v_end": self.v_end,
            "v_end_ratio": self.v_end_ratio,
            "stable": self.stable,
        }


def end_window(ticks: int, period: int) -> range:
    """The last period-aligned window ``[(q-1)p, qp)`` of a run, ``q = ticks // p``."""
    q = ticks // period
    return range((q - 1) * period, q * period) if q >= 1 else range(ticks)


def loop_metrics(
    states: StateColumns,
    counts: LoopCounts,
    *,
    period: int,
    certified: bool,
    algorithm: int,
    M: int,
    transient: int | None = None,
    settle: float = DEFAULT_SETTLE,
) -> LoopMetrics:
    """Metrics of one loop from its states (sorted by tick) and counts, see module doc."""
    T = len(states)
    if T == 0:
        raise RunError("a loop produced no plant states")
    t_tr = T // 2 if transient is None else min(transient, T - 1)
    v = states.v.tolist()
    late = states.x[t_tr:]
    max_x = float(np.abs(late).max()) if late.size else 0.0
    v0 = v[0]
    v_end = max(v[t] for t in end_window(T, period))
    ratio = v_end / v0 if v0 > 0 else (0.0 if v_end == 0 else math.inf)
    return LoopMetrics(
        algorithm=algorithm,
        M=M,
        certified=certified,
        solves=counts.solves,
        infeasible_solves=counts.infeasible,
        underruns=counts.underruns,
        max_abs_x=max_x,
        cost=math.fsum(v),
        v0=v0,
        v_end=v_end,
        v_end_ratio=ratio,
        stable=bool(math.isfinite(ratio) and ratio <= settle),
    )


@functools.lru_cache(maxsize=256)
def _certified(loop: sc.LoopSpec, period: int, samples: int, seed: int) -> bool:
    from controller_node.fsclf import is_fsclf  # CasADi: only when a sweep runs

    return bool(is_fsclf(loop, period, samples=samples, seed=seed))


def certified(loop: sc.LoopSpec, period: int, *, samples: int = 64, seed: int = 0) -> bool:
    """``V`` of ``loop`` is a ``period``-step fs-CLF (cached per process; M, N, index ignored)."""
    return _certified(replace(loop, index=0, M=1, N=1), period, samples, seed)
