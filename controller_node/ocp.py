"""The optimal control problems OCP-1, OCP-2_h and OCP-3 of ../shared/spec/fsclf-mpc.md §3.

Legend: ``n`` states, ``m`` inputs, ``H`` the horizon of one problem (``M`` for
OCP-1, ``h`` for OCP-2_h, ``N`` for OCP-3), ``xi`` the measured state,
``bound = alpha(V_ref) = c V_ref`` the right-hand side of the contraction
constraint, ``t`` the tick of ``xi`` (time-varying nominal models see
``t + i`` at step ``i``).

Formulation: single shooting over the nominal model, one CasADi NLP per
horizon built once in the constructor and solved many times with parameters
``p = [xi, bound, t]`` and warm starts. Input boxes are variable bounds;
state boxes are constraints on the predicted ``x_1 .. x_H``.

The last input: ``u_{H-1}`` does not appear in the spec's cost, so its
minimiser is not unique. We add ``TERMINAL_WEIGHT * V(x_H)`` to the cost:
the minimiser becomes unique, ``u_{H-1} = argmin_u V(g(x_{H-1}, u))`` exactly
(the only cost term that depends on it), and the principle of optimality that
makes nominal Algorithms 1 and 2 coincide still holds (the tail of an OCP-1
solution solves OCP-2_h with the same terminal weight). ``tests/test_ocp.py``
pins this choice.

Solvers: ``sqpmethod`` with the ``qrqp`` QP solver (fast, warm-startable) is
the default, with ``convexify_strategy = "eigen-clip"``: "regularize" turned
the Newton steps on this problem into short gradient-like steps, so SQP hit
its iteration limit (cold starts from ``u = 0`` of the open-loop unstable
plant above all). With eigen-clip a feasible solve takes one or two SQP
iterations, cold or warm. When SQP does not succeed, the same problem is
re-solved with IPOPT, whose infeasibility detection is reliable; only then is
a solve declared infeasible. ``bench/solvers.py`` measures all of this.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from plant_node.numeric import NumericFunction
from schemas.errors import SolverError
from schemas.messages import SolveStatus

TERMINAL_WEIGHT = 1e-3
FEAS_TOL = 1e-7  # constraint violation accepted as feasible

_SQP_OPTS = {
    "qpsol": "qrqp",
    "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
    "convexify_strategy": "eigen-clip",
    "max_iter": 100,
    "tol_pr": 1e-8,
    "tol_du": 1e-8,
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "error_on_fail": False,
}
_STALLED = "Search_Direction_Becomes_Too_Small"
_IPOPT_STALLED = ("Search_Direction_Becomes_Too_Small", "Solved_To_Acceptable_Level")
_IPOPT_OPTS = {
    "print_time": False,
    "error_on_fail": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-10,
    "ipopt.max_iter": 500,
}


@dataclass(frozen=True, slots=True)
class _Point:
    u: np.ndarray
    cost: float
    slack: float
    feasible: bool


@dataclass(frozen=True)
class OcpSolution:
    """Result of one solve; shapes are fixed: ``u`` is (H, m), ``x`` is (H+1, n).

    ``x``, the predicted states, is computed on first use: the closed loop needs only
    ``u``, and evaluating the trajectory was a third of a solve's time.
    """

    u: np.ndarray
    cost: float  # the OCP's objective, without the soft problem's penalty term
    status: SolveStatus
    iterations: int
    solve_time_ns: int
    slack: float  # bound - V(x_H); >= 0 when the contraction holds (inf for OCP-3)
    problem: str
    solver: str
    trajectory: Callable[[np.ndarray], np.ndarray] = field(repr=False, compare=False)

    @functools.cached_property
    def x(self) -> np.ndarray:
        return self.trajectory(self.u)

    @property
    def ok(self) -> bool:
        return self.status == SolveStatus.OPTIMAL


class Ocp:
    """One horizon's problem, built once; ``solve`` many times.

    ``contraction``: OCP-1 / OCP-2_h (True) or OCP-3 (False). ``soft``: the
    contraction constraint gets a slack ``s >= 0`` with cost ``penalty * s``.
    ``solver``: "sqp" (default, IPOPT fallback) or "ipopt" (reference).
    """

    def __init__(
        self,
        *,
        g: ca.Function,
        V: ca.Function,
        n: int,
        m: int,
        H: int,
        contraction: bool,
        u_min=None,
        u_max=None,
        x_min=None,
        x_max=None,
        soft: bool = False,
        penalty: float = 1e4,
        solver: str = "sqp",
        name: str | None = None,
    ) -> None:
        if H < 1:
            raise SolverError(f"horizon must be >= 1, got {H}")
        if solver not in ("sqp", "ipopt"):
            raise SolverError(f"unknown solver {solver!r} (use 'sqp' or 'ipopt')")
        self.n, self.m, self.H = n, m, H
        self.contraction, self.soft = contraction, soft and contraction
        self._penalty = penalty
        self.problem = name or (f"OCP-2_{H}" if contraction else "OCP-3")
        self.solver_name = solver
        inf = math.inf
        u_min = np.full(m, -inf) if u_min is None else np.asarray(u_min, float)
        u_max = np.full(m, inf) if u_max is None else np.asarray(u_max, float)
        x_min = np.full(n, -inf) if x_min is None else np.asarray(x_min, float)
        x_max = np.full(n, inf) if x_max is None else np.asarray(x_max, float)
        self.state_bounds = bool(np.isfinite(x_min).any() or np.isfinite(x_max).any())

        sym = ca.SX if _is_sx(g) and _is_sx(V) else ca.MX
        U = sym.sym("u", m, H)
        p = sym.sym("p", n + 2)  # [xi, bound, t]
        xi, bound, t0 = p[:n], p[n], p[n + 1]
        xs = [xi]
        cost = 0
        for i in range(H):
            cost += V(xs[-1])
            xs.append(g(xs[-1], U[:, i], t0 + i))
        vH = V(xs[-1])
        cost += TERMINAL_WEIGHT * vH
        traj_cost = cost
        w = [ca.vec(U)]
        lbw = [np.tile(u_min, H)]
        ubw = [np.tile(u_max, H)]
        g_con, lbg, ubg = [], [], []
        if self.state_bounds:
            g_con.append(ca.vertcat(*xs[1:]))
            lbg.append(np.tile(x_min, H))
            ubg.append(np.tile(x_max, H))
        if self.contraction:
            if self.soft:
                s = sym.sym("s")
                w.append(s)
                lbw.append([0.0])
                ubw.append([inf])
                cost += penalty * s
                g_con.append(vH - bound - s)
            else:
                g_con.append(vH - bound)
            lbg.append([-inf])
            ubg.append([0.0])
        self._n_w = sum(np.size(b) for b in lbw)
        self._lbw, self._ubw = np.concatenate(lbw), np.concatenate(ubw)
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        nlp = {
            "x": ca.vertcat(*w),
            "p": p,
            "f": cost,
            "g": ca.vertcat(*g_con) if g_con else sym(0, 1),
        }
        tag = "".join(c if c.isalnum() else "_" for c in self.problem)
        # called through NumericFunction: CasADi's own argument conversion was ~140 us of
        # a ~190 us SQP solve of the paper's OCP
        self._ipopt = NumericFunction(ca.nlpsol(f"{tag}_ipopt", "ipopt", nlp, _IPOPT_OPTS))
        self._sqp = (
            NumericFunction(ca.nlpsol(f"{tag}_sqp", "sqpmethod", nlp, _SQP_OPTS))
            if solver == "sqp"
            else None
        )
        self._traj = NumericFunction(
            ca.Function(
                f"{tag}_traj",
                [ca.vec(U), p],
                [ca.horzcat(*xs).T, vH, traj_cost],
                ["u", "p"],
                ["x", "vH", "cost"],
            )
        )

    def solve(self, xi, *, bound: float = math.inf, t: int = 0, warm=None) -> OcpSolution:
        """Solve from state ``xi`` with contraction bound ``bound`` at tick ``t``.

        ``warm``: an initial guess for ``u`` (H, m) or None for a cold start (u = 0).
        """
        p = np.concatenate([np.asarray(xi, float).reshape(-1), [bound, float(t)]])
        t_start = time.perf_counter_ns()
        # x'x in Python floats: overflow gives inf without numpy's warning machinery (a
        # third of the cost), and the check runs on every solve
        if not math.isfinite(sum(v * v for v in p[: self.n].tolist())):
            # a diverged state (inf, nan, or |x| past ~1e154, where V overflows): no solver
            # can do anything with it, and CasADi would log a warning per function call
            return self._failed(p, t_start)
        w0 = self._initial(warm)
        used, iters, ev = "sqp", 0, None
        if self._sqp is not None:
            r = self._sqp(w0, p, self._lbw, self._ubw, self._lbg, self._ubg)
            st = _stats(self._sqp)
            iters = int(st.get("iter_count", 0))
            ev = self._evaluate(r, p, bound)
            # SQP may stall *at* the optimum short of tol_du ("search direction too small"):
            # such a point is accepted only if it passes the primal feasibility check.
            success = (bool(st["success"]) or st["return_status"] == _STALLED) and ev.feasible
        else:
            success = False
        if not success:
            used = "ipopt" if self._sqp is None else "sqp+ipopt"
            r = self._ipopt(w0, p, self._lbw, self._ubw, self._lbg, self._ubg)
            st = _stats(self._ipopt)
            iters += int(st.get("iter_count", 0))
            ev = self._evaluate(r, p, bound)
            # IPOPT too may stop at the optimum short of its tolerance: same rule as for SQP
            success = bool(st["success"]) or (st["return_status"] in _IPOPT_STALLED and ev.feasible)
        elapsed = time.perf_counter_ns() - t_start
        contracted = not self.contraction or ev.slack >= -self._tol(bound)
        if success and ev.feasible:
            ok = contracted or not self.soft
            status = SolveStatus.OPTIMAL if ok else SolveStatus.INFEASIBLE_SOFT
        elif self.soft and ev.feasible:
            status = SolveStatus.INFEASIBLE_SOFT
        else:
            status = SolveStatus.INFEASIBLE_TAIL if self.contraction else SolveStatus.SOLVER_FAILED
        return OcpSolution(
            u=ev.u,
            cost=ev.cost,
            status=status,
            iterations=iters,
            solve_time_ns=elapsed,
            slack=ev.slack,
            problem=self.problem,
            solver=used,
            trajectory=self._states(p),
        )

    def _failed(self, p: np.ndarray, t_start: int) -> OcpSolution:
        return OcpSolution(
            u=np.full((self.H, self.m), np.nan),
            cost=math.nan,
            status=SolveStatus.SOLVER_FAILED,
            iterations=0,
            solve_time_ns=time.perf_counter_ns() - t_start,
            slack=-math.inf if self.contraction else math.inf,
            problem=self.problem,
            solver="none",
            trajectory=self._states(p),
        )

    def _evaluate(self, r, p: np.ndarray, bound: float) -> _Point:
        """The solver's point, judged from the NLP's own outputs (no re-simulation).

        Inputs are clipped to their box (interior-point solvers may leave it by their
        bound relaxation, 1e-8); ``g`` holds the predicted states (when boxed) and
        ``V(x_H) - bound [- s]``. For the soft problem ``feasible`` ignores the contraction.
        """
        nu = self.m * self.H
        w = np.asarray(r["x"], float).reshape(-1)
        g = np.asarray(r["g"], float).reshape(-1)
        u = np.clip(w[:nu], self._lbw[:nu], self._ubw[:nu]).reshape(self.H, self.m)
        cost = float(r["f"][0])
        s = w[nu] if self.soft else 0.0
        cost -= self._penalty * s
        slack = -(g[-1] + s) if self.contraction else math.inf
        feasible = bool(np.isfinite(w).all() and np.isfinite(g).all())
        if feasible and self.contraction and not self.soft:
            feasible = slack >= -self._tol(bound)
        if feasible and self.state_bounds:
            xs = g[: self.n * self.H]
            lo, hi = self._lbg[: xs.size], self._ubg[: xs.size]
            tol = FEAS_TOL * np.maximum(1.0, np.abs(xs))
            feasible = bool(((xs >= lo - tol) & (xs <= hi + tol)).all())
        return _Point(u=u, cost=cost, slack=slack, feasible=feasible)

    def _states(self, p: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        n, H = self.n, self.H
        # the output is the (H+1, n) matrix of states, column-major
        return lambda u: self._traj.first(u.reshape(-1), p).reshape((H + 1, n), order="F")

    @staticmethod
    def _tol(bound: float) -> float:
        return FEAS_TOL * max(1.0, abs(bound) if math.isfinite(bound) else 1.0)

    def _initial(self, warm) -> np.ndarray:
        w0 = np.zeros(self._n_w)
        if warm is not None:
            uw = np.asarray(warm, float).reshape(-1)
            k = min(uw.size, self.m * self.H)
            w0[:k] = uw[:k]
        return np.clip(w0, self._lbw, self._ubw)


def _stats(fn: NumericFunction) -> dict:
    """The solver's statistics, or an unsuccessful stand-in when CasADi cannot give them.

    CasADi 3.8's sqpmethod raised "basic_string: construction from null is not valid"
    from ``stats()`` after some failed solves (a cubic plant, ``tests/theory``): the solve
    is then treated as unsuccessful, so the IPOPT fallback and its verdict decide.
    """
    try:
        return fn.stats()
    except RuntimeError as exc:
        return {"success": False, "return_status": f"stats unavailable: {exc}", "iter_count": 0}


def _is_sx(f: ca.Function) -> bool:
    return f.is_a("SXFunction")
