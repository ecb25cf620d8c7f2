"""The condensed linear-quadratic path (controller_node/qcqp.py) against independent oracles.

Oracles: IPOPT at tol 1e-14 without bound relaxation on a single-shooting NLP written
out here (not the project's ``Ocp``), its phase-1 twin ``min V(x_H)`` for the
feasibility verdict, and the project's general NLP path (``method="nlp"``: SQP with the
phase-1 SQP). Random states, bounds, horizons, boxes and, for generality, random
models with several inputs.
"""

from __future__ import annotations

import functools
import logging
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from controller_node.algorithms import loop_ocp
from controller_node.ocp import FEAS_TOL, TERMINAL_WEIGHT, Ocp
from controller_node.qcqp import CondensedOcp, linear_quadratic, secular
from schemas import scenario as sc
from schemas.messages import SolveStatus

A_REF = np.array(sc.REFERENCE_A)
B_REF = np.array(sc.REFERENCE_B)
P_REF = np.array([[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]])
DU_TOL = 1e-6  # the "same minimiser"
# The general path's SQP stops at absolute tolerances (tol_pr = tol_du = 1e-8): from
# V(xi) = 1e-6 its soft minimiser was 1e-5 away from the oracle's (cost 2.0918e-5 against
# the optimum 2.0872e-5). It is compared from V(xi) >= 0.01 on; the oracle scales.
NLP_ACCURATE = 1e-2
_ORACLE_OPTS = {
    "print_time": False,
    "error_on_fail": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-14,
    "ipopt.acceptable_tol": 1e-10,
    "ipopt.bound_relax_factor": 0.0,
    "ipopt.max_iter": 3000,
}
ORACLE_DONE = (
    "Solve_Succeeded",
    "Solved_To_Acceptable_Level",
    "Search_Direction_Becomes_Too_Small",
)
QUICK = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MANY = settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- oracles


def functions(A: np.ndarray, B: np.ndarray, P: np.ndarray) -> tuple[ca.Function, ca.Function]:
    """``g(x, u, t) = A x + B u`` and ``V(x) = x'Px`` as the Ocp receives them."""
    n, m = B.shape
    x, u, t = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("t")
    g = ca.Function("g", [x, u, t], [ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)])
    V = ca.Function("V", [x], [ca.bilin(ca.DM(P), x, x)])
    return g, V


@functools.lru_cache(maxsize=64)
def oracle(key: tuple, H: int, kind: str) -> ca.Function:
    """IPOPT on the OCP written out again; ``kind``: "hard", "soft", "free" or "phase1".

    Parameters ``p = [xi, bound, penalty]``; the soft problem has the slack last in ``x``.
    """
    A, B, P = (np.array(a) for a in key)
    n, m = B.shape
    U = ca.SX.sym("u", m * H)
    p = ca.SX.sym("p", n + 2)
    x, cost = p[:n], 0
    for i in range(H):
        cost += ca.bilin(ca.DM(P), x, x)
        x = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), U[i * m : (i + 1) * m])
    vH = ca.bilin(ca.DM(P), x, x)
    cost += TERMINAL_WEIGHT * vH
    if kind == "phase1":
        nlp = {"x": U, "p": p, "f": vH}
    elif kind == "free":
        nlp = {"x": U, "p": p, "f": cost}
    elif kind == "hard":
        nlp = {"x": U, "p": p, "f": cost, "g": vH - p[n]}
    else:
        s = ca.SX.sym("s")
        nlp = {"x": ca.vertcat(U, s), "p": p, "f": cost + p[n + 1] * s, "g": vH - p[n] - s}
    return ca.nlpsol(f"oracle_{kind}", "ipopt", nlp, _ORACLE_OPTS)


def solve_oracle(key, H, kind, xi, bound, lo, hi, penalty=0.0) -> np.ndarray:
    """The oracle's minimiser: ``u`` (H, m), or for "soft" ``[u..., slack]``.

    Solved on the problem scaled to ``V(xi) = 1`` (states, inputs and box by ``1/r``, the
    bound and the slack by ``1/r^2``): the OCP is homogeneous, and IPOPT's absolute
    tolerances would otherwise mean less for small states.
    """
    P = np.array(key[2])
    m = len(key[1][0])
    r = math.sqrt(float(xi @ P @ xi)) or 1.0
    lbx, ubx = np.tile(lo, H) / r, np.tile(hi, H) / r
    if kind == "soft":
        lbx, ubx = np.r_[lbx, 0.0], np.r_[ubx, np.inf]
    p = np.r_[xi / r, bound / r**2, penalty]
    args = {"x0": np.zeros(lbx.size), "p": p, "lbx": lbx, "ubx": ubx}
    if kind in ("hard", "soft"):
        args.update(lbg=-np.inf, ubg=0.0)
    f = oracle(key, H, kind)
    res = f(**args)
    # at tol 1e-14 IPOPT may stop where its steps vanish in rounding: that is its optimum
    assert f.stats()["return_status"] in ORACLE_DONE, f.stats()["return_status"]
    w = np.asarray(res["x"], float).ravel()
    if kind == "soft":
        return np.r_[w[:-1] * r, w[-1] * r**2]
    return (w * r).reshape(H, m)


def v_end(A, B, P, xi, u) -> float:
    x = np.asarray(xi, float)
    for ui in u:
        x = A @ x + B @ ui
    return float(x @ P @ x)


def objective(A, B, P, xi, u, bound=math.inf, penalty=0.0) -> float:
    """The OCP's cost with the terminal weight, plus ``penalty * max(0, V(x_H) - bound)``."""
    x, cost = np.asarray(xi, float), 0.0
    for ui in np.asarray(u).reshape(-1, B.shape[1]):
        cost += float(x @ P @ x)
        x = A @ x + B @ ui
    v = float(x @ P @ x)
    return cost + TERMINAL_WEIGHT * v + (penalty * max(0.0, v - bound) if penalty else 0.0)


def assert_minimiser(u, u_ref, f) -> None:
    """``u`` (feasible) is ``u_ref``'s minimiser to DU_TOL, or its objective ``f`` is not above
    ``u_ref``'s: strictly convex, so ``u`` is then at least as close to the minimiser.

    The second case is IPOPT's: where the minimiser without the box lies on a bound (its
    multiplier is 0), the interior point stops ~sqrt(tol / curvature) inside the box
    (seen: 3.9e-5, with the objective 1e-13 above the exact optimum).
    """
    u, u_ref = np.asarray(u).ravel(), np.asarray(u_ref).ravel()
    du = float(np.abs(u - u_ref).max())
    if du > DU_TOL:
        fu, fr = f(u), f(u_ref)
        assert fu <= fr + 1e-12 * max(1.0, abs(fr)), (du, fu, fr)


def key_of(A, B, P) -> tuple:
    return tuple(tuple(map(tuple, np.asarray(a, float))) for a in (A, B, P))


@functools.lru_cache(maxsize=64)
def ocps(key: tuple, H: int, box: float, soft: bool, penalty: float) -> tuple[Ocp, Ocp]:
    """(condensed path, general NLP path) of the same OCP."""
    A, B, P = (np.array(a) for a in key)
    n, m = B.shape
    g, V = functions(A, B, P)
    kw = dict(g=g, V=V, n=n, m=m, H=H, contraction=True, soft=soft, penalty=penalty)
    kw.update(u_min=[-box] * m, u_max=[box] * m)
    fast, nlp = Ocp(**kw), Ocp(method="nlp", **kw)
    assert fast.path == "qcqp" and nlp.path == "nlp"
    return fast, nlp


# ----------------------------------------------------------------------------- strategies

STATES = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
SCALES = st.sampled_from([1e-3, 0.1, 1.0, 4.0])
HORIZONS = st.sampled_from([1, 2, 3, 4, 6])
BOXES = st.sampled_from([math.inf, 3.0, 1.0, 0.3])
FACTORS = st.floats(0.0, 1.3) | st.sampled_from([0.0, 1e-4, 0.01])


@st.composite
def random_models(draw):
    """A random linear model (n <= 4, m <= 2, B well of full column rank) and SPD P, with
    entries on a grid of 1/8 (floats drawn freely gave 1e-235 next to 1: no oracle solves
    those)."""
    n = draw(st.integers(1, 4))
    m = draw(st.integers(1, min(2, n)))
    entries = st.integers(-12, 12).map(lambda k: k / 8)
    A = np.array(draw(st.lists(entries, min_size=n * n, max_size=n * n))).reshape(n, n)
    B = np.array(draw(st.lists(entries, min_size=n * m, max_size=n * m))).reshape(n, m)
    R = np.array(draw(st.lists(entries, min_size=n * n, max_size=n * n))).reshape(n, n)
    assume(np.linalg.svd(B, compute_uv=False).min() > 0.1)
    P = R @ R.T + 0.2 * np.eye(n)
    return A, B, P


# ----------------------------------------------------------------------------- the checks


def check_hard(A, B, P, H, xi, factor, box):
    key = key_of(A, B, P)
    m = B.shape[1]
    bound = factor * float(xi @ P @ xi)
    lo, hi = np.full(m, -box), np.full(m, box)
    fast, nlp = ocps(key, H, box, False, 1e4)
    sol = fast.solve(xi, bound=bound)
    assert sol.solver in ("qcqp", "qcqp-phase1")
    tol = FEAS_TOL * max(1.0, abs(bound))
    v_min = v_end(A, B, P, xi, solve_oracle(key, H, "phase1", xi, bound, lo, hi))
    assume(abs(v_min - bound) > 1e-6 * max(1.0, bound))  # not on the feasibility boundary
    if v_min > bound:
        assert sol.status == SolveStatus.INFEASIBLE_TAIL and sol.solver == "qcqp-phase1"
        # the reported point is a phase-1 minimiser: the least violation there is
        assert sol.slack == pytest.approx(bound - v_min, rel=1e-6, abs=1e-9)
    else:
        assert sol.status == SolveStatus.OPTIMAL and sol.solver == "qcqp"
        u = solve_oracle(key, H, "hard", xi, bound, lo, hi)
        assert_minimiser(sol.u, u, lambda v: objective(A, B, P, xi, v))
        assert sol.slack >= -tol
        assert sol.slack == pytest.approx(bound - v_end(A, B, P, xi, u), rel=1e-6, abs=1e-8)
    assert np.all(sol.u >= lo) and np.all(sol.u <= hi)
    if float(xi @ P @ xi) >= NLP_ACCURATE:
        ref = nlp.solve(xi, bound=bound)
        assert ref.status == sol.status
        if sol.ok:
            assert_minimiser(sol.u, ref.u, lambda v: objective(A, B, P, xi, v))


@QUICK
@given(xi=STATES, scale=SCALES, H=HORIZONS, factor=FACTORS, box=BOXES)
def test_reference_ocp_matches_ipopt_and_the_general_path(xi, scale, H, factor, box):
    check_hard(A_REF, B_REF, P_REF, H, scale * xi, factor, box)


@pytest.mark.slow
@MANY
@given(xi=STATES, scale=SCALES, H=HORIZONS, factor=FACTORS, box=BOXES)
def test_reference_ocp_matches_ipopt_and_the_general_path_many(xi, scale, H, factor, box):
    check_hard(A_REF, B_REF, P_REF, H, scale * xi, factor, box)


@QUICK
@given(model=random_models(), data=st.data(), H=st.sampled_from([1, 2, 3, 5]), box=BOXES)
def test_random_models_match_ipopt_and_the_general_path(model, data, H, box):
    A, B, P = model
    n = B.shape[0]
    xi = np.array(data.draw(st.lists(st.floats(-3.0, 3.0), min_size=n, max_size=n)))
    assume(float(xi @ xi) > 1e-6)
    check_hard(A, B, P, H, xi, data.draw(FACTORS), box)


@QUICK
@given(xi=STATES, scale=SCALES, H=HORIZONS, factor=FACTORS, box=BOXES)
# drawn once in a whole-suite run: the general path's SQP stalled at V(x_H) = bound + 3.6
# and reported INFEASIBLE_SOFT, where the minimiser has slack 0
@example(xi=np.array([1.25, -0.3125, 0.0]), scale=0.1, H=4, factor=0.015625, box=3.0)
def test_soft_problem_matches_ipopt(xi, scale, H, factor, box):
    """The exact-penalty solution: the penalised minimiser when it violates the bound,
    else the hard one; INFEASIBLE_SOFT exactly when the oracle's slack variable is > 0."""
    xi = scale * xi
    key, penalty = key_of(A_REF, B_REF, P_REF), 1e3
    fast, nlp = ocps(key, H, box, True, penalty)
    bound = factor * float(xi @ P_REF @ xi)
    lo, hi = np.full(1, -box), np.full(1, box)
    w = solve_oracle(key, H, "soft", xi, bound, lo, hi, penalty)
    tol = FEAS_TOL * max(1.0, bound)
    assume(abs(w[-1]) > 10 * tol or w[-1] < 1e-3 * tol)  # the slack is clearly 0 or > 0
    sol = fast.solve(xi, bound=bound)
    assert sol.solver == "qcqp"
    soft_cost = lambda v: objective(A_REF, B_REF, P_REF, xi, v, bound, penalty)  # noqa: E731
    assert_minimiser(sol.u, w[:-1], soft_cost)
    want = SolveStatus.INFEASIBLE_SOFT if w[-1] > 10 * tol else SolveStatus.OPTIMAL
    assert sol.status == want
    if float(xi @ P_REF @ xi) >= NLP_ACCURATE:
        ref = nlp.solve(xi, bound=bound)
        assert ref.status == want
        assert_minimiser(sol.u, ref.u, soft_cost)


@QUICK
@given(xi=STATES, scale=SCALES, H=HORIZONS, box=BOXES)
def test_ocp3_matches_ipopt(xi, scale, H, box):
    xi = scale * xi
    key = key_of(A_REF, B_REF, P_REF)
    g, V = functions(A_REF, B_REF, P_REF)
    ocp = Ocp(g=g, V=V, n=3, m=1, H=H, contraction=False, u_min=[-box], u_max=[box])
    assert ocp.path == "qcqp"
    sol = ocp.solve(xi)
    assert sol.status == SolveStatus.OPTIMAL and sol.solver == "qcqp" and sol.slack == math.inf
    u = solve_oracle(key, H, "free", xi, 0.0, np.full(1, -box), np.full(1, box))
    assert_minimiser(sol.u, u, lambda v: objective(A_REF, B_REF, P_REF, xi, v))


def test_the_solution_does_not_depend_on_the_warm_start():
    """Strictly convex: one minimiser, whatever the start (boxed: active-set warm starts)."""
    g, V = functions(A_REF, B_REF, P_REF)
    rng = np.random.default_rng(5)
    for box in (math.inf, 1.0):
        ocp = Ocp(g=g, V=V, n=3, m=1, H=4, contraction=True, u_min=[-box], u_max=[box])
        for _ in range(50):
            xi = rng.normal(size=3)
            bound = 0.3 * float(xi @ P_REF @ xi)
            cold = ocp.solve(xi, bound=bound)
            warm = ocp.solve(xi, bound=bound, warm=rng.uniform(-2, 2, size=(4, 1)))
            assert warm.status == cold.status
            np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- pieces


@given(
    beta=st.lists(st.floats(-10, 10), min_size=1, max_size=5),
    s2=st.lists(st.floats(1e-4, 1e3), min_size=5, max_size=5),
    frac=st.floats(1e-9, 1.0, exclude_max=True),
)
def test_secular_equation_root(beta, s2, frac):
    s2 = tuple(s2[: len(beta)])
    total = sum(b * b for b in beta)
    assume(total > 1e-12)
    delta = frac * total
    mu = secular(beta, s2, delta)
    S = sum(b * b / (1 + mu * s) ** 2 for b, s in zip(beta, s2, strict=True))
    assert mu >= 0.0
    assert S == pytest.approx(delta, rel=1e-10)


EXPR_SCENARIO = """
[models.di]
kind = "expr"
f = ["x0 + 0.5*x1", "x1 + 0.5*u0"]
[models.pendulum]
kind = "expr"
f = ["x0 + 0.1*x1", "x1 + 0.1*(9.81*sin(x0) + u0)"]
[[loops]]
name = "di"
model = "di"
x0 = [1.0, 0.0]
V = "x0^2 + x0*x1 + x1^2"
c = 0.8
algorithm = 1
M = 3
[[loops]]
name = "pendulum"
model = "pendulum"
x0 = [0.1, 0.0]
V = "x0^2 + x0*x1 + x1^2"
c = 0.8
algorithm = 1
M = 3
"""


def test_linear_quadratic_is_recognised_exactly():
    g, V = functions(A_REF, B_REF, P_REF)
    A, B, P = linear_quadratic(g, V, 3, 1)
    np.testing.assert_array_equal(A, A_REF)
    np.testing.assert_array_equal(B, B_REF)
    np.testing.assert_array_equal(P, P_REF)


def test_the_scenario_language_gets_the_condensed_path_when_linear():
    """A linear "expr" model with V written as a polynomial is condensed; the pendulum not."""
    di, pendulum = sc.loads(EXPR_SCENARIO).loops
    ocp = loop_ocp(di, 3, contraction=True, name="OCP-1")
    assert ocp.path == "qcqp"
    A, B, P = linear_quadratic(ocp._g, ocp._V, 2, 1)
    np.testing.assert_allclose(A, [[1.0, 0.5], [0.0, 1.0]])
    np.testing.assert_allclose(B, [[0.0], [0.5]])
    np.testing.assert_allclose(P, [[1.0, 0.5], [0.5, 1.0]])
    assert loop_ocp(pendulum, 3, contraction=True, name="OCP-1").path == "nlp"


def _g(f):
    x, u, t = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("t")
    return ca.Function("g", [x, u, t], [ca.vertcat(*f(x, u[0], t))])


def _V(f):
    x = ca.SX.sym("x", 2)
    return ca.Function("V", [x], [f(x)])


def _sq(x):
    return x[0] ** 2 + x[1] ** 2


@pytest.mark.parametrize(
    ("g", "V"),
    [
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1], x[1] + 0.1 * (9.81 * ca.sin(x[0]) + u)]), _V(_sq)),
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1], x[1] + 0.1 * u * t]), _V(_sq)),  # time-varying
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1] + 1, x[1] + 0.1 * u]), _V(_sq)),  # affine
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1], x[1] + 0 * u]), _V(_sq)),  # B = 0
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1], x[1] + 0.1 * u]), _V(lambda x: x[0] ** 4)),
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1], x[1] + 0.1 * u]), _V(lambda x: _sq(x) + x[0])),
        (_g(lambda x, u, t: [x[0] + 0.1 * x[1], x[1] + 0.1 * u]), _V(lambda x: x[0] ** 2)),
    ],
    ids=["nonlinear", "time-varying", "affine", "B=0", "V quartic", "V linear term", "P singular"],
)
def test_other_problems_take_the_general_path(g, V):
    assert linear_quadratic(g, V, 2, 1) is None
    ocp = Ocp(g=g, V=V, n=2, m=1, H=3, contraction=True)
    assert ocp.path == "nlp"


def test_state_boxes_take_the_general_path():
    g, V = functions(A_REF, B_REF, P_REF)
    ocp = Ocp(g=g, V=V, n=3, m=1, H=3, contraction=True, x_max=[5.0, 5.0, 5.0])
    assert ocp.path == "nlp"


def test_reported_cost_and_states_are_the_predicted_ones():
    g, V = functions(A_REF, B_REF, P_REF)
    ocp = Ocp(g=g, V=V, n=3, m=1, H=4, contraction=True, u_min=[-1.0], u_max=[1.0])
    xi = np.array([-1.0, 1.0, 1.0])
    sol = ocp.solve(xi, bound=1.5)
    xs = [xi]
    for u in sol.u:
        xs.append(A_REF @ xs[-1] + B_REF @ u)
    xs = np.array(xs)
    np.testing.assert_allclose(sol.x, xs, rtol=0, atol=1e-12)
    vs = np.einsum("ij,jk,ik->i", xs, P_REF, xs)
    assert sol.cost == pytest.approx(vs[:-1].sum() + TERMINAL_WEIGHT * vs[-1], rel=1e-12)
    assert sol.slack == pytest.approx(1.5 - vs[-1], abs=1e-12)


def test_an_active_set_that_does_not_converge_hands_over_to_the_general_path(caplog):
    g, V = functions(A_REF, B_REF, P_REF)
    kw = dict(g=g, V=V, n=3, m=1, H=6, contraction=True, u_min=[-2.0], u_max=[2.0])
    ocp, ref = Ocp(**kw), Ocp(method="nlp", **kw)
    xi, bound = np.array([-1.0, 1.0, 1.0]), 2.0
    assert ocp.solve(xi, bound=bound).solver == "qcqp"
    # a private copy (OCPs of the same data share theirs), crippled: no face guess is
    # accepted and the active set gives up at once
    ocp._cq = CondensedOcp(
        A_REF, B_REF, P_REF, 6, terminal_weight=TERMINAL_WEIGHT, u_min=[-2.0], u_max=[2.0]
    )
    ocp._cq._max_iter = 0
    ocp._cq._verify = lambda *a: None
    with caplog.at_level(logging.WARNING, logger="controller_node.ocp"):
        sol = ocp.solve(xi, bound=bound)
    assert "did not converge" in caplog.text
    want = ref.solve(xi, bound=bound)
    assert sol.solver == want.solver == "sqp" and sol.status == SolveStatus.OPTIMAL
    np.testing.assert_allclose(sol.u, want.u, rtol=0, atol=1e-9)


def test_ocps_of_the_same_data_share_one_condensed_problem():
    g, V = functions(A_REF, B_REF, P_REF)
    kw = dict(g=g, V=V, n=3, m=1, H=4, u_min=[-1.0], u_max=[1.0])
    hard = Ocp(contraction=True, **kw)
    soft = Ocp(contraction=True, soft=True, **kw)
    other = Ocp(contraction=True, **{**kw, "u_max": [2.0]})
    assert hard._cq is soft._cq and hard._cq is not other._cq


def test_faces_are_kept_between_solves():
    cq = CondensedOcp(
        A_REF, B_REF, P_REF, 6, terminal_weight=TERMINAL_WEIGHT, u_min=[-0.5], u_max=[0.5]
    )
    xi = np.array([-1.0, 1.0, 1.0])
    first = cq.solve_bound(xi, 2.0, 1e-7)
    faces = dict(cq._faces)
    again = cq.solve_bound(xi, 2.0, 1e-7)
    assert cq._faces == faces and len(faces) > 1
    np.testing.assert_array_equal(first.u, again.u)
