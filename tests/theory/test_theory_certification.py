"""Property 1 of issue 19: certification is exact where it says so (spec §2, §3 OCP-1).

Spec ../shared/spec/fsclf-mpc.md §2: ``V`` is an ``M``-step fs-CLF with rate ``c`` iff from
every state some ``M``-step input sequence reaches ``V(x_M) <= c V(x_0)``; for a linear
unconstrained plant and quadratic ``V`` the worst case of ``min_u V(x_M) / V(x_0)`` is the
largest generalised eigenvalue of ``(A^M)' (P - P C (C'PC)^+ C' P) A^M`` against ``P``
(the paper's certification proposition). For nonlinear or constrained plants it is
sampled evidence.

Oracles: the spec's formula evaluated literally with numpy (``theory_oracles.spec_ratio``)
and, per state, OCP-1's feasibility problem in closed form (least squares:
``min_u V(x_M) = |(I - Q Q') L' A^M x_0|^2``). Neither calls the code under test.
"""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given
from hypothesis import strategies as st
from theory_oracles import V, ctrb_blocks, gen_eig_max, min_terminal, rollout
from theory_runs import one_loop, theory_settings
from theory_sut import FEAS_TOL, SolveStatus, certify, level_set_samples, loop_ocp
from theory_systems import cubic_systems, linear_systems, unit_states

MARGIN = 1e-6  # relative distance to c below which "feasible" is decided by rounding


def worst_direction(A, B, P, M):
    """The state ``x*`` with ``min_u V(x_M) / V(x*) = ratio(M)``: the top generalised
    eigenvector of the spec's matrix, scaled to ``V(x*) = 1``."""
    C = ctrb_blocks(A, B, M)
    AM = np.linalg.matrix_power(A, M)
    S = AM.T @ (P - P @ C @ np.linalg.pinv(C.T @ P @ C, rcond=1e-10) @ C.T @ P) @ AM
    L = np.linalg.cholesky(P)
    Linv = np.linalg.inv(L)
    _, Vec = np.linalg.eigh(Linv @ (0.5 * (S + S.T)) @ Linv.T)
    return np.linalg.solve(L.T, Vec[:, -1])  # x = L^-T z, |z| = 1


@theory_settings(300)
@given(linear_systems())
def test_certify_reports_the_smallest_M_of_the_spec_formula(s):
    """Spec §2, certification proposition: ``ncs certify`` (``certify``) on a linear,
    unconstrained loop reports ``method = "exact"`` and the smallest ``M`` with ratio
    ``<= c``, and its ratio for every ``M`` it tried equals the spec's formula.

    Covers ``theory_systems.linear_systems`` (2-5 states, 1-2 inputs, stable and unstable,
    P from Riccati / Lyapunov equations), draws within 1e-6 of the decision boundary
    rejected. Tolerance on the ratios: 1e-8 relative to ``|L' A^M L^-T|^2``, the
    magnitude the ratio is computed from (both sides round at ~1e-15 of it, the
    pseudo-inverse loses a few digits more). The oracle itself is checked here too: the
    worst direction of the formula attains the least-squares minimum it predicts.
    """
    cert = certify(one_loop(s), max_M=10)
    assert cert.method == "exact"
    assert cert.smallest_M == s.M, s.describe()
    assert sorted(cert.ratios) == list(range(1, s.M + 1))
    for M, r in cert.ratios.items():
        AM = np.linalg.matrix_power(s.A, M)
        scale = gen_eig_max(AM.T @ s.P @ AM, s.P)  # the ratio without any input
        assert abs(r - s.ratios[M]) <= 1e-8 * max(1.0, scale), (M, r, s.ratios[M])
        x = worst_direction(s.A, s.B, s.P, M)
        _, vmin = min_terminal(s.A, s.B, s.P, M, x)
        assert abs(vmin / V(s.P, x) - s.ratios[M]) <= 1e-8 * max(1.0, scale)


@theory_settings(40)
@given(st.data())
def test_certified_M_is_feasible_everywhere_and_M_minus_1_is_not(data):
    """Spec §2 + §3 OCP-1: at the certified ``M`` OCP-1 (``bound = c V(x0)``) is solved as
    feasible from random states and from the worst direction, and its sequence really
    contracts (re-simulated in numpy); at ``M - 1`` it is infeasible from the worst
    direction (the formula's eigenvector), and from random states it is feasible exactly
    when the closed-form least-squares minimum says so.

    Covers ``linear_systems``; states on ``V = 1``. States whose least-squares minimum is
    within 1e-6 (relative) of ``c`` are skipped (rounding decides them). Tolerance of the
    contraction check: the solver's documented acceptance ``FEAS_TOL * max(1, bound)``
    plus 1e-12.
    """
    s = data.draw(linear_systems(n_range=(2, 5)))
    xs = data.draw(unit_states(s.P, 6))
    loop = one_loop(s)
    ocp = loop_ocp(loop, s.M, contraction=True, name="OCP-1")
    for x0 in [*xs, worst_direction(s.A, s.B, s.P, s.M)]:
        bound = s.c * V(s.P, x0)
        sol = ocp.solve(x0, bound=bound)
        assert sol.status == SolveStatus.OPTIMAL, (x0, sol.status, s.describe())
        xM = rollout(s.A, s.B, x0, sol.u)[-1]
        assert V(s.P, xM) <= bound + FEAS_TOL * max(1.0, bound) + 1e-12
    if s.M == 1:
        return
    H = s.M - 1
    short = loop_ocp(loop, H, contraction=True, name="OCP-1")
    x_bad = worst_direction(s.A, s.B, s.P, H)
    sol = short.solve(x_bad, bound=s.c * V(s.P, x_bad))
    assert sol.status == SolveStatus.INFEASIBLE_TAIL and sol.slack < 0, s.describe()
    decided = 0
    for x0 in xs:
        _, vmin = min_terminal(s.A, s.B, s.P, H, x0)
        v0 = V(s.P, x0)
        if abs(vmin - s.c * v0) <= MARGIN * s.c * v0:
            continue
        decided += 1
        sol = short.solve(x0, bound=s.c * v0)
        want = SolveStatus.OPTIMAL if vmin < s.c * v0 else SolveStatus.INFEASIBLE_TAIL
        assert sol.status == want, (x0, vmin, s.c * v0, sol.status, s.describe())
    assert decided >= 3  # the margin skipped at most a few states


@theory_settings(30)
@given(linear_systems(n_range=(2, 4)))
def test_sampled_certificate_of_a_boxed_plant_counts_its_samples_exactly(s):
    """Spec §2, sampled certification: with an input box (here ``|u| <= 1e6``, so the
    exact formula no longer applies and ``certify`` samples), the feasible fraction it
    reports for each ``M`` is exactly the fraction of its own samples from which the
    closed-form least-squares minimum contracts; the sampled smallest ``M`` is therefore
    never larger than the exact one (sampling can only miss bad states).

    Covers ``linear_systems`` with 2-4 states; the draws where a sample sits within 1e-6
    of the boundary, or needs an input beyond the box, are rejected. The samples are the
    code's (``level_set_samples``, seed 0) and are checked to lie on ``V = 1``.
    """
    loop = one_loop(s, extra="u_min = " + str([-1e6] * s.m) + "\nu_max = " + str([1e6] * s.m))
    samples = 16
    cert = certify(loop, max_M=10, samples=samples, seed=0)
    assert cert.method == "sampled"
    xs = level_set_samples(loop, samples, np.random.default_rng(0))
    np.testing.assert_allclose([V(s.P, x) for x in xs], 1.0, rtol=1e-12)
    for M, frac in cert.feasible_fraction.items():
        ok = 0
        for x in xs:
            u, vmin = min_terminal(s.A, s.B, s.P, M, x)
            assume(abs(vmin - s.c) > MARGIN * s.c)
            assume(np.abs(u).max() < 1e5)
            ok += vmin < s.c
        assert frac == ok / samples, (M, frac, ok, s.describe())
    assert cert.smallest_M is not None and cert.smallest_M <= s.M


@theory_settings(15)
@given(cubic_systems())
def test_sampled_certificate_of_a_cubic_plant_is_backed_by_real_sequences(s):
    """Spec §2, sampled certification of a nonlinear plant (evidence, not proof): for the
    ``M`` that ``certify`` reports, OCP-1 from each of its samples returns a sequence that
    contracts when the cubic dynamics are re-simulated in numpy; for every smaller ``M``
    it tried, the reported fraction is below one. (A claim of infeasibility cannot be
    checked independently here: the problem is not convex.)

    Covers ``theory_systems.cubic_systems`` (2-3 states, one input, cubic terms of
    coefficient <= 0.3, ``P`` from the linearisation's Riccati equation).
    """
    loop = one_loop(s)
    samples = 12
    cert = certify(loop, max_M=6, samples=samples, seed=0)
    assert cert.method == "sampled"
    assume(cert.smallest_M is not None)
    for M, frac in cert.feasible_fraction.items():
        assert (frac == 1.0) == (M == cert.smallest_M)
    M = cert.smallest_M
    ocp = loop_ocp(loop, M, contraction=True, name="OCP-1")
    for x0 in level_set_samples(loop, samples, np.random.default_rng(0)):
        bound = s.c * V(s.P, x0)
        sol = ocp.solve(x0, bound=bound)
        assert sol.ok
        xs = [x0]
        for u in sol.u:
            xs.append(s.g(xs[-1], u))
        assert V(s.P, xs[-1]) <= bound + FEAS_TOL * max(1.0, bound) + 1e-12
