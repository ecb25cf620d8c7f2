"""The guard before a plan is sent: never a plan that makes things worse than the fallback
would (../shared/spec/fsclf-mpc.md §4 leaves the fallback's rule open; README, "Choices the
spec leaves open").

Legend: ``x`` the measured state at tick ``t``, ``u`` the plan, ``L`` its length, ``V`` the
fs-CLF, ``g`` the nominal model. The *fallback* is what the plant applies without the plan:
the not yet applied tail of the last accepted plan, continued by the loop's underrun rule
(``hold`` its last input, or ``zero``); without a tail, the underrun rule alone (hold the
last plan's last input, or zero). Both are predicted on the nominal model over the plan's
``L`` steps from ``(x, t)``.

Rule: the plan is sent if ``u`` and its prediction are finite and its predicted
``V(x_L) <= max(limit, GUARD_FACTOR * V_fallback(x_L))``, where ``limit`` is the problem's
own promise: the contraction bound ``c V_ref`` for OCP-1/2_h, ``V(x)`` for OCP-3 (a plan that
does not increase ``V`` is never refused). Otherwise the fallback is sent. An ``OPTIMAL``
plan of OCP-1/2_h meets its bound by construction (the solver's own prediction, its slack),
so only its finiteness is checked, and most plans cost no prediction at all.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from controller_node.solution import OcpSolution, tolerance
from dynamics.numeric import NumericFunction

GUARD_FACTOR = 10.0


@dataclass(frozen=True, slots=True)
class Verdict:
    """What to send: the plan (``note`` empty) or the fallback (``note`` says why)."""

    u: np.ndarray  # (L', m): the plan, or the fallback (the tail may be shorter than L)
    plan: bool  # the plan passed
    tail: bool  # the fallback sent is the tail of the last plan
    note: str
    v_end: float  # predicted V(x_L) of what is sent (nan: not computed, the plan passed)


class PlanGuard:
    """The guard of one loop: nominal rollouts per plan length, built on first need."""

    def __init__(self, *, g: ca.Function, V: ca.Function, n: int, m: int, underrun: str) -> None:
        self._g, self._V, self.n, self.m = g, V, n, m
        self.underrun = underrun
        self._rollouts: dict[int, NumericFunction] = {}

    def end_value(self, x: np.ndarray, u: np.ndarray, t: int) -> float:
        """``V(x_L)`` of the nominal rollout of ``u`` (L, m) from ``(x, t)``; inf when the
        inputs or any predicted state are not finite."""
        u = np.asarray(u, float).reshape(-1, self.m)
        if not np.isfinite(u).all():
            return math.inf
        out = self._rollout(u.shape[0])(x, u.reshape(-1), float(t))
        v = float(out["v_end"][0])
        return v if np.isfinite(out["x"]).all() and math.isfinite(v) else math.inf

    def prime(self, lengths: Iterable[int]) -> None:
        """Build now the rollouts of plans of these lengths (each is a CasADi function,
        otherwise built by the first check that needs it)."""
        for L in lengths:
            self._rollout(L)

    def fallback(self, tail: np.ndarray | None, last: np.ndarray | None, L: int) -> np.ndarray:
        """The fallback's ``L`` inputs: the tail (if any) continued by the underrun rule."""
        head = np.zeros((0, self.m)) if tail is None else np.asarray(tail, float)[:L]
        if self.underrun == "hold":
            src = head[-1] if len(head) else last
            pad = np.zeros(self.m) if src is None else np.asarray(src, float).reshape(-1)
        else:
            pad = np.zeros(self.m)
        return np.vstack([head, np.repeat(pad[None, :], L - len(head), axis=0)])

    def check(
        self,
        *,
        x: np.ndarray,
        t: int,
        sol: OcpSolution,
        limit: float,
        contractive: bool,
        tail: np.ndarray | None,
        last: np.ndarray | None,
    ) -> Verdict:
        """The guard's decision on the plan ``sol.u`` (module docstring)."""
        u = sol.u
        finite = bool(np.isfinite(u).all())
        if finite and sol.ok and contractive:
            return Verdict(u=u, plan=True, tail=False, note="", v_end=math.nan)
        allowed = limit + tolerance(limit)
        v_plan = sol.v_end if finite and math.isfinite(sol.v_end) else math.nan
        if finite and not math.isfinite(v_plan):
            v_plan = self.end_value(x, u, t)
        if finite and v_plan <= allowed:
            return Verdict(u=u, plan=True, tail=False, note="", v_end=v_plan)
        L = u.shape[0]
        fb = self.fallback(tail, last, L)
        v_fb = self.end_value(x, fb, t)
        if finite and v_plan <= GUARD_FACTOR * v_fb:  # v_fb inf: any finite plan is better
            return Verdict(u=u, plan=True, tail=False, note="", v_end=v_plan)
        what = "tail" if tail is not None else f"{self.underrun} input"
        if not finite:
            why = "its inputs are not finite"
        elif not math.isfinite(v_plan):
            why = f"its predicted V(x_{L}) is not finite"
        else:
            why = (
                f"its predicted V(x_{L}) is {v_plan:.3g} > {GUARD_FACTOR:g} x the {what}'s "
                f"{v_fb:.3g} and > its limit {limit:.3g}"
            )
        note = f"plan of {sol.problem} ({sol.status.name.lower()}) not sent: {why}; sent the {what}"
        sent = np.asarray(tail, float) if tail is not None else fb
        return Verdict(u=sent, plan=False, tail=tail is not None, note=note, v_end=v_fb)

    def _rollout(self, L: int) -> NumericFunction:
        fn = self._rollouts.get(L)
        if fn is None:
            sym = ca.SX if self._g.is_a("SXFunction") else ca.MX
            x0, U, t = sym.sym("x", self.n), sym.sym("u", self.m, L), sym.sym("t")
            xs = [x0]
            for i in range(L):
                xs.append(self._g(xs[-1], U[:, i], t + i))
            fn = self._rollouts[L] = NumericFunction(
                ca.Function(
                    f"guard_rollout_{L}",
                    [x0, ca.vec(U), t],
                    [ca.vertcat(*xs[1:]), self._V(xs[-1])],
                    ["x0", "u", "t"],
                    ["x", "v_end"],
                )
            )
        return fn
