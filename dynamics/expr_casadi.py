"""Compile expressions of the scenario language (``schemas.expr``) to CasADi.

The parser and the tree walk live in :mod:`schemas.expr`, which imports no CasADi; this module
only supplies the CasADi :class:`~schemas.expr.Backend` (``^`` is ``casadi.power``, ``abs`` is
``casadi.fabs``, literals are ``casadi.DM`` so that ``1/0`` is ``inf`` as in the compiled
function, not a Python ``ZeroDivisionError``) and builds named ``casadi.Function`` objects:

* :func:`compile_vector` -- one expression per component, over ``x0..x{n-1}``,
  ``u0..u{m-1}`` and ``t``: ``name(x[n], u[m], t) -> x_next[len(texts)]``;
* :func:`compile_scalar` -- a Lyapunov function over ``x0..x{n-1}``: ``name(x[n]) -> V``.

Legend: ``x`` state, ``u`` input, ``t`` time in seconds, ``n = x_dim``, ``m = u_dim``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TypeAlias

import casadi as ca

from schemas.errors import ExprError
from schemas.expr import Backend, Expr, evaluate_with, parse

__all__ = ["CASADI", "to_casadi", "compile_vector", "compile_scalar"]

Symbolic: TypeAlias = ca.SX | ca.MX | ca.DM | float

CASADI: Backend[Symbolic] = Backend(
    constant=ca.DM,
    power=ca.power,
    functions={
        "sin": ca.sin,
        "cos": ca.cos,
        "exp": ca.exp,
        "tanh": ca.tanh,
        "sqrt": ca.sqrt,
        "abs": ca.fabs,
    },
)
"""CasADi's operations; works for ``SX``, ``MX``, ``DM`` and float values."""


def to_casadi(expr: Expr, env: Mapping[str, Symbolic]) -> Symbolic:
    """``expr`` as a CasADi expression, each variable replaced by its value in ``env``.

    The result is ``SX`` or ``MX`` when ``env`` is (``DM`` when ``expr`` is constant).
    Raises ``KeyError`` naming the variables of ``expr`` missing from ``env``.
    """
    return evaluate_with(expr, env, CASADI)


def _names(prefix: str, dim: int) -> list[str]:
    return [f"{prefix}{i}" for i in range(dim)]


def _check_dims(name: str, x_dim: int, u_dim: int) -> None:
    if not name.isidentifier():
        raise ValueError(f"a casadi.Function name must be an identifier, got {name!r}")
    if x_dim < 1 or u_dim < 0:
        raise ValueError(f"need x_dim >= 1 and u_dim >= 0, got x_dim={x_dim}, u_dim={u_dim}")


def compile_vector(
    texts: Sequence[str],
    *,
    x_dim: int,
    u_dim: int,
    name: str,
    with_t: bool = True,
    output: str = "x_next",
) -> ca.Function:
    """``casadi.Function(name, [x, u, t], [f], ["x", "u", "t"], [output])``, one text a row.

    Each text may use ``x0..x{x_dim-1}``, ``u0..u{u_dim-1}`` and, if ``with_t``, ``t`` (without
    it the function has no ``t`` input). Every text is parsed before anything is raised: the
    :class:`ExprError` lists each failing entry as ``name[i]: <message>``; the caller adds the
    file and key.
    """
    _check_dims(name, x_dim, u_dim)
    if isinstance(texts, str):
        raise ExprError(f"{name}: expected a list of expressions, got a single string")
    if len(texts) == 0:
        raise ExprError(f"{name}: expected a list of expressions, got an empty one")
    x = ca.SX.sym("x", x_dim)
    u = ca.SX.sym("u", u_dim)
    t = ca.SX.sym("t")
    env: dict[str, Symbolic] = {f"x{i}": x[i] for i in range(x_dim)}
    env.update({f"u{j}": u[j] for j in range(u_dim)})
    if with_t:
        env["t"] = t
    exprs: list[Expr] = []
    problems: list[str] = []
    for i, text in enumerate(texts):
        try:
            exprs.append(parse(text, env.keys()))
        except ExprError as err:
            problems.extend(f"{name}[{i}]: {p}" for p in err.problems)
    if problems:
        raise ExprError(problems)
    f = ca.vertcat(*(ca.SX(to_casadi(e, env)) for e in exprs))
    if with_t:
        return ca.Function(name, [x, u, t], [f], ["x", "u", "t"], [output])
    return ca.Function(name, [x, u], [f], ["x", "u"], [output])


def compile_scalar(text: str, *, x_dim: int, name: str) -> ca.Function:
    """``casadi.Function(name, [x], [V], ["x"], ["V"])`` for a scalar function of ``x0..``.

    Parse errors are raised as they are (:class:`ExprError`); the caller adds file and key.
    """
    _check_dims(name, x_dim, 0)
    x = ca.SX.sym("x", x_dim)
    env: dict[str, Symbolic] = {f"x{i}": x[i] for i in range(x_dim)}
    v = ca.SX(to_casadi(parse(text, env.keys()), env))
    return ca.Function(name, [x], [v], ["x"], ["V"])
