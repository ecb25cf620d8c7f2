"""Plant models compiled to CasADi: ``x(t+1) = g(x, u, t) + d(t) + w`` (spec §1).

Legend: ``n`` states, ``m`` inputs, ``t`` the integer tick; ``g`` the model's
dynamics (linear ``A x + B u``, expressions of the scenario's expression
language, or a CasADi function from ``module:function``); ``d(t)`` an additive
disturbance expression in ``t``; ``w`` seeded Gaussian noise with per-state
standard deviations. Controllers use ``g`` only (the nominal model); plants
simulate the full right-hand side of their own (possibly perturbed) model.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass

import casadi as ca
import numpy as np

from dynamics.expr_casadi import compile_vector, to_casadi
from dynamics.numeric import NumericFunction
from schemas.errors import ConfigError
from schemas.expr import parse
from schemas.scenario import ModelSpec


@dataclass(frozen=True)
class CompiledModel:
    spec: ModelSpec
    g: ca.Function  # (x[n], u[m], t) -> x_next[n], nominal dynamics
    d: ca.Function | None  # (t) -> d[n], additive disturbance
    noise_std: np.ndarray | None

    @property
    def n(self) -> int:
        return self.spec.n

    @property
    def m(self) -> int:
        return self.spec.m


def compile_model(spec: ModelSpec) -> CompiledModel:
    """Compile a validated model spec; errors name the model."""
    if spec.kind == "linear":
        x = ca.SX.sym("x", spec.n)
        u = ca.SX.sym("u", spec.m)
        t = ca.SX.sym("t")
        A, B = ca.DM(spec.A), ca.DM(spec.B)
        g = ca.Function(
            _cname(spec.name),
            [x, u, t],
            [ca.mtimes(A, x) + ca.mtimes(B, u)],
            ["x", "u", "t"],
            ["x_next"],
        )
    elif spec.kind == "expr":
        g = compile_vector(spec.f, x_dim=spec.n, u_dim=spec.m, name=_cname(spec.name))
    elif spec.kind == "python":
        g = _load_python(spec)
    else:  # pragma: no cover - the scenario validator admits no other kind
        raise ConfigError(f"model {spec.name!r}: unknown kind {spec.kind!r}")
    d = None
    if spec.disturbance is not None:
        t = ca.SX.sym("t")
        dv = ca.vertcat(*(to_casadi(parse(e, {"t"}), {"t": t}) for e in spec.disturbance))
        d = ca.Function(_cname(spec.name) + "_dist", [t], [dv], ["t"], ["d"])
    noise = None if spec.noise_std is None else np.asarray(spec.noise_std, dtype=float)
    return CompiledModel(spec=spec, g=g, d=d, noise_std=noise)


def _cname(name: str) -> str:
    """A CasADi function name (letters, digits, single underscores) for a model name."""
    return "m_" + "_".join(filter(None, re.split(r"[^A-Za-z0-9]+", name)))


def _load_python(spec: ModelSpec) -> ca.Function:
    mod_name, _, fn_name = spec.function.partition(":")
    where = f"models.{spec.name}.function"
    try:
        fn = getattr(importlib.import_module(mod_name), fn_name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{where}: cannot load {spec.function!r}: {exc}") from exc
    try:
        g = fn()
    except Exception as exc:
        raise ConfigError(f"{where}: {spec.function}() raised {type(exc).__name__}: {exc}") from exc
    if not isinstance(g, ca.Function):
        raise ConfigError(
            f"{where}: {spec.function}() must return a casadi.Function, got {type(g).__name__}"
        )
    if g.n_in() not in (2, 3) or g.n_out() != 1:
        raise ConfigError(
            f"{where}: expected a function (x, u[, t]) -> x_next, got "
            f"{g.n_in()} inputs and {g.n_out()} outputs"
        )
    shapes = [g.size_in(i) for i in range(g.n_in())]
    want = [(spec.n, 1), (spec.m, 1)] + ([(1, 1)] if g.n_in() == 3 else [])
    if shapes != want or g.size_out(0) != (spec.n, 1):
        raise ConfigError(
            f"{where}: expected inputs {want} and output ({spec.n}, 1), got "
            f"inputs {shapes} and output {g.size_out(0)}"
        )
    if g.n_in() == 2:
        x, u, t = ca.MX.sym("x", spec.n), ca.MX.sym("u", spec.m), ca.MX.sym("t")
        g = ca.Function(_cname(spec.name), [x, u, t], [g(x, u)], ["x", "u", "t"], ["x_next"])
    try:
        return g.expand()
    except RuntimeError:
        return g


class PlantSim:
    """The true plant of one loop: state, dynamics with disturbance and seeded noise."""

    def __init__(self, model: CompiledModel, x0, rng: np.random.Generator) -> None:
        self.model = model
        self.x = np.asarray(x0, dtype=float).copy()
        self.rng = rng
        self._g = NumericFunction(model.g)
        self._d = None if model.d is None else NumericFunction(model.d)

    def step(self, u: np.ndarray, t: int) -> np.ndarray:
        """Advance from ``x(t)`` under input ``u(t)``; returns and stores ``x(t+1)``."""
        m = self.model
        x = self._g.first(self.x, u, float(t))
        if self._d is not None:
            x = x + self._d.first(float(t))
        if m.noise_std is not None:
            x = x + self.rng.normal(0.0, 1.0, size=m.n) * m.noise_std
        self.x = x
        return x
