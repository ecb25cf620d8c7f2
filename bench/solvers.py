"""OCP solve times along the paper's closed loop: our Ocp against a naive CasADi baseline.

What is measured, all in one run on this machine:

1. ``simulate(scenario, solver="sqp")`` is run once while every ``Ocp.solve`` call
   (problem, state, bound, tick, warm start) is recorded: OCP-1 (M = 6; this is
   also OCP-2_6), OCP-2_h for h = 1..5 and OCP-3 (N = 6) from the states the
   three algorithms really visit, warm started exactly as the algorithms do.
2. *ours*: each recorded call solved again by the same ``Ocp`` instance
   (``solver="sqp"``, built once), ``--repeats`` times; the wall time of ``solve``.
   *ours+fix*: the same with ``convexify_strategy = "eigen-clip"`` in place of
   ``"regularize"`` in ``controller_node.ocp._SQP_OPTS`` (patched in this process
   only, restored afterwards), recorded along its own closed loop.
3. *naive*: per call a fresh ``casadi.Opti()``, the same cost and constraints,
   IPOPT with default options, no warm start; build + solve wall time, and
   IPOPT's own ``t_wall_total`` (solve only) reported separately.
4. ``ncs.simulate.simulate`` of the whole scenario in-process, ``sqp`` vs ``ipopt``.
5. Alternative CasADi configurations on OCP-1 (cold, from u = 0) and OCP-2_3
   (warm, as Algorithm 2): sqpmethod with qrqp / daqp / qpOASES, fatrop on a
   multiple-shooting transcription, IPOPT; median time and agreement of the
   minimiser with IPOPT (tol 1e-10) to 1e-6.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

import controller_node.ocp as ocp_mod
from controller_node.ocp import TERMINAL_WEIGHT, Ocp
from ncs.simulate import simulate
from schemas import scenario as sc
from schemas.messages import SolveStatus

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = ROOT / "scenarios" / "paper.toml"
TARGET_MEDIAN_MS = 0.3  # from the issue: a median OCP solve under 0.3 ms here ...
TARGET_SPEEDUP = 8.0  # ... and at least 8x faster than the naive baseline
AGREE_TOL = 1e-6
FIX = {"convexify_strategy": "eigen-clip"}
ALT_PROBLEMS = ("OCP-1", "OCP-2_3")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        type=Path,
        default=DEFAULT_SCENARIO,
        help="scenario whose closed loop supplies the states (default: paper)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="solves per recorded call and per simulate run (default 3)",
    )


# --------------------------------------------------------------------------- recording


@dataclass
class Call:
    """One ``Ocp.solve`` made by an algorithm during the closed loop."""

    ocp: Ocp
    spec: dict  # the keyword arguments the Ocp was built with (g, V, n, m, H, bounds, ...)
    xi: np.ndarray
    bound: float
    t: int
    warm: np.ndarray | None
    status: SolveStatus
    solver: str  # the path ours took: "sqp" or "sqp+ipopt" (fallback)
    u: np.ndarray

    @property
    def problem(self) -> str:
        return self.ocp.problem


@contextlib.contextmanager
def recording(calls: list[Call]) -> Iterator[None]:
    """Record every Ocp built and solved inside the block (class patch, restored on exit)."""
    init, solve = Ocp.__init__, Ocp.solve
    specs: dict[int, dict] = {}

    def rec_init(self, **kw):
        init(self, **kw)
        specs[id(self)] = kw

    def rec_solve(self, xi, *, bound=math.inf, t=0, warm=None):
        sol = solve(self, xi, bound=bound, t=t, warm=warm)
        calls.append(
            Call(
                ocp=self,
                spec=specs[id(self)],
                xi=np.array(xi, float),
                bound=bound,
                t=t,
                warm=None if warm is None else np.array(warm, float),
                status=sol.status,
                solver=sol.solver,
                u=sol.u.copy(),
            )
        )
        return sol

    Ocp.__init__, Ocp.solve = rec_init, rec_solve
    try:
        yield
    finally:
        Ocp.__init__, Ocp.solve = init, solve


@contextlib.contextmanager
def sqp_options(**changes) -> Iterator[None]:
    """Temporarily change the project's SQP options (affects Ocps built inside the block)."""
    saved = dict(ocp_mod._SQP_OPTS)
    ocp_mod._SQP_OPTS.update(changes)
    try:
        yield
    finally:
        ocp_mod._SQP_OPTS.clear()
        ocp_mod._SQP_OPTS.update(saved)


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Silence C-level stdout (qpOASES prints its licence banner on construction)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def collect(scenario: sc.Scenario) -> list[Call]:
    calls: list[Call] = []
    with recording(calls):
        simulate(scenario, solver="sqp")
    return calls


def problem_order(name: str) -> tuple:
    if name == "OCP-1":
        return (0, 0)
    if name.startswith("OCP-2_"):
        return (1, int(name.split("_")[1].split("-")[0]), name)
    return (2, name)


# --------------------------------------------------------------------------- timing


def median_ms(ns: list[int] | list[float]) -> float:
    return float(np.median(ns)) / 1e6 if len(ns) else math.nan


def time_ours(calls: list[Call], repeats: int) -> dict[str, list[int]]:
    out: dict[str, list[int]] = defaultdict(list)
    for c in calls:
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            c.ocp.solve(c.xi, bound=c.bound, t=c.t, warm=c.warm)
            out[c.problem].append(time.perf_counter_ns() - t0)
    return out


_NAIVE_OPTS = {"print_time": False, "record_time": True, "ipopt.print_level": 0, "ipopt.sb": "yes"}


def naive_solve(c: Call) -> tuple[int, int, np.ndarray | None]:
    """Fresh Opti + IPOPT per call, no warm start: (build+solve ns, IPOPT solve ns, u or None)."""
    s = c.spec
    g, V, m, H = s["g"], s["V"], s["m"], s["H"]
    t0 = time.perf_counter_ns()
    opti = ca.Opti()
    U = opti.variable(m, H)
    x = ca.DM(c.xi)
    cost = 0
    for i in range(H):
        cost += V(x)
        x = g(x, U[:, i], c.t + i)
        _box(opti, x, s.get("x_min"), s.get("x_max"))
        _box(opti, U[:, i], s.get("u_min"), s.get("u_max"))
    vH = V(x)
    opti.minimize(cost + TERMINAL_WEIGHT * vH)
    if s["contraction"]:
        opti.subject_to(vH <= c.bound)
    opti.solver("ipopt", _NAIVE_OPTS)
    try:
        u = np.array(opti.solve().value(U), float).reshape(H, m)
    except RuntimeError:  # infeasible: Opti raises, the naive caller catches
        u = None
    total = time.perf_counter_ns() - t0
    solve_only = int(opti.stats().get("t_wall_total", math.nan) * 1e9)
    return total, solve_only, u


def _box(opti: ca.Opti, e, lo, hi) -> None:
    for k in range(e.shape[0]):
        if lo is not None and math.isfinite(lo[k]):
            opti.subject_to(e[k] >= lo[k])
        if hi is not None and math.isfinite(hi[k]):
            opti.subject_to(e[k] <= hi[k])


def time_simulate(scenario: sc.Scenario, solver: str, repeats: int) -> dict:
    total, loop = [], []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        res = simulate(scenario, solver=solver)
        total.append(time.perf_counter_ns() - t0)
        loop.append(res.wall_ns)
    return {"total_ms": median_ms(total), "loop_ms": median_ms(loop), "runs": repeats}


# --------------------------------------------------------------------------- alternatives


def _u_bounds(s: dict, H: int) -> tuple[np.ndarray, np.ndarray]:
    m = s["m"]
    lo = np.full(m, -np.inf) if s.get("u_min") is None else np.asarray(s["u_min"], float)
    hi = np.full(m, np.inf) if s.get("u_max") is None else np.asarray(s["u_max"], float)
    return np.tile(lo, H), np.tile(hi, H)


def single_shooting(s: dict) -> dict:
    """The Ocp's formulation rebuilt here: w = vec(U), p = [xi, bound, t], g = V(x_H) - bound.

    State boxes are not transcribed (the alternatives run on unconstrained-state loops only).
    """
    n, m, H, g, V = s["n"], s["m"], s["H"], s["g"], s["V"]
    U = ca.SX.sym("u", m, H)
    p = ca.SX.sym("p", n + 2)
    x, cost = p[:n], 0
    for i in range(H):
        cost += V(x)
        x = g(x, U[:, i], p[n + 1] + i)
    vH = V(x)
    lbx, ubx = _u_bounds(s, H)
    return {
        "nlp": {"x": ca.vec(U), "p": p, "f": cost + TERMINAL_WEIGHT * vH, "g": vH - p[n]},
        "lbx": lbx,
        "ubx": ubx,
        "lbg": np.array([-np.inf]),
        "ubg": np.array([0.0]),
        "u_index": np.arange(m * H),
    }


def multiple_shooting(s: dict) -> dict:
    """Stage-ordered w = [x0, u0, x1, u1, ..., x_H] with gap constraints, for fatrop."""
    n, m, H, g, V = s["n"], s["m"], s["H"], s["g"], s["V"]
    p = ca.SX.sym("p", n + 2)
    X = [ca.SX.sym(f"x{k}", n) for k in range(H + 1)]
    U = [ca.SX.sym(f"u{k}", m) for k in range(H)]
    w, gs, eq, cost = [], [X[0] - p[:n]], [True] * n, 0
    for k in range(H):
        w += [X[k], U[k]]
        cost += V(X[k])
        gs.append(X[k + 1] - g(X[k], U[k], p[n + 1] + k))
        eq += [True] * n
    w.append(X[H])
    vH = V(X[H])
    gs.append(vH - p[n])
    eq.append(False)
    ulo, uhi = _u_bounds(s, 1)
    lbx = np.concatenate([np.r_[np.full(n, -np.inf), ulo]] * H + [np.full(n, -np.inf)])
    ubx = np.concatenate([np.r_[np.full(n, np.inf), uhi]] * H + [np.full(n, np.inf)])
    u_index = np.concatenate([k * (n + m) + n + np.arange(m) for k in range(H)])
    return {
        "nlp": {
            "x": ca.vertcat(*w),
            "p": p,
            "f": cost + TERMINAL_WEIGHT * vH,
            "g": ca.vertcat(*gs),
        },
        "lbx": lbx,
        "ubx": ubx,
        "lbg": np.r_[np.zeros(len(eq) - 1), -np.inf],
        "ubg": np.zeros(len(eq)),
        "u_index": u_index,
        "equality": eq,
    }


def _sqp(qpsol: str, qpsol_options: dict, **changes) -> dict:
    opts = {**ocp_mod._SQP_OPTS, "qpsol": qpsol, "qpsol_options": qpsol_options}
    opts.update(changes)
    return {k: v for k, v in opts.items() if v is not None}


_QRQP_QUIET = {"print_iter": False, "print_header": False, "error_on_fail": False}
_IPOPT_REF = {**ocp_mod._IPOPT_OPTS}


def alternative_configs() -> dict[str, tuple[str, str, Callable[[dict], dict]]]:
    """name -> (plugin, transcription, options for a problem's transcription)."""
    return {
        "sqp+qrqp regularize (old)": ("sqpmethod", "single", lambda tr: _sqp("qrqp", _QRQP_QUIET)),
        "sqp+qrqp eigen-clip": ("sqpmethod", "single", lambda tr: _sqp("qrqp", _QRQP_QUIET, **FIX)),
        "sqp+qrqp no convexify": (
            "sqpmethod",
            "single",
            lambda tr: _sqp("qrqp", _QRQP_QUIET, convexify_strategy=None),
        ),
        "sqp+daqp eigen-clip": (
            "sqpmethod",
            "single",
            lambda tr: _sqp("daqp", {"error_on_fail": False}, **FIX),
        ),
        "sqp+qpoases eigen-clip": (
            "sqpmethod",
            "single",
            lambda tr: _sqp("qpoases", {"printLevel": "none", "error_on_fail": False}, **FIX),
        ),
        "fatrop (multiple shooting)": (
            "fatrop",
            "multiple",
            lambda tr: {
                "structure_detection": "auto",
                "equality": tr["equality"],
                "expand": True,
                "fatrop.print_level": 0,
                "fatrop.tol": 1e-10,
                "print_time": False,
                "error_on_fail": False,
            },
        ),
        "ipopt (tol 1e-10, reference)": ("ipopt", "single", lambda tr: dict(_IPOPT_REF)),
    }


def initial_guess(tr: dict, s: dict, c: Call, transcription: str) -> np.ndarray:
    H, m = s["H"], s["m"]
    u0 = np.zeros((H, m)) if c.warm is None else np.asarray(c.warm, float).reshape(H, m)
    if transcription == "single":
        return u0.reshape(-1)
    xs = [np.asarray(c.xi, float)]  # states of the guessed inputs, so the guess has no gaps
    for i in range(H):
        xs.append(np.asarray(s["g"](xs[-1], u0[i], c.t + i), float).reshape(-1))
    w = [np.r_[xs[k], u0[k]] for k in range(H)] + [xs[H]]
    return np.concatenate(w)


def run_alternatives(calls: list[Call], repeats: int) -> dict:
    out: dict[str, dict] = {}
    for prob in ALT_PROBLEMS:
        pc = [c for c in calls if c.problem == prob]
        if not pc:
            continue
        s = pc[0].spec
        trs = {"single": single_shooting(s), "multiple": multiple_shooting(s)}
        res: dict[str, dict] = {}
        ref_u: list[np.ndarray] | None = None
        configs = alternative_configs()
        # IPOPT first: it is the reference the others are compared with
        for name in sorted(configs, key=lambda k: not k.startswith("ipopt")):
            plugin, kind, opts = configs[name]
            tr = trs[kind]
            try:
                with quiet_stdout():
                    solver = ca.nlpsol(f"alt_{plugin}", plugin, tr["nlp"], opts(tr))
            except RuntimeError as exc:
                res[name] = {"built": False, "error": str(exc).strip().splitlines()[-1][:200]}
                continue
            times, us, ok, iters = [], [], 0, []
            with quiet_stdout():
                for c in pc:
                    w0 = initial_guess(tr, s, c, kind)
                    p = np.r_[c.xi, c.bound, float(c.t)]
                    for _ in range(repeats):
                        t0 = time.perf_counter_ns()
                        r = solver(
                            x0=w0, p=p, lbx=tr["lbx"], ubx=tr["ubx"], lbg=tr["lbg"], ubg=tr["ubg"]
                        )
                        times.append(time.perf_counter_ns() - t0)
                    st = solver.stats()
                    ok += bool(st.get("success", False))
                    iters.append(int(st.get("iter_count", -1)))
                    us.append(np.asarray(r["x"], float).reshape(-1)[tr["u_index"]])
            if ref_u is None:
                ref_u = us
            du = max(float(np.abs(a - b).max()) for a, b in zip(us, ref_u, strict=True))
            res[name] = {
                "built": True,
                "median_ms": median_ms(times),
                "success": ok,
                "calls": len(pc),
                "median_iter": float(np.median(iters)),
                "max_du_vs_ipopt": du,
                "agrees_1e-6": bool(du <= AGREE_TOL),
            }
        out[prob] = {
            "calls": len(pc),
            "start": "cold (u = 0)" if pc[0].warm is None else "warm (algorithm's tail)",
            "configs": res,
        }
    return out


# --------------------------------------------------------------------------- section


def run(args: argparse.Namespace) -> dict:
    scenario = sc.load(args.scenario)
    repeats = max(1, args.repeats)
    calls = collect(scenario)
    with sqp_options(**FIX):
        calls_fix = collect(scenario)
        ours_fix = time_ours(calls_fix, repeats)
    ours = time_ours(calls, repeats)
    naive: dict[str, list[int]] = defaultdict(list)
    naive_solve_only: dict[str, list[int]] = defaultdict(list)
    naive_du: dict[str, float] = defaultdict(float)
    for c in calls:
        for _ in range(repeats):
            total, solve_only, u = naive_solve(c)
            naive[c.problem].append(total)
            naive_solve_only[c.problem].append(solve_only)
        if u is not None and c.status == SolveStatus.OPTIMAL:
            naive_du[c.problem] = max(naive_du[c.problem], float(np.abs(u - c.u).max()))

    problems: dict[str, dict] = {}
    for prob in sorted({c.problem for c in calls}, key=problem_order):
        pc = [c for c in calls if c.problem == prob]
        row = {
            "calls": len(pc),
            "warm": sum(c.warm is not None for c in pc),
            "infeasible": sum(c.status != SolveStatus.OPTIMAL for c in pc),
            "ours_ipopt_fallback": sum(c.solver != "sqp" for c in pc),
            "ours_ms": median_ms(ours[prob]),
            "ours_fix_ms": median_ms(ours_fix.get(prob, [])),
            "ours_fix_ipopt_fallback": sum(
                c.solver != "sqp" for c in calls_fix if c.problem == prob
            ),
            "naive_ms": median_ms(naive[prob]),
            "naive_ipopt_solve_only_ms": median_ms(naive_solve_only[prob]),
            "max_du_ours_vs_naive": naive_du.get(prob, 0.0),
        }
        row["naive_over_ours"] = row["naive_ms"] / row["ours_ms"]
        row["naive_over_ours_fix"] = row["naive_ms"] / row["ours_fix_ms"]
        problems[prob] = row
    every = {
        "calls": len(calls),
        "ours_ms": median_ms([v for x in ours.values() for v in x]),
        "ours_fix_ms": median_ms([v for x in ours_fix.values() for v in x]),
        "naive_ms": median_ms([v for x in naive.values() for v in x]),
        "naive_ipopt_solve_only_ms": median_ms([v for x in naive_solve_only.values() for v in x]),
    }
    every["naive_over_ours"] = every["naive_ms"] / every["ours_ms"]
    every["naive_over_ours_fix"] = every["naive_ms"] / every["ours_fix_ms"]

    def target(ms: float) -> dict:
        speedup = every["naive_ms"] / ms
        return {
            "median_ms": ms,
            "speedup": speedup,
            "met": bool(ms < TARGET_MEDIAN_MS and speedup >= TARGET_SPEEDUP),
        }

    sim = {
        "sqp": time_simulate(scenario, "sqp", repeats),
        "ipopt": time_simulate(scenario, "ipopt", repeats),
    }
    with sqp_options(**FIX):
        sim["sqp (eigen-clip fix)"] = time_simulate(scenario, "sqp", repeats)
    return {
        "scenario": str(args.scenario),
        "repeats": repeats,
        "casadi": ca.__version__,
        "problems": problems,
        "all": every,
        "targets": {
            "median_ms_below": TARGET_MEDIAN_MS,
            "speedup_at_least": TARGET_SPEEDUP,
            "ours": target(every["ours_ms"]),
            "ours_fix": target(every["ours_fix_ms"]),
        },
        "simulate": sim,
        "alternatives": run_alternatives(calls, repeats),
    }


def report(r: dict) -> str:
    lines = [
        f"solvers: {r['scenario']} (casadi {r['casadi']}), {r['all']['calls']} OCP solves "
        f"recorded along the closed loop, {r['repeats']} repeats each; times are medians [ms]",
        "",
        f"{'problem':<9} {'calls':>5} {'warm':>4} {'infeas':>6} | {'ours':>7} {'fallbk':>6} "
        f"| {'ours+fix':>8} {'fallbk':>6} | {'naive':>7} {'ipopt':>7} | {'naive/ours':>10} "
        f"{'naive/fix':>9} | {'max|du|':>8}",
        f"{'':<9} {'':>5} {'':>4} {'':>6} | {'sqp':>7} {'ipopt':>6} | {'sqp':>8} "
        f"{'ipopt':>6} | {'build+':>7} {'solve':>7} | {'':>10} {'':>9} | {'vs naive':>8}",
    ]
    for name, p in r["problems"].items():
        lines.append(
            f"{name:<9} {p['calls']:>5} {p['warm']:>4} {p['infeasible']:>6} | {p['ours_ms']:>7.3f} "
            f"{p['ours_ipopt_fallback']:>6} | {p['ours_fix_ms']:>8.3f} "
            f"{p['ours_fix_ipopt_fallback']:>6} | {p['naive_ms']:>7.2f} "
            f"{p['naive_ipopt_solve_only_ms']:>7.2f} | {p['naive_over_ours']:>9.1f}x "
            f"{p['naive_over_ours_fix']:>8.1f}x | {p['max_du_ours_vs_naive']:>8.1e}"
        )
    a = r["all"]
    lines.append(
        f"{'all':<9} {a['calls']:>5} {'':>4} {'':>6} | {a['ours_ms']:>7.3f} {'':>6} | "
        f"{a['ours_fix_ms']:>8.3f} {'':>6} | {a['naive_ms']:>7.2f} "
        f"{a['naive_ipopt_solve_only_ms']:>7.2f} | {a['naive_over_ours']:>9.1f}x "
        f"{a['naive_over_ours_fix']:>8.1f}x |"
    )
    t = r["targets"]
    for key, label in (("ours", "ours"), ("ours_fix", "ours+fix")):
        v = t[key]
        lines.append(
            f"target (median < {t['median_ms_below']} ms and >= "
            f"{t['speedup_at_least']:.0f}x naive), {label:<8}: "
            f"{v['median_ms']:.3f} ms, {v['speedup']:.1f}x -> "
            f"{'met' if v['met'] else 'NOT met'}"
        )
    lines += ["", "whole simulate in-process (median of runs) [ms]:"]
    for name, v in r["simulate"].items():
        lines.append(f"  {name:<22} total {v['total_ms']:>7.0f}   loop only {v['loop_ms']:>7.0f}")
    for prob, alt in r["alternatives"].items():
        lines += [
            "",
            f"alternatives on {prob}: {alt['calls']} calls, {alt['start']}",
            f"  {'configuration':<30} {'median':>8} {'ok':>7} {'iter':>5} "
            f"{'max|du| vs IPOPT':>17} agrees 1e-6",
        ]
        for name, v in alt["configs"].items():
            if not v["built"]:
                lines.append(f"  {name:<30} not built: {v['error']}")
                continue
            lines.append(
                f"  {name:<30} {v['median_ms']:>8.3f} {v['success']:>3}/{v['calls']:<3} "
                f"{v['median_iter']:>5.0f} {v['max_du_vs_ipopt']:>17.1e} "
                f"{'yes' if v['agrees_1e-6'] else 'NO'}"
            )
    return "\n".join(lines)
