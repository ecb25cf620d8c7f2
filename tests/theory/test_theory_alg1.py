"""Property 2 of issue 19: Algorithm 1 keeps the paper's promises (spec §3 OCP-1, §4).

Spec ../shared/spec/fsclf-mpc.md §4, Algorithm 1 (contractive multi-step MPC) and the
paper's proposition on OCP-1: if ``V`` is an ``M``-step fs-CLF with rate ``c``, OCP-1 is
feasible at every block start, so the nominal closed loop satisfies
``V(x((k+1)M)) <= c V(x(kM))`` and converges; and (the proof's argument) the cost
``sum_{i<M} V`` of each applied block is at most that of any other admissible sequence,
for example the certifying one (minimal ``V(x_M)``).

Oracles: numpy re-simulation of the plant, the certifying sequence in closed form (least
squares), and OCP-1 solved through its KKT conditions (``theory_oracles.ocp_contractive``,
with the terminal weight the implementation documents for the non-unique last input,
spec §3 note).

Finding (xfail below): the contraction is enforced only down to an absolute scale. The
solver's tolerances are absolute (``tol_du = 1e-8`` on the gradient, ``FEAS_TOL * max(1,
bound)`` on the constraint), so from small states SQP stops at its cold start ``u = 0``
and the point is accepted as ``OPTIMAL``: an unstable plant then drifts until the
gradient exceeds 1e-8. The closed loop is practically, not asymptotically, stable.

Runtime (2 shared cores): about 30 s for the file.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from theory_oracles import V, min_terminal, ocp_contractive, rollout, stage_cost
from theory_runs import run, theory_settings
from theory_sut import FEAS_TOL, TERMINAL_WEIGHT, ReplyKind, SolveStatus, loads
from theory_systems import (
    System,
    cubic_systems,
    linear_systems,
    loop_toml,
    model_toml,
    scenario_toml,
    unit_states,
)

V_FLOOR = 1e-6  # cubic plants: blocks are checked until V reaches it
MAX_TICKS = 600


def blocks_until(c: float, v_end: float) -> int:
    """Blocks after which ``c^k <= v_end`` (the contraction's own prediction)."""
    return math.ceil(math.log(v_end) / math.log(c)) + 1


def alg1_run(s: System, x0, M: int, blocks: int):
    text = scenario_toml(
        [model_toml("g", s)],
        [loop_toml("a1", "g", s, x0=x0, algorithm=1, M=M)],
        ticks=M * blocks,
    )
    return run(text)["a1"]


def check_block_structure(r, M: int, T: int) -> None:
    """Algorithm 1 solves OCP-1 exactly at t = kM and leaves every other grant unused."""
    assert [p.t for p in r.replies] == list(range(T))  # schedule "all": a reply per tick
    for p in r.replies:
        if p.t % M == 0:
            assert p.kind == ReplyKind.SEQUENCE and p.sequence.steps == M, p
            assert p.stats.problem == "OCP-1" and p.stats.horizon == M
        else:
            assert p.kind == ReplyKind.UNUSED_GRANT, p


@theory_settings(60)
@given(st.data())
def test_alg1_contracts_every_block_converges_and_beats_the_certifying_sequence(data):
    """Spec §4 Algorithm 1, paper's proposition on OCP-1, on ``linear_systems`` with the
    certified (smallest) ``M``, from ``x0`` drawn on ``V = 1e6``, for as many blocks as
    ``c^k`` needs to reach 1e-12 (at most 600 ticks):

    * OCP-1 is solved exactly at ``t = kM``, reported ``OPTIMAL``, and its whole sequence
      is what the plant applies (``x(t+1) = A x + B u`` re-checked in numpy);
    * at every block end ``V(x((k+1)M)) <= c V(x(kM)) + FEAS_TOL max(1, c V(x(kM)))``,
      the solver's documented acceptance;
    * while the bound ``c V(x(kM)) >= 1``, where that acceptance is relative (why ``x0``
      is large: the plant is linear and everything is homogeneous, but the tolerances are
      not, see the xfail below): the contraction holds to ``FEAS_TOL`` (1e-7) relative,
      the block's inputs equal the KKT oracle of OCP-1 to 1e-6 of ``|u| + |x|``
      (conditioning costs digits; most errors measured are ~1e-12), and the block's cost
      ``sum_{i<M} V`` is at most that of the certifying sequence plus ``w c V(x(kM))``
      (the documented terminal weight ``w`` makes the implementation minimise
      ``sum V + w V(x_M)``; that objective is compared directly, to 1e-9 relative);
    * the loop converges to the ball the acceptance allows:
      ``V(x(KM)) <= 2 c^K V(x0) + FEAS_TOL / (1 - c)``.
    """
    s = data.draw(linear_systems())
    x0 = data.draw(unit_states(s.P, 1))[0] * 1e3
    M, w, v0 = s.M, TERMINAL_WEIGHT, V(s.P, x0)
    blocks = min(blocks_until(s.c, 1e-12 / v0), MAX_TICKS // M)
    event(f"n, m, M = {s.n}, {s.m}, {M}")
    r = alg1_run(s, x0, M, blocks)
    T = M * blocks
    check_block_structure(r, M, T)
    seqs = r.sequences()
    for t in range(T - 1):
        np.testing.assert_allclose(
            r.x[t + 1], s.A @ r.x[t] + s.B @ r.u[t], rtol=1e-12, atol=1e-15 * np.abs(r.x[t]).max()
        )
    v = np.array([V(s.P, x) for x in r.x])
    relative_checked = 0
    for k in range(blocks - 1):
        t0 = k * M
        vk, vnext = v[t0], v[t0 + M]
        seq = seqs[t0]
        assert seq.stats.status == SolveStatus.OPTIMAL, (k, seq.stats)
        np.testing.assert_array_equal(np.array(seq.sequence.u).reshape(M, s.m), r.u[t0 : t0 + M])
        assert vnext <= s.c * vk + FEAS_TOL * max(1.0, s.c * vk) + 1e-12 * vk, (k, vk, vnext)
        if s.c * vk < 1.0:
            continue
        relative_checked += 1
        assert vnext <= s.c * vk * (1 + FEAS_TOL), (k, vnext / vk, s.c, s.describe())
        u_kkt, _ = ocp_contractive(s.A, s.B, s.P, M, r.x[t0], s.c * vk, w)
        scale = np.abs(u_kkt).max() + np.sqrt(vk)  # inputs are O(|x|): |u| may vanish
        np.testing.assert_allclose(r.u[t0 : t0 + M], u_kkt, rtol=0, atol=1e-6 * scale)
        u_cert, vM_cert = min_terminal(s.A, s.B, s.P, M, r.x[t0])
        xs_cert = rollout(s.A, s.B, r.x[t0], u_cert)
        j_cert, j_alg = stage_cost(s.P, xs_cert), float(v[t0 : t0 + M].sum())
        assert j_alg + w * vnext <= (j_cert + w * vM_cert) * (1 + 1e-9), (k, j_alg, j_cert)
        assert j_alg <= j_cert + w * s.c * vk + 1e-9 * j_cert
    assert relative_checked >= 1
    assert v[-M] <= 2 * s.c ** (blocks - 1) * v0 + FEAS_TOL / (1 - s.c)


@theory_settings(12)
@given(st.data())
def test_alg1_on_a_cubic_plant_contracts_every_block(data):
    """Spec §4 Algorithm 1 on a nonlinear plant, ``theory_systems.cubic_systems``, with
    the ``M`` of the linearisation's exact certificate (the cubic terms change it by at
    most one in these draws; ``M + 1`` is used so that it holds on ``V <= 1``): every
    block solve is ``OPTIMAL`` and the plant (re-simulated in numpy with the cubic terms)
    contracts, ``V(x((k+1)M)) <= c V(x(kM))`` to 1e-9 relative while ``V >= 1e-6``.

    Assumption the spec does not state: the fs-CLF property of a nonlinear plant is
    sampled on ``V = 1``; it is not scale invariant, so it says nothing by itself about
    the smaller level sets the loop passes through. Here it is carried by the
    linearisation's exact certificate (with one step to spare).
    """
    s = data.draw(cubic_systems())
    x0 = data.draw(unit_states(s.P, 1))[0] * 0.7  # V(x0) = 0.49, inside the sampled level
    M = s.M + 1
    blocks = min(blocks_until(s.c, V_FLOOR), MAX_TICKS // M)
    r = alg1_run(s, x0, M, blocks)
    check_block_structure(r, M, M * blocks)
    for t in range(M * blocks - 1):
        np.testing.assert_allclose(r.x[t + 1], s.g(r.x[t], r.u[t]), rtol=1e-12, atol=1e-15)
    v = np.array([V(s.P, x) for x in r.x])
    seqs = r.sequences()
    for k in range(blocks - 1):
        t0 = k * M
        if v[t0] < V_FLOOR:
            break
        assert seqs[t0].stats.status == SolveStatus.OPTIMAL, (k, seqs[t0].stats, s.describe())
        assert v[t0 + M] <= s.c * v[t0] * (1 + 1e-9), (k, v[t0 + M] / v[t0], s.describe())


# --------------------------------------------------------------------------- finding

SMALL_STATES = {
    "scalar": """
[models.scalar]
kind = "linear"
A = [[1.5]]
B = [[1.0]]
[[loops]]
name = "a"
model = "scalar"
x0 = [1e-6]
P = [[1.0]]
c = 0.5
algorithm = 1
M = 1
""",
    "reference": """
[[loops]]
name = "a"
model = "reference"
x0 = [-1e-6, 1e-6, 1e-6]
P = [[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]]
c = 0.9
algorithm = 1
M = 3
""",
    "drawn": """
[models.drawn]
kind = "linear"
A = [[0.0, 0.6200190939194012, 0.7631004232854169],
     [0.7631004232854169, 0.14308132936601567, 0.7631004232854169],
     [0.7631004232854169, 0.0, 0.7631004232854169]]
B = [[0.7071067811865475], [0.7071067811865475], [0.0]]
[[loops]]
name = "a"
model = "drawn"
x0 = [-0.9350300473415671, 0.7622447569738302, 1.505089312541567]
P = [[0.3682739135935601, 0.09426966455932151, 0.4138352113630355],
     [0.09426966455932151, 0.1203233017016624, 0.17618891161583],
     [0.4138352113630355, 0.17618891161583, 0.6634948100592387]]
c = 0.07078677603441709
algorithm = 1
M = 3
""",
}


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="finding: OCP-1's tolerances are absolute (SQP tol_du 1e-8, FEAS_TOL * max(1, "
    "bound)): from small states a non-contracting plan is accepted as OPTIMAL, e.g. "
    "x+ = 1.5 x + u, P = 1, c = 0.5, M = 1, x0 = 1e-6 gives u = 0, x(1) = 1.5e-6",
)
@pytest.mark.parametrize("case", sorted(SMALL_STATES))
def test_alg1_contracts_from_small_states_too(case):
    """Spec §2-§4: a linear plant, quadratic ``V`` and OCP-1 are homogeneous, so the
    contraction ``V(x((k+1)M)) <= c V(x(kM))`` cannot depend on the size of ``x0``.

    Counterexample "scalar" (minimal): ``x+ = 1.5 x + u``, ``P = [[1]]``, ``c = 0.5``,
    ``M = 1`` (ratio 0: certified), ``x0 = 1e-6``. Expected ``V(x(1)) <= 5e-13`` (the
    exact OCP-1 solution is ``u = -1.5e-6``, ``x(1) = 0``); measured ``x(1) = 1.5e-6``,
    ``V = 2.25e-12``, status ``OPTIMAL`` after 0 SQP iterations with ``u = 0``: the
    gradient at the cold start, ``2 w 1.5 x0 = 3e-9``, is below ``tol_du = 1e-8``, and
    the violation 1.75e-12 is below ``FEAS_TOL = 1e-7``. The state grows by 1.5 per tick
    until ``|x| ~ 3.3e-6``, one step brings it to ~1e-13, and it drifts again.

    Counterexample "reference": spec §6's plant and ``P`` with ``M = 3``, ``c = 0.9``
    from ``1e-6 * (-1, 1, 1)``: expected ``V(x(3)) <= 2.7e-12``, measured 7.5e-12 with
    status ``OPTIMAL`` (one SQP iteration). From ``(-1, 1, 1)`` the same loop contracts
    block by block.

    Counterexample "drawn" (found by hypothesis in the property above, when it still
    started from ``V = 1``; not a small state): at ``t = 6``, ``V = 4.79e-4``, the
    accepted plan ends at ``V(x(9)) = 3.3944e-5`` against the bound ``3.3936e-5`` (ratio
    0.070803 against ``c = 0.070787``, 2.3e-4 relative); the reply's own slack says
    ``-7.95e-9``, below SQP's ``tol_pr = 1e-8`` and ``FEAS_TOL``, status ``OPTIMAL``.
    """
    text = '[run]\nticks = 12\n[channel]\nschedule = "all"\n' + SMALL_STATES[case]
    r = run(text)["a"]
    lp = loads(text).loops[0]
    P, c, M = np.array(lp.P), lp.c, lp.M
    assert all(p.stats.status == SolveStatus.OPTIMAL for p in r.replies if p.stats)
    v = [V(P, xi) for xi in r.x[::M]]
    for k in range(len(v) - 1):
        assert v[k + 1] <= c * v[k] * (1 + 1e-9), (case, k, v[k], v[k + 1])


# --------------------------------------------------------------------------- regression

STATS_CRASH = """
[models.g]
kind = "expr"
m = 1
f = ["-1.09375*x0 + 0.042067307692307696*x1 + -0.1665593629750273*u0 + -0.25*x0^3",
     "0.0*x0 + -1.09375*x1 + -0.26441298872285585*u0 + 0.0*x0^3"]
[[loops]]
name = "a"
model = "g"
x0 = [0.34880396169463845, 0.3974889216822709]
P = [[78921602.94461975, -58192614.174047746], [-58192614.174047746, 44458812.65836308]]
c = 0.5
algorithm = 1
M = 3
"""


def test_ocp1_survives_a_solver_that_cannot_report_its_stats():
    """Spec §4: the controller must never crash on a solve. Found by
    ``test_alg1_on_a_cubic_plant_contracts_every_block``: from this state of a cubic plant
    (its first block), CasADi's sqpmethod raised ``RuntimeError: basic_string:
    construction from null is not valid`` from ``stats()`` after a failed solve, and the
    exception escaped ``Ocp.solve`` (a controller process would have died). Now the SQP
    attempt counts as unsuccessful and the IPOPT fallback decides.

    What it decides here is fragile (a second finding, see the module docstring): with
    the bound ``c V(x0)`` computed by numpy (244999.9999999993) IPOPT finds a plan on the
    constraint; with CasADi's ``V`` (244999.99999999953, 1e-15 relative away) it declares
    the problem infeasible with slack -3.4e5. The loop then applies the soft plan. So
    this test asserts what must hold either way: a decision, and a report that matches
    the plan (its slack equals ``bound - V(x_M)`` re-simulated in numpy).
    """
    r = run('[run]\nticks = 3\n[channel]\nschedule = "all"\n' + STATS_CRASH)["a"]
    (p,) = [p for p in r.replies if p.stats]
    lp = loads(STATS_CRASH).loops[0]
    P = np.array(lp.P)
    x = r.x[0]
    for u in p.sequence.u:
        x = np.array(
            [
                -1.09375 * x[0]
                + 0.042067307692307696 * x[1]
                - 0.1665593629750273 * u
                - 0.25 * x[0] ** 3,
                -1.09375 * x[1] - 0.26441298872285585 * u,
            ]
        )
    bound = lp.c * V(P, r.x[0])
    assert p.stats.slack == pytest.approx(bound - V(P, x), rel=1e-6, abs=FEAS_TOL * bound)
    if p.stats.status == SolveStatus.OPTIMAL:
        assert V(P, x) <= bound * (1 + FEAS_TOL)
    else:
        assert p.stats.status == SolveStatus.INFEASIBLE_SOFT and p.stats.slack < 0
