"""Finite-step control Lyapunov functions: V, certification, the Algorithm 3 bound.

Implements ../shared/spec/fsclf-mpc.md §2 and the horizon bound of §4.
Legend: ``A, B`` a linear model, ``P`` the matrix of ``V(x) = x' P x``,
``c`` the decay rate of ``alpha(r) = c r``, ``M`` the block length,
``C = [A^(M-1) B ... A B B]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller_node.ocp import loop_ocp
from dynamics.lyapunov import make_V
from schemas.scenario import LoopSpec


def contraction_ratio(A, B, P, M: int) -> float:
    """Worst case over ``x0`` of ``min_u V(x(M)) / V(x0)`` (linear, unconstrained, spec §2).

    The spec's number, the largest generalised eigenvalue of
    ``(A^M)' (P - P C (C'PC)^+ C' P) A^M`` against ``P``, computed without forming the
    pseudo-inverse of ``C'PC`` (hopelessly ill-conditioned for long blocks: it gave 1e12
    where the truth is 0 at M = 40). With ``P = L L'`` and ``z = L' x0``,
    ``min_u |L'(A^M x0 + C u)|^2 = |(I - Q Q') L' A^M L^-T z|^2`` where ``Q`` is an
    orthonormal basis of the range of ``L' C``, so the ratio is the squared spectral norm
    of ``(I - Q Q') L' A^M L^-T``.
    """
    A, B, P = (np.asarray(a, float) for a in (A, B, P))
    L = np.linalg.cholesky(P)
    AM = np.linalg.matrix_power(A, M)
    C = np.hstack([np.linalg.matrix_power(A, M - 1 - i) @ B for i in range(M)])
    U, sv, _ = np.linalg.svd(L.T @ C, full_matrices=False)
    rank = int((sv > sv.max() * max(C.shape) * np.finfo(float).eps).sum()) if sv.size else 0
    Q = U[:, :rank]
    R = L.T @ AM @ np.linalg.inv(L.T)
    R = R - Q @ (Q.T @ R)
    return float(np.linalg.norm(R, 2) ** 2)


def alg3_horizon_bound(M: int, d: float, c: float) -> float | None:
    """Horizons ``N`` above this value make Algorithm 3 asymptotically stable (spec §4).

    ``N > 2 + ln(gamma - 1) / (ln gamma - ln(gamma - 1))`` with
    ``gamma = M d / (1 - c)``; None when ``gamma <= 1`` (the formula does not apply).
    """
    gamma = M * d / (1.0 - c)
    if gamma <= 1.0:
        return None
    return 2.0 + math.log(gamma - 1.0) / (math.log(gamma) - math.log(gamma - 1.0))


@dataclass
class Certificate:
    """Result for one loop; ``method`` says whether it is a proof or evidence."""

    loop: str
    method: str  # "exact" | "sampled"
    smallest_M: int | None
    ratios: dict[int, float] = field(default_factory=dict)  # exact: ratio per M
    feasible_fraction: dict[int, float] = field(default_factory=dict)  # sampled
    samples: int = 0
    d: float | None = None  # transient bound V(x_i) <= d V(x_0) inside a block
    alg3_N_bound: float | None = None
    note: str = ""

    def to_json(self) -> dict:
        return {
            "smallest_M": self.smallest_M,
            "method": self.method,
            "c": None,
            "ratios": {str(k): v for k, v in self.ratios.items()},
            "feasible_fraction": {str(k): v for k, v in self.feasible_fraction.items()},
            "samples": self.samples,
            "transient_d": self.d,
            "alg3_horizon_bound": self.alg3_N_bound,
            "note": self.note,
        }


def certify(loop: LoopSpec, *, max_M: int = 10, samples: int = 64, seed: int = 0) -> Certificate:
    """Smallest ``M <= max_M`` for which the loop's ``V`` is an ``M``-step fs-CLF with rate c."""
    if exact_applies(loop):
        cert = Certificate(loop=loop.name, method="exact", smallest_M=None)
        for M in range(1, max_M + 1):
            cert.ratios[M] = contraction_ratio(loop.model.A, loop.model.B, loop.P, M)
            if cert.ratios[M] <= loop.c + 1e-12:
                cert.smallest_M = M
                break
        cert.note = "generalised eigenvalue formula of spec §2 (proof)"
    else:
        cert = _certify_sampled(loop, max_M=max_M, samples=samples, seed=seed)
    if cert.smallest_M is not None:
        cert.d = _transient_d(loop, cert.smallest_M, samples=min(samples, 32), seed=seed)
        cert.alg3_N_bound = alg3_horizon_bound(cert.smallest_M, cert.d, loop.c)
    return cert


def exact_applies(loop: LoopSpec) -> bool:
    """The eigenvalue formula is a proof only for linear, unconstrained, quadratic loops."""
    return (
        loop.model.is_linear
        and loop.P is not None
        and not loop.has_input_bounds
        and not loop.has_state_bounds
    )


def is_fsclf(loop: LoopSpec, M: int, *, samples: int = 64, seed: int = 0) -> bool:
    """Whether the loop's ``V`` is an ``M``-step fs-CLF with its rate ``c`` (exact or sampled)."""
    if exact_applies(loop):
        return contraction_ratio(loop.model.A, loop.model.B, loop.P, M) <= loop.c + 1e-12
    return _sampled_fraction(loop, M, samples=samples, seed=seed) == 1.0


def _sampled_fraction(loop: LoopSpec, M: int, *, samples: int, seed: int) -> float:
    xs = level_set_samples(loop, samples, np.random.default_rng(seed))
    ocp = _block_ocp(loop, M)
    V = make_V(loop)
    return sum(ocp.solve(x, bound=loop.c * float(V(x))).ok for x in xs) / samples


def level_set_samples(loop: LoopSpec, count: int, rng: np.random.Generator) -> np.ndarray:
    """States on the level set ``V(x) = 1`` (quadratic V) or random directions scaled to it."""
    z = rng.normal(size=(count, loop.n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    if loop.P is not None:
        Linv = np.linalg.inv(np.linalg.cholesky(np.asarray(loop.P, float)))
        return z @ Linv  # x = L^-T z  =>  x' P x = |z|^2 = 1
    V = make_V(loop)
    out = []
    for d in z:  # bisection on the scale so that V(s d) = 1
        lo, hi = 0.0, 1.0
        while float(V(hi * d)) < 1.0 and hi < 1e6:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if float(V(mid * d)) < 1.0 else (lo, mid)
        out.append(hi * d)
    return np.array(out)


def _block_ocp(loop: LoopSpec, M: int):
    return loop_ocp(loop, M, contraction=True, name="OCP-1")


def _certify_sampled(loop: LoopSpec, *, max_M: int, samples: int, seed: int) -> Certificate:
    cert = Certificate(loop=loop.name, method="sampled", smallest_M=None, samples=samples)
    for M in range(1, max_M + 1):
        cert.feasible_fraction[M] = _sampled_fraction(loop, M, samples=samples, seed=seed)
        if cert.feasible_fraction[M] == 1.0:
            cert.smallest_M = M
            break
    cert.note = (
        f"OCP-1 feasible from all {samples} sampled states on V(x)=1 (evidence, not proof)"
        if cert.smallest_M
        else f"no M <= {max_M} feasible from all {samples} sampled states"
    )
    return cert


def _transient_d(loop: LoopSpec, M: int, *, samples: int, seed: int) -> float:
    """Sampled ``max V(x_i) / V(x_0)`` along OCP-1 solutions from the level set."""
    rng = np.random.default_rng(seed + 1)
    ocp = _block_ocp(loop, M)
    V = make_V(loop)
    worst = 1.0
    for x in level_set_samples(loop, samples, rng):
        v0 = float(V(x))
        sol = ocp.solve(x, bound=loop.c * v0)
        if sol.ok:
            worst = max(worst, max(float(V(xi)) for xi in sol.x[:M]) / v0)
    return worst
