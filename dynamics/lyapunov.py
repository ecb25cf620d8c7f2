"""The finite-step control Lyapunov function ``V`` of a loop (spec §2).

``V(x) = x' P x`` when the scenario gives ``P``, else the scenario's expression in
``x0..x{n-1}``; the plant reports ``V(x(t))`` and the controller's OCPs are built on it.
"""

from __future__ import annotations

import casadi as ca

from dynamics.expr_casadi import compile_scalar
from schemas.scenario import LoopSpec


def make_V(loop: LoopSpec) -> ca.Function:
    """``V(x)`` of a loop as a CasADi function: ``x' P x`` or the scenario's expression."""
    if loop.P is not None:
        x = ca.SX.sym("x", loop.n)
        return ca.Function("V", [x], [ca.bilin(ca.DM(loop.P), x, x)], ["x"], ["V"])
    return compile_scalar(loop.V, x_dim=loop.n, name="V")
