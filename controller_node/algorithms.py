"""Algorithms 1, 2 and 3 of ../shared/spec/fsclf-mpc.md §4 as controller policies.

One small step API, used identically by the in-process loop and the
controller process: ``policy.on_grant(t, x) -> Decision``. A grant is a tick
in which the loop's measurement ``x = x(t)`` reached the controller; the
decision is either a time-stamped sequence "from tick ``t`` apply ``u``" or
"grant unused" (Algorithm 1 inside a block).

Blocks follow the schedule (§5): a block starts at the first grant at or
after ``t_block + M``. Algorithm 2 solves OCP-2_h with ``h = M - (t - t_block)``
inside a block and OCP-1 (= OCP-2_M) at block starts. Infeasible solves fall
back to the not yet applied tail of the last accepted plan (``infeasible =
"tail"``, the default) or to the soft-constrained problem (``"soft"``); when
no tail is left, the soft problem is solved in either case. The status of
every decision says which.

Guard (spec §4 says what to do when a problem is infeasible, not what to do with a bad
answer): every plan a policy sends goes through ``controller_node.guard`` first. A plan
that is not finite, or whose nominal prediction ends above both its promise (the
contraction bound, or ``V(x(t))`` for OCP-3) and ``GUARD_FACTOR`` (10) times the
fallback's, is not sent: the tail of the last accepted plan goes out instead
(``INFEASIBLE_TAIL``), or without a tail the loop's underrun rule over the plan's length
(hold or zero, ``SOLVER_FAILED``, kept as the plan), and ``Decision.guard`` says why.

Deadlines (real time): ``on_grant(t, x, deadline_ns=...)`` passes a
``time.perf_counter_ns()`` instant to every solve. A solve cut at it (status
``DEADLINE_CUT``) is answered with the tail of the last accepted plan, or with
nothing (grant unused) when none is left; no soft problem is tried (there is no
time left for it), and a grant whose solve was cut does not start a block: the
next grant starts it.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import numpy as np

from controller_node.guard import PlanGuard
from controller_node.ocp import Ocp, OcpSolution, loop_ocp
from dynamics.lyapunov import make_V
from dynamics.models import compile_model
from dynamics.numeric import NumericFunction
from schemas.messages import SolveStatus
from schemas.scenario import LoopSpec

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Decision:
    t: int
    u: np.ndarray | None  # (steps, m) to apply from tick t, None = grant unused
    status: SolveStatus
    solution: OcpSolution | None  # the solve behind it (None when unused)
    guard: str = ""  # why the guard sent the fallback instead of the solve's plan
    slack: float | None = None  # the slack of what was sent, where not the solution's

    @property
    def unused(self) -> bool:
        return self.u is None


class Policy:
    """Base: OCPs built once per horizon in the constructor, plan kept for tails."""

    def __init__(self, loop: LoopSpec, *, solver: str = "sqp", deadlines: bool = False) -> None:
        self.loop = loop
        self.deadlines = deadlines  # real time: OCPs built with their deadline solvers
        self.model = compile_model(loop.model)
        self.V = make_V(loop)
        self.solver = solver
        self.t_block: int | None = None
        self.v_ref = 0.0
        self.plan_t0 = 0
        self.plan: np.ndarray | None = None  # last accepted sequence (steps, m)
        self._softs: dict[int, Ocp] = {}
        self._block_before: tuple[int, int | None, float] | None = None  # (t, t_block, v_ref)
        self._Vn = NumericFunction(self.V)
        self.guard = PlanGuard(g=self.model.g, V=self.V, n=loop.n, m=loop.m, underrun=loop.underrun)

    def _ocp(self, H: int, *, contraction: bool, soft: bool = False, name: str) -> Ocp:
        return loop_ocp(
            self.loop,
            H,
            contraction=contraction,
            soft=soft,
            name=name,
            solver=self.solver,
            deadlines=self.deadlines,
            model=self.model,
            V=self.V,
        )

    def on_grant(
        self, t: int, x: np.ndarray, *, deadline_ns: int | None = None
    ) -> Decision:  # pragma: no cover - abstract
        raise NotImplementedError

    def prime(self, x0: np.ndarray, grants: int) -> None:
        """Build now what a solve builds on first need, so that a run's first solves do not
        build it inside their ticks: every soft problem and guard rollout of this policy,
        then the condensed solver's faces of a nominal run's states. That run makes the
        first ``grants`` decisions from ``x0`` (every tick granted, the model's prediction
        as the next state) on a twin of this policy which shares those caches and nothing
        else: its plan and blocks are its own, so this policy decides what it would have
        decided unprimed (a cache holds what is computed from the problem alone;
        tests/test_algorithms.py checks the replies bit for bit)."""
        problems = self.problems()
        for ocp in problems:
            if ocp.contraction:
                self._soft(ocp)
        self.guard.prime({ocp.H for ocp in problems})
        twin = copy.copy(self)
        g = NumericFunction(self.model.g)
        x = np.asarray(x0, dtype=float)
        for t in range(grants):
            try:
                twin.on_grant(t, x)
            except Exception as exc:  # noqa: BLE001 - a state the run may never reach
                log.warning("%s: priming stopped at t=%d: %s", self.loop.name, t, exc)
                return
            tail = twin._tail(t)
            u = tail[0] if tail is not None else np.zeros(self.loop.m)
            x = g.first(x, u, float(t))
            if not np.isfinite(x).all():
                return

    def problems(self) -> list[Ocp]:  # pragma: no cover - abstract
        """The OCPs this policy solves (without the soft twins)."""
        raise NotImplementedError

    def _warm(self, t: int, H: int) -> np.ndarray | None:
        """The not yet applied part of the last plan, padded with its last input to H steps."""
        if self.plan is None:
            return None
        k = t - self.plan_t0
        if k < 0 or k >= self.plan.shape[0]:
            return None
        tail = self.plan[k:]
        if tail.shape[0] < H:
            tail = np.vstack([tail, np.repeat(tail[-1:], H - tail.shape[0], axis=0)])
        return tail[:H]

    def _send(
        self, t: int, x: np.ndarray, sol: OcpSolution, status: SolveStatus, limit: float
    ) -> Decision:
        """The plan of ``sol`` as the new plan, if the guard lets it through; else the
        fallback (``controller_node.guard``): the tail, or the underrun rule's inputs."""
        v = self.guard.check(
            x=x,
            t=t,
            sol=sol,
            limit=limit,
            contractive=self.loop.algorithm != 3,
            tail=self._tail(t),
            last=None if self.plan is None else self.plan[-1],
        )
        if v.plan:
            self.plan, self.plan_t0 = sol.u, t
            return Decision(t=t, u=sol.u, status=status, solution=sol)
        slack = self.loop.c * self.v_ref - v.v_end if self.loop.algorithm != 3 else None
        if v.tail:
            return Decision(
                t=t,
                u=v.u,
                status=SolveStatus.INFEASIBLE_TAIL,
                solution=sol,
                guard=v.note,
                slack=slack,
            )
        self.plan, self.plan_t0 = v.u, t
        return Decision(
            t=t, u=v.u, status=SolveStatus.SOLVER_FAILED, solution=sol, guard=v.note, slack=slack
        )

    def _soft(self, ocp: Ocp) -> Ocp:
        """The soft-constrained twin of a contractive OCP, built on first need."""
        if ocp.H not in self._softs:
            self._softs[ocp.H] = self._ocp(
                ocp.H, contraction=True, soft=True, name=f"{ocp.problem}-soft"
            )
        return self._softs[ocp.H]

    def _tail(self, t: int) -> np.ndarray | None:
        """The not yet applied part of the last accepted plan, None when nothing is left."""
        k = t - self.plan_t0
        if self.plan is None or not 0 <= k < self.plan.shape[0]:
            return None
        return self.plan[k:]

    def _cut(self, t: int, sol: OcpSolution) -> Decision:
        """The solve of ``t`` was cut at its deadline: the tail, or nothing; no new block."""
        if self._block_before is not None and self._block_before[0] == t:
            _, self.t_block, self.v_ref = self._block_before
        return Decision(t=t, u=self._tail(t), status=SolveStatus.DEADLINE_CUT, solution=sol)

    def _contractive(self, t: int, x: np.ndarray, ocp: Ocp, warm, deadline_ns=None) -> Decision:
        bound = self.loop.c * self.v_ref
        sol = ocp.solve(x, bound=bound, t=t, warm=warm, deadline_ns=deadline_ns)
        if sol.ok:
            return self._send(t, x, sol, sol.status, bound)
        if sol.status == SolveStatus.DEADLINE_CUT:
            return self._cut(t, sol)
        tail = self._warm(t, 1) if self.loop.infeasible == "tail" else None
        if tail is not None:
            k = t - self.plan_t0
            u = self.plan[k:]
            return Decision(t=t, u=u, status=SolveStatus.INFEASIBLE_TAIL, solution=sol)
        soft = self._soft(ocp)
        if soft.path != "qcqp" and np.isfinite(sol.u).all():
            warm = sol.u  # the hard problem's best phase-1 point: nearest to the soft optimum
        ssol = soft.solve(x, bound=bound, t=t, warm=warm, deadline_ns=deadline_ns)
        if ssol.status == SolveStatus.DEADLINE_CUT:
            return self._cut(t, ssol)
        status = SolveStatus.OPTIMAL if ssol.ok else SolveStatus.INFEASIBLE_SOFT
        return self._send(t, x, ssol, status, bound)

    def _new_block(self, t: int, x: np.ndarray) -> bool:
        if self.t_block is None or t >= self.t_block + self.loop.M:
            self._block_before = (t, self.t_block, self.v_ref)
            self.t_block = t
            self.v_ref = float(self.V(x))
            return True
        return False


class Algorithm1(Policy):
    """Contractive multi-step MPC: OCP-1 at block starts, the whole M-sequence sent."""

    def __init__(self, loop: LoopSpec, *, solver: str = "sqp", deadlines: bool = False) -> None:
        super().__init__(loop, solver=solver, deadlines=deadlines)
        self.ocp1 = self._ocp(loop.M, contraction=True, name="OCP-1")

    def problems(self) -> list[Ocp]:
        return [self.ocp1]

    def on_grant(self, t: int, x: np.ndarray, *, deadline_ns: int | None = None) -> Decision:
        if not self._new_block(t, x):
            return Decision(t=t, u=None, status=SolveStatus.UNSPECIFIED, solution=None)
        return self._contractive(t, x, self.ocp1, None, deadline_ns)


class Algorithm2(Policy):
    """Contractive updated multi-step MPC: OCP-2_h on every grant inside a block."""

    def __init__(self, loop: LoopSpec, *, solver: str = "sqp", deadlines: bool = False) -> None:
        super().__init__(loop, solver=solver, deadlines=deadlines)
        M = loop.M
        self.ocps = {
            h: self._ocp(h, contraction=True, name="OCP-1" if h == M else f"OCP-2_{h}")
            for h in range(1, M + 1)
        }

    def problems(self) -> list[Ocp]:
        return list(self.ocps.values())

    def on_grant(self, t: int, x: np.ndarray, *, deadline_ns: int | None = None) -> Decision:
        new = self._new_block(t, x)
        h = self.loop.M - (t - self.t_block)
        warm = None if new else self._warm(t, h)
        return self._contractive(t, x, self.ocps[h], warm, deadline_ns)


class Algorithm3(Policy):
    """Classic MPC: OCP-3 with horizon N on every grant, the whole horizon sent."""

    def __init__(self, loop: LoopSpec, *, solver: str = "sqp", deadlines: bool = False) -> None:
        super().__init__(loop, solver=solver, deadlines=deadlines)
        self.ocp3 = self._ocp(loop.N, contraction=False, name="OCP-3")

    def problems(self) -> list[Ocp]:
        return [self.ocp3]

    def on_grant(self, t: int, x: np.ndarray, *, deadline_ns: int | None = None) -> Decision:
        sol = self.ocp3.solve(x, t=t, warm=self._warm(t, self.loop.N), deadline_ns=deadline_ns)
        if sol.ok:
            return self._send(t, x, sol, sol.status, self._Vn.scalar(x))
        if sol.status == SolveStatus.DEADLINE_CUT:
            return self._cut(t, sol)
        tail = self._tail(t)
        if tail is not None:
            return Decision(t=t, u=tail, status=SolveStatus.INFEASIBLE_TAIL, solution=sol)
        return Decision(
            t=t, u=np.zeros((1, self.loop.m)), status=SolveStatus.SOLVER_FAILED, solution=sol
        )


def make_policy(loop: LoopSpec, *, solver: str = "sqp", deadlines: bool = False) -> Policy:
    cls = {1: Algorithm1, 2: Algorithm2, 3: Algorithm3}[loop.algorithm]
    return cls(loop, solver=solver, deadlines=deadlines)
