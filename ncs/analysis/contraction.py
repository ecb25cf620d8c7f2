"""The contraction that Algorithms 1 and 2 promise, checked where it is promised (spec §4).

Both algorithms solve OCP-1 at a block start ``t_b`` with the constraint
``V(x_M) <= alpha(V(x(t_b))) = c * V(x(t_b))`` (Algorithm 2 keeps that reference for the
OCP-2_h it solves inside the block). So the promise is about one tick: the block end
``t_b + M``. :func:`block_checks` compares the recorded ``V(x(t_b + M))`` with
``c * V(x(t_b))`` for every block start whose start and end states are both recorded; a
block is *met* when ``V(x(t_b + M)) <= c * V(x(t_b)) * (1 + RTOL)``, the tolerance absorbing
the rounding of an active constraint (the exact QCQP path lands on ``c`` to ~1e-15).
A disturbed plant, a dropped sequence or an infeasible solve can break the promise: that
is what the check is for, not an error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ncs.analysis.columns import StateColumns

RTOL = 1e-6
"""Relative slack of the check: solver tolerance, not a physical margin."""


@dataclass(frozen=True, slots=True)
class BlockChecks:
    """One row per checked block: its start ``t_b``, its end ``t_b + M`` (where the bound
    is checked), ``V(x(t_b))``, the bound ``c * V(x(t_b))``, ``V(x(t_b + M))`` and whether
    the bound was met."""

    start: np.ndarray
    end: np.ndarray
    v_start: np.ndarray
    bound: np.ndarray
    v_end: np.ndarray
    met: np.ndarray

    def __len__(self) -> int:
        return len(self.start)

    @property
    def violated(self) -> np.ndarray:
        return ~self.met

    def ending_in(self, start: int | None, end: int | None) -> BlockChecks:
        """The blocks whose end tick lies in ``start <= t < end`` (``None``: open)."""
        keep = np.ones(len(self), bool)
        if start is not None:
            keep &= self.end >= start
        if end is not None:
            keep &= self.end < end
        return BlockChecks(
            *(getattr(self, f)[keep] for f in ("start", "end", "v_start", "bound", "v_end", "met"))
        )


def block_checks(
    states: StateColumns, starts: np.ndarray, *, M: int, c: float, rtol: float = RTOL
) -> BlockChecks:
    """The contraction check of every block in ``starts`` (ticks) of a loop with block length
    ``M`` and rate ``c``; blocks whose start or end state is missing or not finite are left
    out."""
    t, v = states.t, states.v
    starts = np.unique(np.asarray(starts, dtype=np.int64))
    if len(t) == 0 or len(starts) == 0:
        z = np.zeros(0, np.int64)
        f = np.zeros(0)
        return BlockChecks(z, z, f, f, f, np.zeros(0, bool))
    ends = starts + M
    i0 = np.minimum(np.searchsorted(t, starts), len(t) - 1)
    i1 = np.minimum(np.searchsorted(t, ends), len(t) - 1)
    have = (t[i0] == starts) & (t[i1] == ends)
    have &= np.isfinite(v[i0]) & np.isfinite(v[i1])
    v0, v1 = v[i0[have]], v[i1[have]]
    bound = c * v0
    return BlockChecks(
        start=starts[have],
        end=ends[have],
        v_start=v0,
        bound=bound,
        v_end=v1,
        met=v1 <= bound * (1.0 + rtol),
    )
