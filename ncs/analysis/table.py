"""The per-tick table of a run: one CSV row per loop and tick (``simulate --csv``, ``export``).

Columns ``loop, t, x0.., u0.., V, status``: ``x`` the state at ``t``, ``u`` the input applied
at ``t``, ``V = V(x(t))``, ``status`` the solve behind a fresh input (``optimal``,
``infeasible_tail``, ...), else ``buffer`` or ``underrun``. Floats are written with ``repr``,
so a bus run's export and the in-process run compare byte for byte. Rows are sorted by loop
index, then tick; loops of smaller dimension leave their extra cells empty.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Iterable, Iterator, Sequence

from ncs.analysis.columns import StateColumns
from schemas.messages import InputSource, SolveStatus

LoopStates = tuple[int, str, StateColumns]
"""``(loop index, loop name, its states)``."""


def row_status(source: int, seq_status: int) -> str:
    """The ``status`` column: the solve behind a fresh input, else buffer or underrun."""
    if source == InputSource.NEW_SEQUENCE:
        return SolveStatus(seq_status).name.lower()
    if source == InputSource.BUFFER:
        return "buffer"
    return "underrun"


def csv_header(n: int, m: int) -> list[str]:
    return ["loop", "t", *(f"x{i}" for i in range(n)), *(f"u{j}" for j in range(m)), "V", "status"]


def rows(loops: Iterable[LoopStates]) -> Iterator[list[str]]:
    """The header, then one row per loop and tick."""
    loops = sorted(loops, key=lambda lp: lp[0])
    n = max((st.x.shape[1] for _, _, st in loops if st.x.ndim == 2 and len(st)), default=0)
    m = max((st.u.shape[1] for _, _, st in loops if st.u.ndim == 2 and len(st)), default=0)
    yield csv_header(n, m)
    for _index, name, st in loops:
        if not len(st):
            continue
        lp_n, lp_m = st.x.shape[1], st.u.shape[1]
        pad_x, pad_u = [""] * (n - lp_n), [""] * (m - lp_m)
        for i in range(len(st)):
            yield [
                name,
                str(int(st.t[i])),
                *(repr(float(v)) for v in st.x[i]),
                *pad_x,
                *(repr(float(v)) for v in st.u[i]),
                *pad_u,
                repr(float(st.v[i])),
                row_status(int(st.source[i]), int(st.seq_status[i])),
            ]


def write_csv(dest: str, loops: Sequence[LoopStates]) -> None:
    """Write the table to ``dest`` (a path, or ``-`` for standard output)."""
    fh = sys.stdout if dest == "-" else open(dest, "w", newline="", encoding="utf-8")  # noqa: SIM115
    try:
        csv.writer(fh, lineterminator="\n").writerows(rows(loops))
    finally:
        if fh is not sys.stdout:
            fh.close()
