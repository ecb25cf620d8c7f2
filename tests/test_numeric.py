"""NumericFunction: the fast path must give exactly what CasADi's own call gives."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from dynamics.numeric import NumericFunction, dense


def _plain(f: ca.Function, *args) -> list[np.ndarray]:
    out = f.call([ca.DM(a) for a in args])
    return [np.asarray(ca.densify(o)).ravel(order="F") for o in out]


def test_same_bits_as_a_plain_call_on_random_inputs():
    x, u, t = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("t")
    f = ca.Function(
        "f",
        [x, u, t],
        [ca.vertcat(ca.sin(x[0]) * u[0] + t, x[1] ** 3 - u[1], ca.exp(x[2]) / (1 + t**2))],
    )
    nf = NumericFunction(f)
    rng = np.random.default_rng(3)
    for _ in range(50):
        xv, uv, tv = rng.normal(size=3), rng.normal(size=2), float(rng.normal())
        np.testing.assert_array_equal(nf.first(xv, uv, tv), _plain(f, xv, uv, tv)[0])


def test_structurally_sparse_output_is_densified():
    x = ca.SX.sym("x", 2)
    f = ca.Function("g", [x], [ca.vertcat(2 * x[0], ca.SX(1, 1), x[1])])
    assert not f.sparsity_out(0).is_dense()
    nf = NumericFunction(f)
    assert nf.function is not f and nf.function.sparsity_out(0).is_dense()
    np.testing.assert_array_equal(nf.first([3.0, 4.0]), [6.0, 0.0, 4.0])
    assert dense(nf.function) is nf.function  # already dense: returned as is


def test_matrix_output_is_column_major_and_outputs_are_copies():
    x = ca.SX.sym("x", 2)
    # 2x2: [[x0, x1], [10 x0, 10 x1]]
    f = ca.Function("m", [x], [ca.horzcat(x, 10 * x).T], ["x"], ["M"])
    nf = NumericFunction(f)
    a = nf.first([1.0, 2.0])
    np.testing.assert_array_equal(a.reshape((2, 2), order="F"), [[1.0, 2.0], [10.0, 20.0]])
    b = nf.first([5.0, 6.0])
    assert a[0] == 1.0 and b[0] == 5.0  # the first result was not overwritten
    assert nf(x=[1.0, 1.0])["M"].tolist() == [1.0, 10.0, 1.0, 10.0]


def test_a_matrix_input_is_taken_column_major_as_an_array_or_nested_lists():
    a = ca.SX.sym("A", 2, 2)
    f = ca.Function("f", [a], [ca.vertcat(a[0, 1], a[1, 0], a[0, 0] + 10 * a[1, 1])])
    nf = NumericFunction(f)
    m = np.array([[1.0, 2.0], [3.0, 4.0]])
    want = _plain(f, m)[0]  # CasADi's own call on the same matrix
    assert want.tolist() == [2.0, 3.0, 41.0]
    np.testing.assert_array_equal(nf.first(m), want)
    np.testing.assert_array_equal(nf.first(m.tolist()), want)
    np.testing.assert_array_equal(nf.first(np.asfortranarray(m)), want)


def test_missing_inputs_are_zero_like_casadi():
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    f = ca.Function("f", [a, b], [a + 10 * b], ["a", "b"], ["y"])
    nf = NumericFunction(f)
    assert nf.scalar(1.0, 2.0) == 21.0
    assert nf.scalar(1.0) == 1.0  # b dropped back to 0, not left at 2
    assert nf(b=3.0)["y"][0] == 30.0  # a too
    with pytest.raises(ValueError):
        nf.first([1.0, 2.0])  # a scalar input given a vector


def test_a_solver_through_the_buffer_matches_the_plain_call():
    w = ca.SX.sym("w", 2)
    p = ca.SX.sym("p")
    nlp = {"x": w, "p": p, "f": (w[0] - p) ** 2 + (w[1] + 1) ** 2, "g": w[0] + w[1]}
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"}
    solver = ca.nlpsol("s", "ipopt", nlp, opts)
    ref = solver(x0=[0, 0], p=2.0, lbg=-np.inf, ubg=0.5)
    nf = NumericFunction(solver)
    got = nf([0.0, 0.0], 2.0, -np.inf, np.inf, -np.inf, 0.5)
    np.testing.assert_array_equal(got["x"], np.asarray(ref["x"]).ravel())
    assert nf.stats()["success"]
