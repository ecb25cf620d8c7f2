"""The scenario expression language: parser, printer, evaluation, CasADi compilation.

Unit tests pin precedence, associativity, every function and the error messages; property
tests (hypothesis) check that printing and parsing are inverse, that the float evaluation and
the compiled CasADi function agree within a forward error bound, that hostile text is only
ever rejected with ``ExprError`` and never executed, and that the accepted language is the
grammar of ``schemas/expr.py``.
"""

from __future__ import annotations

import ast
import builtins
import math
import re
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import casadi as ca
import pytest
from hypothesis import given, reject, settings
from hypothesis import strategies as st

from dynamics.expr_casadi import compile_scalar, compile_vector, to_casadi
from schemas.errors import ConfigError, ExprError
from schemas.expr import (
    FUNCTIONS,
    MAX_DEPTH,
    MAX_LENGTH,
    Binary,
    Call,
    Expr,
    Num,
    Unary,
    Var,
    evaluate,
    fold,
    parse,
)

VARS = ("x0", "x1", "x2", "u0", "t")
ENV = {"x0": 0.7, "x1": -1.3, "x2": 2.0, "u0": 0.25, "t": 3.0}
MATH_FUNCS: dict[str, Callable[[float], float]] = {
    "sin": math.sin,
    "cos": math.cos,
    "exp": math.exp,
    "tanh": math.tanh,
    "sqrt": math.sqrt,
    "abs": math.fabs,
}
SETTINGS = settings(max_examples=200, deadline=None)


def p(text: str) -> Expr:
    return parse(text, VARS)


def ev(text: str) -> float:
    return evaluate(p(text), ENV)


def n(value: float) -> Num:
    return Num(value)


x0, x1 = Var("x0"), Var("x1")


# --------------------------------------------------------------------------- precedence


@pytest.mark.parametrize(
    ("text", "tree"),
    [
        ("1+2*3", Binary("+", n(1), Binary("*", n(2), n(3)))),
        ("1*2+3", Binary("+", Binary("*", n(1), n(2)), n(3))),
        ("(1+2)*3", Binary("*", Binary("+", n(1), n(2)), n(3))),
        ("-x0^2", Unary("-", Binary("^", x0, n(2)))),
        ("(-x0)^2", Binary("^", Unary("-", x0), n(2))),
        ("2^-1", Binary("^", n(2), Unary("-", n(1)))),
        ("2^-x0^2", Binary("^", n(2), Unary("-", Binary("^", x0, n(2))))),
        ("2^-1*3", Binary("*", Binary("^", n(2), Unary("-", n(1))), n(3))),
        ("2^3^2", Binary("^", n(2), Binary("^", n(3), n(2)))),
        ("x0-x1-1", Binary("-", Binary("-", x0, x1), n(1))),
        ("x0/x1/2", Binary("/", Binary("/", x0, x1), n(2))),
        ("x0/x1*2", Binary("*", Binary("/", x0, x1), n(2))),
        ("-x0*x1", Binary("*", Unary("-", x0), x1)),
        ("x0*-x1", Binary("*", x0, Unary("-", x1))),
        ("x0--x1", Binary("-", x0, Unary("-", x1))),
        ("+x0", Unary("+", x0)),
        ("--x0", Unary("-", Unary("-", x0))),
        ("sin(x0)^2", Binary("^", Call("sin", x0), n(2))),
        ("-sin(x0 + 1)", Unary("-", Call("sin", Binary("+", x0, n(1))))),
        ("((x0))", x0),
        (" \tx0 *\n x1\r ", Binary("*", x0, x1)),
        ("pi", n(math.pi)),
        ("2*pi*t", Binary("*", Binary("*", n(2), n(math.pi)), Var("t"))),
    ],
)
def test_parse_tree(text: str, tree: Expr) -> None:
    assert p(text) == tree


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("1+2*3", 7.0),
        ("-2^2", -4.0),
        ("(-2)^2", 4.0),
        ("2^-1", 0.5),
        ("2^3^2", 512.0),
        ("(2^3)^2", 64.0),
        ("8/4/2", 1.0),
        ("2-3-4", -5.0),
        ("2*-3", -6.0),
        ("-3+5", 2.0),
        ("10 - 2*3^2/6", 7.0),
        ("x0*x1 + u0", 0.7 * -1.3 + 0.25),
        ("(-8)^3", -512.0),
    ],
)
def test_evaluate(text: str, value: float) -> None:
    assert ev(text) == pytest.approx(value, rel=1e-15)


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("0", 0.0),
        ("10", 10.0),
        ("0.5", 0.5),
        ("1e-3", 1e-3),
        ("1E3", 1000.0),
        ("2.5E+2", 250.0),
        ("2.5e-2", 0.025),
        ("007", 7.0),
        ("1e-400", 0.0),
        ("1.7976931348623157e308", sys.float_info.max),
    ],
)
def test_numbers(text: str, value: float) -> None:
    assert p(text) == Num(value)


@pytest.mark.parametrize("func", sorted(FUNCTIONS))
@pytest.mark.parametrize("arg", [0.0, 0.3, 2.0])
def test_each_function(func: str, arg: float) -> None:
    expr = p(f"{func}(x0)")
    assert expr == Call(func, x0)
    expected = MATH_FUNCS[func](arg)
    assert evaluate(expr, {"x0": arg}) == expected
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [to_casadi(expr, {"x0": x})])
    assert float(f(arg)) == pytest.approx(expected, rel=1e-14, abs=1e-300)
    assert evaluate(p(f"{func}(-x0)"), {"x0": -arg}) == expected


def test_functions_are_exactly_six() -> None:
    assert FUNCTIONS == {"sin", "cos", "exp", "tanh", "sqrt", "abs"}


def test_evaluate_errors_are_pythons_never_complex() -> None:
    with pytest.raises(ValueError):
        ev("sqrt(-1)")
    with pytest.raises(ValueError):
        ev("(-8)^(1/3)")
    with pytest.raises(OverflowError):
        ev("exp(1000)")
    with pytest.raises(ZeroDivisionError):
        ev("1/(x0-x0)")
    with pytest.raises(KeyError, match="x2"):
        evaluate(p("x0 + x2"), {"x0": 1.0})


def test_variables() -> None:
    assert p("x0*sin(t) + 3 - x0^u0 + pi").variables() == {"x0", "t", "u0"}
    assert p("2*pi").variables() == frozenset()


@pytest.mark.parametrize(
    ("text", "canonical"),
    [
        ("-x0^2", "(-(x0 ^ 2.0))"),
        ("2^-1", "(2.0 ^ (-1.0))"),
        ("1 + 2*3", "(1.0 + (2.0 * 3.0))"),
        ("sin(x0)*1e-3", "(sin(x0) * 0.001)"),
        ("abs(+t)", "abs((+t))"),
        ("x1", "x1"),
    ],
)
def test_str_is_canonical(text: str, canonical: str) -> None:
    assert str(p(text)) == canonical
    assert p(canonical) == p(text)


def test_nodes_are_immutable_and_validated() -> None:
    expr = p("x0 + 1")
    with pytest.raises(AttributeError):
        expr.op = "-"  # type: ignore[misc]
    assert hash(expr) == hash(p("x0+1"))
    assert Num(-0.0) == Num(0.0) and str(Num(-0.0)) == "0.0"
    for bad in (
        lambda: Num(-1.0),
        lambda: Num(math.inf),
        lambda: Num(math.nan),
        lambda: Var("x.y"),
        lambda: Var("sin"),
        lambda: Unary("*", x0),
        lambda: Binary("**", x0, x1),
        lambda: Call("log", x0),
    ):
        with pytest.raises(ValueError):
            bad()


def test_reserved_or_bad_variable_names_are_a_programming_error() -> None:
    for names in (["x0", "sin"], ["pi"], ["x-1"], [""]):
        with pytest.raises(ValueError):
            parse("1", names)


def test_fold_is_iterative() -> None:
    deep: Expr = x0
    for i in range(20_000):  # far beyond Python's recursion limit
        deep = Binary("+", deep, Num(1.0)) if i % 2 else Unary("-", deep)
    assert deep.variables() == {"x0"}
    assert evaluate(deep, {"x0": 0.0}) == 0.0
    height = fold(
        deep,
        num=lambda v: 1,
        var=lambda name: 1,
        unary=lambda op, a: a + 1,
        binary=lambda op, a, b: max(a, b) + 1,
        call=lambda f, a: a + 1,
    )
    assert height == 20_001


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("text", "message", "column"),
    [
        ("x0[1]", "unexpected '['", 3),
        ("__import__('os')", "unknown function '__import__'", 1),
        ("x0.y", "unexpected '.'", 3),
        ("x0.real", "unexpected '.'", 3),
        ("x0**2", "unexpected '**'", 3),
        ("x0 * * 2", "unexpected '*'", 6),
        ("x0 // 2", "unexpected '/'", 5),
        ("sin(x0, x1)", "unexpected ','", 7),
        ("x0, x1", "unexpected ','", 3),
        ("sin(x0)(x1)", "unexpected '('", 8),
        ("x0(2)", "unexpected '('", 3),
        ("pi(2)", "unexpected '('", 3),
        ("x0 x1", "unexpected 'x1'", 4),
        ("2x0", "malformed number '2x0'", 1),
        ("1e", "malformed number '1e'", 1),
        ("1.5.2", "malformed number '1.5.2'", 1),
        ("1.", "malformed number '1.'", 1),
        ("x0 + 1e+", "malformed number '1e'", 6),
        (".5", "unexpected '.'", 1),
        ("x0 +", "unexpected end of expression", 5),
        ("x0^", "unexpected end of expression", 4),
        ("(x0 + 1", "unexpected end of expression", 8),
        ("x0)", "unexpected ')'", 3),
        ("()", "unexpected ')'", 2),
        ("foo(x0)", "unknown function 'foo'", 1),
        ("log(x0)", "unknown function 'log'", 1),
        ("y + 1", "unknown name 'y'", 1),
        ("x0 + x9", "unknown name 'x9'", 6),
        ("sin x0", "unexpected 'x0'", 5),
        ("sin", "unexpected end of expression", 4),
        ("'x0'", 'unexpected "\'"', 1),
        ('"x0"', "unexpected '\"'", 1),
        ("x0; x1", "unexpected ';'", 3),
        ("lambda: 0", "unknown name 'lambda'", 1),
        ("x0 = 1", "unexpected '='", 4),
        ("x0²", "unexpected '²'", 3),
        ("x0 # comment", "unexpected '#'", 4),
        ("1e999", "number '1e999' out of range", 1),
        ("{x0}", "unexpected '{'", 1),
        ("x0 if t else x1", "unexpected 'if'", 4),
    ],
)
def test_error_names_token_and_column(text: str, message: str, column: int) -> None:
    with pytest.raises(ExprError) as info:
        p(text)
    err = info.value
    assert isinstance(err, ConfigError)
    assert len(err.problems) == 1
    assert f"{message} at column {column} in " in str(err)
    if text.isprintable() and '"' not in text:
        assert f'in "{text}"' in str(err)


def test_unknown_name_lists_allowed_names() -> None:
    with pytest.raises(ExprError, match=r"allowed names: pi, t, u0, x0, x1, x2"):
        p("x3")
    with pytest.raises(ExprError, match=r"functions: abs, cos, exp, sin, sqrt, tanh"):
        p("atan2(x0)")


@pytest.mark.parametrize("text", ["", "   ", "\n\t"])
def test_empty(text: str) -> None:
    with pytest.raises(ExprError, match="empty expression"):
        p(text)


@pytest.mark.parametrize("value", [None, 3, 1.5, ["x0"], b"x0"])
def test_not_a_string(value: object) -> None:
    with pytest.raises(ExprError, match="must be a string"):
        parse(value, VARS)  # type: ignore[arg-type]


def test_length_limit() -> None:
    text = "x0+" * (MAX_LENGTH // 3 + 1) + "1"
    assert len(text) > MAX_LENGTH
    with pytest.raises(ExprError, match=f"too long .*at most {MAX_LENGTH}"):
        p(text)
    assert p(" " * (MAX_LENGTH - 2) + "x0") == x0


def _chain(k: int) -> str:
    return "+".join(["x0"] * k)


@pytest.mark.parametrize(
    ("text", "ok"),
    [
        ("(" * MAX_DEPTH + "x0" + ")" * MAX_DEPTH, True),
        ("(" * (MAX_DEPTH + 1) + "x0" + ")" * (MAX_DEPTH + 1), False),
        ("sin(" * (MAX_DEPTH - 1) + "x0" + ")" * (MAX_DEPTH - 1), True),
        ("sin(" * MAX_DEPTH + "x0" + ")" * MAX_DEPTH, False),
        ("-" * (MAX_DEPTH - 1) + "x0", True),
        ("-" * MAX_DEPTH + "x0", False),
        (_chain(MAX_DEPTH), True),
        (_chain(MAX_DEPTH + 1), False),
        ("x0^" * (MAX_DEPTH - 1) + "x0", True),
        ("x0^" * MAX_DEPTH + "x0", False),
        # the most Python frames an accepted input needs: operators and parentheses nested
        ("x0+(" * (MAX_DEPTH - 1) + "x0" + ")" * (MAX_DEPTH - 1), True),
        ("-(" * (MAX_DEPTH // 2) + "x0" + ")" * (MAX_DEPTH // 2), True),
        ("(" * 4000 + "x0" + ")" * 4000, False),
        ("-" * 9000 + "x0", False),
        ("x0^" * 3000 + "x0", False),
        ("sin(" * 2000, False),
    ],
)
def test_depth_limit(text: str, ok: bool) -> None:
    if ok:
        expr = p(text)
        assert p(str(expr)) == expr
        evaluate(expr, {"x0": 0.5})
    else:
        with pytest.raises(ExprError, match=f"too deeply nested \\(more than {MAX_DEPTH} levels"):
            p(text)


def test_long_text_is_cut_in_message() -> None:
    text = "x0 + " * 100 + "y"
    with pytest.raises(ExprError) as info:
        p(text)
    message = str(info.value)
    assert f"unknown name 'y' at column {len(text)}" in message
    assert '"...' in message and len(message) < 250


def test_message_escapes_control_characters() -> None:
    with pytest.raises(ExprError) as info:
        p('x0 +\x00"')
    assert 'unexpected \'\\x00\' at column 5 in "x0 +\\x00\\""' in str(info.value)


# --------------------------------------------------------------------------- casadi


def test_compile_vector() -> None:
    f = compile_vector(
        ["x0 + 0.1*x1", "x1 + 0.1*(-sin(x0) + u0)", "t^2 + 0*x2"], x_dim=3, u_dim=1, name="f"
    )
    assert f.name() == "f"
    assert f.name_in() == ["x", "u", "t"] and f.name_out() == ["x_next"]
    assert f.size_in(0) == (3, 1) and f.size_in(1) == (1, 1) and f.size_in(2) == (1, 1)
    assert f.size_out(0) == (3, 1)
    got = f(x=[0.7, -1.3, 2.0], u=[0.25], t=3.0)["x_next"].full().ravel().tolist()
    assert got == pytest.approx(
        [0.7 + 0.1 * -1.3, -1.3 + 0.1 * (-math.sin(0.7) + 0.25), 9.0], rel=1e-15
    )


def test_compile_vector_without_t_and_constant_rows() -> None:
    f = compile_vector(["0", "2^0.5", "u1"], x_dim=2, u_dim=2, name="w", with_t=False, output="w")
    assert f.name_in() == ["x", "u"] and f.name_out() == ["w"]
    assert f([1, 2], [3, 4]).full().ravel().tolist() == pytest.approx([0, math.sqrt(2), 4])
    with pytest.raises(ExprError, match=r"w\[0\]: unknown name 't'"):
        compile_vector(["t"], x_dim=1, u_dim=0, name="w", with_t=False)


def test_compile_vector_reports_every_failing_entry() -> None:
    with pytest.raises(ExprError) as info:
        compile_vector(["x0", "x0[1]", "x1", "y", "sin(x0, x1)"], x_dim=2, u_dim=1, name="f")
    assert info.value.problems == [
        "f[1]: unexpected '[' at column 3 in \"x0[1]\" (write x0, x1, ... rather than indexing)",
        "f[3]: unknown name 'y' at column 1 in \"y\" (allowed names: pi, t, u0, x0, x1)",
        "f[4]: unexpected ',' at column 7 in \"sin(x0, x1)\" (functions take exactly one argument)",
    ]
    with pytest.raises(ExprError, match="single string"):
        compile_vector("x0", x_dim=1, u_dim=0, name="f")
    with pytest.raises(ExprError, match="empty"):
        compile_vector([], x_dim=1, u_dim=0, name="f")
    with pytest.raises(ValueError):
        compile_vector(["x0"], x_dim=0, u_dim=0, name="f")
    with pytest.raises(ValueError):
        compile_vector(["x0"], x_dim=1, u_dim=0, name="not a name")


def test_compile_scalar() -> None:
    V = compile_scalar("x0^2 + 2*x1^2 + abs(x0*x1)", x_dim=2, name="V")
    assert V.name() == "V" and V.name_in() == ["x"] and V.name_out() == ["V"]
    assert float(V([1.0, -2.0])) == pytest.approx(1 + 8 + 2)
    with pytest.raises(ExprError, match="unknown name 'u0'"):
        compile_scalar("x0 + u0", x_dim=1, name="V")
    with pytest.raises(ExprError, match="unknown name 't'"):
        compile_scalar("t", x_dim=1, name="V")


def test_to_casadi_mx_and_ieee_constants() -> None:
    m = ca.MX.sym("m")
    g = ca.Function("g", [m], [to_casadi(p("x0^2 + 1/(x0 - x0)"), {"x0": m})])
    assert math.isinf(float(g(2.0)))  # IEEE in CasADi, not a Python ZeroDivisionError
    assert float(ca.DM(to_casadi(p("2^0.5"), {}))) == pytest.approx(math.sqrt(2))
    with pytest.raises(KeyError, match="x1"):
        to_casadi(p("x1"), {"x0": m})


def test_schemas_expr_is_pure_python_and_never_evaluates_code() -> None:
    source = Path(__file__).parent.parent / "schemas" / "expr.py"
    tree = ast.parse(source.read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
        elif isinstance(node, ast.Name):
            assert node.id not in {"eval", "exec", "compile", "__import__", "getattr"}
        elif isinstance(node, ast.Attribute):
            assert node.attr not in {"literal_eval", "eval", "exec"}
    allowed = {"__future__", "math", "re", "collections.abc", "dataclasses", "typing"}
    assert imported == allowed | {"schemas.errors"}
    code = (
        "import sys, schemas.expr as e; e.evaluate(e.parse('sin(x)^2', ['x']), {'x': 1.0}); "
        "bad = {'casadi', 'numpy', 'zenoh'} & set(sys.modules); assert not bad, bad"
    )
    cwd = Path(__file__).parent.parent
    subprocess.run([sys.executable, "-c", code], check=True, cwd=cwd, timeout=60)


# --------------------------------------------------------------------------- strategies

NAMES = st.sampled_from(VARS)


def trees(numbers: st.SearchStrategy[float], max_leaves: int = 12) -> st.SearchStrategy[Expr]:
    leaves = st.builds(Num, numbers) | st.builds(Var, NAMES)

    def extend(children: st.SearchStrategy[Expr]) -> st.SearchStrategy[Expr]:
        return (
            st.builds(Unary, st.sampled_from("+-"), children)
            | st.builds(Binary, st.sampled_from("+-*/^"), children, children)
            | st.builds(Call, st.sampled_from(sorted(FUNCTIONS)), children)
        )

    return st.recursive(leaves, extend, max_leaves=max_leaves)


ANY_NUMBER = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
SMALL_NUMBER = st.sampled_from([0.0, 0.5, 1.0, 2.0, 3.0]) | st.floats(0.0, 10.0)
VALUES = st.floats(-3.0, 3.0, allow_nan=False)

PREC = {"+": 1, "-": 1, "*": 2, "/": 2, "^": 4}
UNARY_PREC, ATOM_PREC = 3, 5


def minimal_text(expr: Expr, sep: str = "") -> str:
    """Print with the fewest parentheses the grammar needs: an oracle for precedence."""

    def show(e: Expr) -> tuple[str, int]:
        if isinstance(e, Num):
            return repr(e.value), ATOM_PREC
        if isinstance(e, Var):
            return e.name, ATOM_PREC
        if isinstance(e, Call):
            return f"{e.func}({sep}{show(e.arg)[0]}{sep})", ATOM_PREC
        if isinstance(e, Unary):
            text, prec = show(e.arg)
            return e.op + sep + (text if prec >= UNARY_PREC else f"({text})"), UNARY_PREC
        assert isinstance(e, Binary)
        (lt, lp), (rt, rp) = show(e.left), show(e.right)
        prec = PREC[e.op]
        if e.op == "^":  # the base is a primary; the exponent may be signed
            left_ok, right_ok = lp == ATOM_PREC, rp >= UNARY_PREC
        else:  # left-associative
            left_ok, right_ok = lp >= prec, rp > prec
        lt = lt if left_ok else f"({lt})"
        rt = rt if right_ok else f"({rt})"
        return f"{lt}{sep}{e.op}{sep}{rt}", prec

    return show(expr)[0]


class _Rejected(Exception):
    pass


EPS = 4 * sys.float_info.epsilon  # rounding error allowed per operation, relative


def value_and_error_bound(expr: Expr, env: dict[str, float]) -> tuple[float, float]:
    """The value with ``math`` and a first-order bound on its rounding error.

    Raises ``_Rejected`` (or the math module's errors) where the comparison with CasADi would
    be meaningless: a non-finite intermediate, a singularity within the error bound, a power
    outside its linear regime, a negative base whose exponent carries rounding error.
    """

    def finite(value: float, error: float) -> tuple[float, float]:
        error += EPS * abs(value)
        if not (math.isfinite(value) and math.isfinite(error)):
            raise _Rejected
        return value, error

    def unary(op: str, a: tuple[float, float]) -> tuple[float, float]:
        return (-a[0] if op == "-" else a[0]), a[1]

    def binary(op: str, a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
        (left, el), (right, er) = a, b
        if op in "+-":
            return finite(left + right if op == "+" else left - right, el + er)
        if op == "*":
            return finite(left * right, abs(right) * el + abs(left) * er + el * er)
        if op == "/":
            if abs(right) <= 2 * er:
                raise _Rejected
            value = left / right
            return finite(value, (el + abs(value) * er) / (abs(right) - er))
        value = math.pow(left, right)
        if el == er == 0.0:
            return finite(value, 0.0)
        if left == 0.0 or (left < 0.0 and er > 0.0):
            raise _Rejected
        if el > 1e-3 * abs(left) or er * abs(math.log(abs(left))) > 1e-3:
            raise _Rejected
        error = abs(right * value / left) * el + abs(value * math.log(abs(left))) * er
        return finite(value, error)

    def call(func: str, a: tuple[float, float]) -> tuple[float, float]:
        arg, ea = a
        value = MATH_FUNCS[func](arg)
        if func == "exp":
            return finite(value, value * math.expm1(ea))
        if func == "sqrt":
            if ea > 0.0 and arg <= ea:
                raise _Rejected
            return finite(value, ea / math.sqrt(arg) if ea else 0.0)
        return finite(value, ea)  # sin, cos, tanh, abs are 1-Lipschitz

    return fold(
        expr,
        num=lambda v: (v, 0.0),
        var=lambda name: (env[name], 0.0),
        unary=unary,
        binary=binary,
        call=call,
    )


SYMBOLS = {name: ca.SX.sym(name) for name in VARS}


# --------------------------------------------------------------------------- properties (a)


@SETTINGS
@given(trees(ANY_NUMBER))
def test_print_parse_round_trip(expr: Expr) -> None:
    text = str(expr)
    again = p(text)
    assert again == expr
    assert str(again) == text
    assert again.variables() <= set(VARS)


@SETTINGS
@given(trees(SMALL_NUMBER))
def test_minimal_parentheses_parse_back(expr: Expr) -> None:
    """Precedence and associativity, against a printer written from the grammar alone."""
    assert p(minimal_text(expr)) == expr
    assert p(minimal_text(expr, sep=" ")) == expr


@SETTINGS
@given(trees(SMALL_NUMBER), st.fixed_dictionaries({name: VALUES for name in VARS}))
def test_evaluate_agrees_with_casadi(expr: Expr, env: dict[str, float]) -> None:
    try:
        expected, error = value_and_error_bound(expr, env)
    except (_Rejected, ValueError, OverflowError, ZeroDivisionError):
        reject()
    assert evaluate(expr, env) == expected
    f = ca.Function("f", list(SYMBOLS.values()), [ca.SX(to_casadi(expr, SYMBOLS))])
    got = float(f(*(env[name] for name in VARS)))
    assert math.isclose(got, expected, rel_tol=1e-12, abs_tol=100 * error + 1e-300), (
        str(expr),
        got,
        expected,
        error,
    )


# --------------------------------------------------------------------------- properties (b)

HOSTILE_FRAGMENTS = [
    "__import__('os')",
    "__import__",
    "('os')",
    ".system('touch /tmp/ncs-pwned')",
    "setattr(__import__('builtins'), 'PWNED', 1)",
    "open('/tmp/ncs-pwned', 'w')",
    "lambda: 0",
    "lambda",
    "__builtins__",
    "globals()",
    "().__class__.__bases__[0].__subclasses__()",
    "eval",
    "exec",
    "x0.real",
    "a[0]",
    "f'{x0}'",
    "**",
    "*",
    ",",
    ";",
    ":",
    "=",
    "==",
    "'",
    '"',
    "[",
    "]",
    "{",
    "}",
    ".",
    "\\",
    "#",
    "@",
    "!",
    "~",
    "&",
    "|",
    "%",
    "<",
    ">",
    "`",
    "$",
    "?",
    "\x00",
    "\n",
    " ",
    "\t",
    "é",
    "²",
    "１",
    "x0",
    "x1",
    "u0",
    "t",
    "pi",
    "e",
    "E",
    "sin",
    "sqrt",
    "log",
    "abs",
    "(",
    ")",
    "+",
    "-",
    "/",
    "^",
    "0",
    "1",
    "2.5",
    "1e-3",
    "2.5E+2",
    "1e999",
    "9" * 400,
]
HOSTILE = st.lists(st.sampled_from(HOSTILE_FRAGMENTS) | st.text(max_size=3), max_size=20).map(
    "".join
)
FORBIDDEN_NAMES = ("eval", "exec", "compile", "__import__", "open", "getattr", "setattr")


@contextmanager
def no_code_execution() -> Iterator[list[str]]:
    """Replace the builtins that run or reach code with tripwires; yield what was called."""
    calls: list[str] = []
    saved = {name: getattr(builtins, name) for name in FORBIDDEN_NAMES}

    def tripwire(name: str) -> Callable[..., object]:
        def trip(*args: object, **kwargs: object) -> object:
            calls.append(name)
            raise AssertionError(f"builtins.{name} called by the parser")

        return trip

    builtins.__dict__.update({name: tripwire(name) for name in FORBIDDEN_NAMES})
    try:
        yield calls
    finally:
        builtins.__dict__.update(saved)  # not setattr: that is a tripwire now


@SETTINGS
@given(HOSTILE)
def test_hostile_text_is_parsed_or_rejected_never_run(text: str) -> None:
    with no_code_execution() as calls:
        try:
            expr = p(text)
        except ExprError as err:
            expr = None
            message = str(err)
    assert calls == []
    assert not hasattr(builtins, "PWNED")
    assert not Path("/tmp/ncs-pwned").exists()
    if expr is None:
        assert re.search(r"at column \d+ in |empty expression|too long", message), message
    else:
        assert isinstance(expr, Expr) and p(str(expr)) == expr


# --------------------------------------------------------------------------- properties (c)

GRAMMAR_CHARS = frozenset("0123456789.eE+-*/^() \t\r\n_") | frozenset(
    "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"
)
CANONICAL_TOKEN = re.compile(
    r"\s*(?:(?P<number>[0-9]+(?:\.[0-9]+)?(?:e[+-][0-9]+)?)|(?P<name>[a-z_][a-z0-9_]*)|[-+*/^()])"
)
GRAMMAR_TEXT = trees(SMALL_NUMBER).flatmap(
    lambda e: st.sampled_from([minimal_text(e), minimal_text(e, " "), str(e)])
)


def only_canonical_tokens(text: str) -> bool:
    """Whether ``text`` is numbers as ``repr`` writes them, known names and the operators."""
    pos = 0
    while pos < len(text):
        match = CANONICAL_TOKEN.match(text, pos)
        if match is None or match.group("name") not in (None, *FUNCTIONS, *VARS):
            return False
        pos = match.end()
    return True


@SETTINGS
@given(HOSTILE | GRAMMAR_TEXT)
def test_accepted_text_uses_only_grammar_tokens(text: str) -> None:
    try:
        expr = p(text)
    except ExprError:
        return
    assert set(text) <= GRAMMAR_CHARS
    assert only_canonical_tokens(str(expr)), str(expr)


@SETTINGS
@given(GRAMMAR_TEXT, st.sampled_from(sorted(set(",;[]{}'\"\\:=#@!&|`$?%<>~\x00é²"))), st.data())
def test_one_foreign_character_is_always_rejected(text: str, ch: str, data: st.DataObject) -> None:
    p(text)  # grammar text parses...
    i = data.draw(st.integers(0, len(text)), label="position")
    with pytest.raises(ExprError, match="at column"):  # ...and stops parsing when spoilt
        p(text[:i] + ch + text[i:])
