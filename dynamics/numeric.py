"""Calling a CasADi function on NumPy data without CasADi's Python-side conversions.

A plain ``f(x, u, t)`` converts every argument to a ``DM`` and every result back, which
costs more than a small function's own arithmetic (bench/README.md has the figures).
:class:`NumericFunction` binds fixed NumPy buffers to a ``casadi.FunctionBuffer`` once and
then only copies numbers in and out. The same compiled function runs either way, so the
results are the same to the bit.

Inputs and outputs are dense arrays: a function with a structurally sparse
output (``A x`` where a row of ``A`` is zero) is wrapped in a dense one first.
Matrices are column-major like CasADi's (``np.ravel(a, order="F")``). A
``NumericFunction`` is not thread-safe: it owns one set of buffers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np


class NumericFunction:
    def __init__(self, f: ca.Function) -> None:
        f = dense(f)
        self.function = f
        self.names_in = [f.name_in(i) for i in range(f.n_in())]
        self.names_out = [f.name_out(i) for i in range(f.n_out())]
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._index_in = {n: i for i, n in enumerate(self.names_in)}
        buf, self._eval = f.buffer()
        for i, a in enumerate(self._in):
            buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            buf.set_res(i, memoryview(a))
        self._buf = buf  # owns the pointers to our arrays: keep both alive together

    def __call__(self, *args: Any, **kwargs: Any) -> dict[str, np.ndarray]:
        """Evaluate on positional and/or named inputs (missing ones are 0, as in CasADi);
        returns copies of the outputs, by name, as flat arrays."""
        self._set(args, kwargs)
        self._eval()
        return {n: o.copy() for n, o in zip(self.names_out, self._out, strict=True)}

    def first(self, *args: Any) -> np.ndarray:
        """The first output only (a copy), for the common one-output function."""
        self._set(args, {})
        self._eval()
        return self._out[0].copy()

    def scalar(self, *args: Any) -> float:
        """The first output as a float (a scalar function such as V)."""
        self._set(args, {})
        self._eval()
        return float(self._out[0][0])

    def stats(self) -> dict:
        """The function's statistics for the last call (solvers: ``success``...)."""
        return self._buf.stats()

    def _set(self, args: Sequence[Any], kwargs: dict[str, Any]) -> None:
        if kwargs:
            for a in self._in:
                a[:] = 0.0
        for dst, value in zip(self._in, args, strict=False):
            _fill(dst, value)
        for dst in self._in[len(args) :] if not kwargs else ():
            dst[:] = 0.0
        for name, value in kwargs.items():
            _fill(self._in[self._index_in[name]], value)


def _fill(dst: np.ndarray, value: Any) -> None:
    kind = type(value)
    if kind is np.ndarray:  # the common cases first: no np.ndim, which converts the value
        if value.ndim > 1:
            value = value.ravel(order="F")
    elif kind is not float and kind is not int and np.ndim(value) > 1:
        value = np.ravel(value, order="F")
    dst[:] = value


def dense(f: ca.Function) -> ca.Function:
    """``f`` itself if all its inputs and outputs are dense, else a dense wrapper of it."""
    if all(f.sparsity_in(i).is_dense() for i in range(f.n_in())) and all(
        f.sparsity_out(i).is_dense() for i in range(f.n_out())
    ):
        return f
    sym = ca.SX if f.is_a("SXFunction") else ca.MX
    ins = [sym.sym(f.name_in(i), *f.size_in(i)) for i in range(f.n_in())]
    outs = f.call(ins)
    return ca.Function(
        f.name() + "_dense",
        ins,
        [ca.densify(o) for o in outs],
        [f.name_in(i) for i in range(f.n_in())],
        [f.name_out(i) for i in range(f.n_out())],
    )
