# size: seven measurements share one recording of the calls, one set of Ocps, one report
"""OCP solves along a closed loop: the condensed path against the general path and IPOPT.

What is measured, all in one run on this machine (issue 16, "Solves that never wait"):

1. ``simulate(scenario, ticks)`` with the default solver records every ``Ocp.solve``
   (the Ocp's arguments, state, bound, tick, warm start) the algorithms make.
2. Each recorded call is solved again by three Ocps built from the same arguments:
   *ours* (``method="auto"``: the condensed path for linear-quadratic problems),
   *general* (``method="nlp"``: SQP with the phase-1 SQP) and *ipopt* (``solver="ipopt"``,
   the reference). Calls are interleaved across the
   variants (so drift hits all alike), ``--repeats`` solves each (IPOPT once). Per
   problem type and per status: solves, median, mean and total time; agreement with
   IPOPT (status, largest input difference of the optimal solves).
3. The issue's targets on *ours*: median of every problem type <= 0.1 ms, mean over all
   solves <= 0.15 ms, infeasible solves decided in <= 0.5 ms (median).
4. ``ncs.inprocess.simulate`` in-process with ours and IPOPT (median of
   ``--repeats``).
5. Whole process: ``python -m ncs.cli simulate scenarios/paper.toml --ticks 300`` of
   this tree and of the baseline commit (``--baseline``, default the commit before
   issue 16, exported with ``git archive``), ``--rounds`` alternating rounds after a
   warm-up of each: wall and CPU time (the child's user + sys), medians, the ratio per
   round; target >= 2x, in wall time and in CPU time (wall alone is at the mercy of
   the machine's other load).
6. The QP solvers CasADi ships on the condensed problem: per recorded OCP-1 call, the QP
   ``min J + lambda V(x_H)`` over the box at our multiplier, one call of each plugin
   through NumericFunction (a search over lambda needs several), against our whole solve.
7. ``--csv-check``: ``ncs simulate SCENARIO --csv -`` of every file in ``scenarios/`` at
   the baseline and here, compared number by number (largest difference per loop,
   status rows that differ, the paper's figure max |x1| after the transient per loop),
   both against an oracle run (every solve by IPOPT at tol 1e-14 without bound
   relaxation, on the problem scaled to ``V(xi) = 1`` where the OCP is homogeneous:
   linear, quadratic V, no box), its first ``--oracle-ticks`` ticks.

``--nonlinear`` runs ``bench/_nonlinear.py`` instead (the general path against IPOPT).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import math
import os
import resource
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

import controller_node.nlp as nlp_mod
from bench import _nonlinear as nonlinear
from controller_node.ocp import Ocp
from controller_node.qcqp import linear_quadratic
from controller_node.solution import tolerance
from dynamics.numeric import NumericFunction
from ncs.inprocess import simulate
from schemas import scenario as sc
from schemas.messages import SolveStatus

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = ROOT / "scenarios" / "paper.toml"
BASELINE = "27c7b01"  # the last commit before issue 16 (solves that never wait)
TARGET_MEDIAN_MS = 0.1  # every problem type
TARGET_MEAN_MS = 0.15  # all solves of the run, fallbacks included
TARGET_INFEASIBLE_MS = 0.5  # median of the infeasible solves
TARGET_PROCESS_SPEEDUP = 2.0  # whole `ncs simulate` process against the baseline
VARIANTS = {
    "ours": {},
    "general": {"method": "nlp"},
    "ipopt": {"solver": "ipopt"},
}
ORACLE_IPOPT = {"ipopt.tol": 1e-14, "ipopt.bound_relax_factor": 0.0, "ipopt.max_iter": 3000}
QP_PLUGINS = {
    "qpoases": {"printLevel": "none"},
    "daqp": {},
    "qrqp": {"print_iter": False, "print_header": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10}},
    "proxqp": {},
    "highs": {"highs": {"output_flag": False}},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        type=Path,
        default=DEFAULT_SCENARIO,
        help="scenario whose closed loop supplies the calls (default: paper)",
    )
    p.add_argument("--ticks", type=int, default=300, help="ticks of the recorded loop (300)")
    p.add_argument("--repeats", type=int, default=3, help="solves per call and variant (3)")
    p.add_argument("--rounds", type=int, default=5, help="whole-process rounds (5; 0 = skip)")
    p.add_argument(
        "--baseline",
        default=BASELINE,
        help=f"git revision to compare the whole process with (default {BASELINE})",
    )
    p.add_argument(
        "--csv-check",
        action="store_true",
        help="compare the CSVs of every shipped scenario with the baseline and an oracle",
    )
    p.add_argument(
        "--nonlinear",
        action="store_true",
        help="instead: the general path on the shipped nonlinear loop and drawn cubic and "
        "pendulum loops against IPOPT (bench/_nonlinear.py; --repeats rounds, --ticks of "
        "three-loops)",
    )
    p.add_argument("--draws", type=int, default=20, help="drawn loops per family (20)")
    p.add_argument(
        "--oracle-ticks",
        type=int,
        default=1000,
        help="ticks of the oracle run per scenario in --csv-check (1000)",
    )


# --------------------------------------------------------------------------- recording


@dataclass
class Call:
    """One ``Ocp.solve`` made by an algorithm during the closed loop."""

    key: int  # the Ocp that made it (index into the recorded constructor arguments)
    problem: str
    xi: np.ndarray
    bound: float
    t: int
    warm: np.ndarray | None
    status: SolveStatus


def collect(scenario: sc.Scenario, ticks: int) -> tuple[list[dict], list[Call]]:
    """The constructor arguments of every Ocp built and every solve, along one run."""
    specs: list[dict] = []
    calls: list[Call] = []
    ids: dict[int, int] = {}
    init, solve = Ocp.__init__, Ocp.solve

    def rec_init(self, **kw):
        init(self, **kw)
        ids[id(self)] = len(specs)
        specs.append(kw)

    def rec_solve(self, xi, *, bound=math.inf, t=0, warm=None, deadline_ns=None):
        # simulate has no deadline (None): the replays below solve without one too
        sol = solve(self, xi, bound=bound, t=t, warm=warm, deadline_ns=deadline_ns)
        w = None if warm is None else np.array(warm, float)
        calls.append(
            Call(ids[id(self)], self.problem, np.array(xi, float), bound, t, w, sol.status)
        )
        return sol

    Ocp.__init__, Ocp.solve = rec_init, rec_solve
    try:
        simulate(sc.with_settings(scenario, {"run.ticks": ticks}))
    finally:
        Ocp.__init__, Ocp.solve = init, solve
    return specs, calls


@contextlib.contextmanager
def every_ocp(**changes) -> Iterator[None]:
    """Ocps built inside the block get ``changes`` (``method=...``, ``solver=...``)."""
    init = Ocp.__init__

    def patched(self, **kw):
        init(self, **{**kw, **changes})

    Ocp.__init__ = patched
    try:
        yield
    finally:
        Ocp.__init__ = init


def problem_order(name: str) -> tuple:
    if name.startswith("OCP-1"):
        return (0, name)
    if name.startswith("OCP-2_"):
        return (1, int(name.split("_")[1].split("-")[0]), name)
    return (2, name)


def median_ms(ns) -> float:
    return float(np.median(ns)) / 1e6 if len(ns) else math.nan


def mean_ms(ns) -> float:
    return float(np.mean(ns)) / 1e6 if len(ns) else math.nan


# --------------------------------------------------------------------------- replay


def replay(specs: list[dict], calls: list[Call], repeats: int) -> dict:
    """Every call solved again by every variant; times, statuses, solver names, inputs."""
    ocps: dict[tuple[str, int], Ocp] = {}
    for name, changes in VARIANTS.items():
        for k in sorted({c.key for c in calls}):
            ocps[(name, k)] = Ocp(**{**specs[k], **changes})
    out: dict[str, dict] = {
        name: {"ns": [], "status": [], "solver": [], "u": []} for name in VARIANTS
    }
    for c in calls:
        for name in VARIANTS:
            ocp = ocps[(name, c.key)]
            best = None
            for _ in range(1 if name == "ipopt" else repeats):
                t0 = time.perf_counter_ns()
                sol = ocp.solve(c.xi, bound=c.bound, t=c.t, warm=c.warm)
                ns = time.perf_counter_ns() - t0
                out[name]["ns"].append((c, ns))
                best = sol
            out[name]["status"].append(best.status)
            out[name]["solver"].append(best.solver)
            out[name]["u"].append(best.u.copy())
    out["_ocps"] = ocps
    return out


def by_status_table(calls: list[Call], rep: dict) -> dict:
    """The issue's table: per variant and status of that variant's solve, solves and times."""
    table: dict[str, dict] = {}
    for name in VARIANTS:
        status_of = {id(c): s for c, s in zip(calls, rep[name]["status"], strict=True)}
        groups: dict[str, list[int]] = defaultdict(list)
        for c, ns in rep[name]["ns"]:
            groups[status_of[id(c)].name].append(ns)
        table[name] = {
            st: {
                "solves": len(v) // (1 if name == "ipopt" else max(1, rep["_repeats"])),
                "median_ms": median_ms(v),
                "mean_ms": mean_ms(v),
                "total_ms_per_round": float(np.sum(v))
                / 1e6
                / (1 if name == "ipopt" else max(1, rep["_repeats"])),
            }
            for st, v in sorted(groups.items())
        }
    return table


def by_problem_table(calls: list[Call], rep: dict) -> dict:
    rows: dict[str, dict] = {}
    for prob in sorted({c.problem for c in calls}, key=problem_order):
        row: dict = {"calls": sum(c.problem == prob for c in calls)}
        row["infeasible"] = sum(
            c.problem == prob and s != SolveStatus.OPTIMAL
            for c, s in zip(calls, rep["ours"]["status"], strict=True)
        )
        for name in VARIANTS:
            ns = [n for c, n in rep[name]["ns"] if c.problem == prob]
            row[f"{name}_ms"] = median_ms(ns)
        row["ours_solvers"] = sorted(
            {s for c, s in zip(calls, rep["ours"]["solver"], strict=True) if c.problem == prob}
        )
        rows[prob] = row
    return rows


def agreement(calls: list[Call], rep: dict) -> dict:
    """Each variant against IPOPT: statuses that differ, largest |du| where both are optimal."""
    out = {}
    ref_s, ref_u = rep["ipopt"]["status"], rep["ipopt"]["u"]
    for name in ("ours", "general"):
        st, us = rep[name]["status"], rep[name]["u"]
        du = [
            float(np.abs(a - b).max())
            for a, b, s, r in zip(us, ref_u, st, ref_s, strict=True)
            if s == r == SolveStatus.OPTIMAL
        ]
        out[name] = {
            "status_differs": sum(a != b for a, b in zip(st, ref_s, strict=True)),
            "max_du_vs_ipopt": max(du, default=0.0),
            "ipopt_fallbacks": sum(s == "sqp+ipopt" for s in rep[name]["solver"]),
        }
    return out


def targets(calls: list[Call], rep: dict, problems: dict) -> dict:
    ours = rep["ours"]
    all_ns = [ns for _, ns in ours["ns"]]
    status_of = {id(c): s for c, s in zip(calls, ours["status"], strict=True)}
    infeasible = [ns for c, ns in ours["ns"] if status_of[id(c)] != SolveStatus.OPTIMAL]
    worst = max(problems.items(), key=lambda kv: kv[1]["ours_ms"])
    return {
        "median_every_problem": {
            "target_ms": TARGET_MEDIAN_MS,
            "worst_problem": worst[0],
            "worst_ms": worst[1]["ours_ms"],
            "met": bool(worst[1]["ours_ms"] <= TARGET_MEDIAN_MS),
        },
        "mean_all_solves": {
            "target_ms": TARGET_MEAN_MS,
            "ms": mean_ms(all_ns),
            "met": bool(mean_ms(all_ns) <= TARGET_MEAN_MS),
        },
        "infeasible_median": {
            "target_ms": TARGET_INFEASIBLE_MS,
            "solves": len(infeasible) // max(1, rep["_repeats"]),
            "ms": median_ms(infeasible),
            "met": bool(infeasible) and median_ms(infeasible) <= TARGET_INFEASIBLE_MS,
        },
    }


# --------------------------------------------------------------------------- QP plugins


def qp_plugins(specs: list[dict], calls: list[Call], rep: dict, repeats: int) -> dict:
    """CasADi's QP solvers on the condensed QP of each OCP-1 call, at our multiplier (the
    calls of the first OCP-1 that takes the condensed path: one shape per QP plugin)."""
    first = next(
        (c for c in calls if c.problem == "OCP-1" and rep["_ocps"][("ours", c.key)]._cq), None
    )
    if first is None:
        return {"skipped": "no OCP-1 takes the condensed path"} if calls else {}
    pc = [c for c in calls if c.key == first.key]
    cq = rep["_ocps"][("ours", first.key)]._cq
    N = cq.N
    res: dict[str, dict] = {}
    ours_ns = [ns for c, ns in rep["ours"]["ns"] if c.key == first.key]
    res["ours (whole solve)"] = {"median_ms": median_ms(ours_ns), "max_du": 0.0, "ok": len(pc)}
    problems = []
    for c in pc:
        tol = tolerance(c.bound)
        r = cq.solve_bound(c.xi, c.bound, tol)
        lam = r.multiplier if r.feasible and math.isfinite(r.multiplier) else 0.0
        Hm = cq.Q + 2.0 * lam * cq.M.T @ cq.M
        g = cq.F @ c.xi + 2.0 * lam * cq.M.T @ (cq.E @ c.xi)
        problems.append((0.5 * (Hm + Hm.T), g, r.u))
    for plugin, opts in QP_PLUGINS.items():
        try:
            with quiet_stdout():
                f = NumericFunction(  # the fast CasADi call the OCP uses
                    ca.conic(
                        f"cq_{plugin}",
                        plugin,
                        {"h": ca.Sparsity.dense(N, N), "a": ca.Sparsity(0, N)},
                        {**opts, "error_on_fail": False},
                    )
                )
        except RuntimeError as exc:
            res[plugin] = {"error": str(exc).strip().splitlines()[-1][:120]}
            continue
        times, du, ok = [], 0.0, 0
        with quiet_stdout():
            for Hm, g, u in problems:
                for _ in range(repeats):
                    t0 = time.perf_counter_ns()
                    out = f(h=Hm, g=g, lbx=cq.lo, ubx=cq.hi)
                    times.append(time.perf_counter_ns() - t0)
                ok += bool(f.stats().get("success", False))
                du = max(du, float(np.abs(out["x"] - u).max()))
        res[plugin] = {"median_ms": median_ms(times), "max_du": du, "ok": ok}
    return {"calls": len(pc), "solvers": res}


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


# --------------------------------------------------------------------------- processes


def export_tree(rev: str, dest: Path) -> str:
    """``git archive rev`` unpacked into ``dest``; returns the full commit id."""
    commit = subprocess.run(
        ["git", "rev-parse", "--verify", f"{rev}^{{commit}}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    blob = subprocess.run(["git", "archive", commit], cwd=ROOT, capture_output=True, check=True)
    with tarfile.open(fileobj=io.BytesIO(blob.stdout)) as tar:
        tar.extractall(dest, filter="data")
    return commit


def run_tree(
    tree: Path, args: list[str], env: dict[str, str] | None = None
) -> tuple[float, float, subprocess.CompletedProcess]:
    """``python -m ncs.cli ARGS`` with ``tree``'s packages first: (wall s, CPU s, process)."""
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "ncs.cli", *args],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(f"{tree}: ncs {' '.join(args)} failed: {proc.stderr[-500:]}")
    return wall, cpu, proc


def whole_process(base: Path, rounds: int, env: dict[str, str] | None = None) -> dict:
    cmd = ["simulate", "scenarios/paper.toml", "--ticks", "300"]  # no bar: stderr is a pipe
    run_tree(base, cmd, env)  # warm-up: page cache, first loads of the plugins, bytecode
    run_tree(ROOT, cmd, env)
    rows = []
    for _ in range(rounds):
        bw, bc, _ = run_tree(base, cmd, env)
        nw, nc, _ = run_tree(ROOT, cmd, env)
        rows.append({"base_s": bw, "base_cpu_s": bc, "new_s": nw, "new_cpu_s": nc})
    ratios = [r["base_s"] / r["new_s"] for r in rows]
    speedup = float(np.median(ratios))
    return {
        "command": "python -m ncs.cli " + " ".join(cmd),
        "rounds": rows,
        "base_s": float(np.median([r["base_s"] for r in rows])),
        "new_s": float(np.median([r["new_s"] for r in rows])),
        "base_cpu_s": float(np.median([r["base_cpu_s"] for r in rows])),
        "new_cpu_s": float(np.median([r["new_cpu_s"] for r in rows])),
        "ratios": ratios,
        "cpu_ratio": float(np.median([r["base_cpu_s"] / r["new_cpu_s"] for r in rows])),
        "speedup": speedup,
        "target": TARGET_PROCESS_SPEEDUP,
        # wall time alone swung from 1.2x to 4.6x between rounds on a loaded machine: the
        # target counts as met only when the CPU time (the process's own work) agrees
        "met": bool(
            speedup >= TARGET_PROCESS_SPEEDUP
            and np.median([r["base_cpu_s"] / r["new_cpu_s"] for r in rows])
            >= TARGET_PROCESS_SPEEDUP
        ),
    }


def time_simulate(scenario: sc.Scenario, ticks: int, repeats: int) -> dict:
    out = {}
    for name, changes in (
        ("ours", {}),
        ("ipopt", {"solver": "ipopt"}),
    ):
        walls = []
        with every_ocp(**changes):
            for _ in range(repeats):
                t0 = time.perf_counter_ns()
                simulate(sc.with_settings(scenario, {"run.ticks": ticks}))
                walls.append(time.perf_counter_ns() - t0)
        out[name] = median_ms(walls)
    return out


# --------------------------------------------------------------------------- CSV check


def read_csv(text: str) -> dict[tuple[str, int], tuple[list[float], str]]:
    rows = list(csv.reader(io.StringIO(text)))
    return {(r[0], int(r[1])): ([float(v) for v in r[2:-1] if v != ""], r[-1]) for r in rows[1:]}


def compare(a: dict, b: dict, ticks: int | None = None) -> dict:
    """Largest |difference| per loop of two CSVs (their common ticks) and statuses that differ."""
    worst: dict[str, float] = defaultdict(float)
    status = 0
    keys = [k for k in a if k in b and (ticks is None or k[1] < ticks)]
    for k in keys:
        (va, sa), (vb, sb) = a[k], b[k]
        status += sa != sb
        d = max((abs(x - y) for x, y in zip(va, vb, strict=True)), default=0.0)
        worst[k[0]] = max(worst[k[0]], d)
    return {"max_abs": max(worst.values(), default=0.0), "per_loop": dict(worst), "status": status}


def x1_after_transient(rows: dict, scenario: sc.Scenario) -> dict[str, float]:
    """The paper's figure: max |x1| for t >= M, per loop (x1 is the first state)."""
    worst: dict[str, float] = {lp.name: 0.0 for lp in scenario.loops}
    M = {lp.name: lp.M for lp in scenario.loops}
    for (name, t), (v, _) in rows.items():
        if t >= M[name]:
            worst[name] = max(worst[name], abs(v[0]))
    return worst


@contextlib.contextmanager
def oracle_solves() -> Iterator[None]:
    """Every Ocp built inside the block solves with IPOPT at tol 1e-14, without bound
    relaxation; homogeneous problems (linear, quadratic V, no box) on the scaled state
    ``xi / r`` with ``V(xi) = r^2``, bound ``/ r^2``, inputs ``* r`` back."""
    init, solve = Ocp.__init__, Ocp.solve
    saved = dict(nlp_mod.IPOPT_OPTS)

    def patched_init(self, **kw):
        init(self, **{**kw, "solver": "ipopt"})
        boxes = [kw.get(k) for k in ("u_min", "u_max")]
        free = all(b is None or not np.isfinite(np.asarray(b, float)).any() for b in boxes)
        lq = linear_quadratic(kw["g"], kw["V"], kw["n"], kw["m"])
        self._oracle_P = lq[2] if lq is not None and free and not self.state_bounds else None

    def scaled(self, xi, *, bound=math.inf, t=0, warm=None, deadline_ns=None):
        xi = np.asarray(xi, float)
        P = self._oracle_P
        r = math.sqrt(float(xi @ P @ xi)) if P is not None and np.isfinite(xi).all() else 0.0
        if r == 0.0:
            return solve(self, xi, bound=bound, t=t, warm=warm, deadline_ns=deadline_ns)
        w = None if warm is None else np.asarray(warm, float) / r
        sol = solve(self, xi / r, bound=bound / r**2, t=t, warm=w, deadline_ns=deadline_ns)
        object.__setattr__(sol, "u", sol.u * r)
        return sol

    nlp_mod.IPOPT_OPTS.update(ORACLE_IPOPT)
    Ocp.__init__, Ocp.solve = patched_init, scaled
    try:
        yield
    finally:
        Ocp.__init__, Ocp.solve = init, solve
        nlp_mod.IPOPT_OPTS.clear()
        nlp_mod.IPOPT_OPTS.update(saved)


def oracle_csv(path: Path, ticks: int) -> str:
    from ncs.analysis.table import write_csv

    scenario = sc.load(path)
    with oracle_solves():
        res = simulate(sc.with_settings(scenario, {"run.ticks": ticks}))
    buf = tempfile.NamedTemporaryFile("w+", suffix=".csv", delete=False)
    buf.close()
    try:
        write_csv(buf.name, [(r.index, name, r.state_columns()) for name, r in res.loops.items()])
        return Path(buf.name).read_text(encoding="utf-8")
    finally:
        os.unlink(buf.name)


def csv_check(base: Path, oracle_ticks: int) -> dict:
    out = {}
    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        rel = f"scenarios/{path.name}"
        scenario = sc.load(path)
        old = read_csv(run_tree(base, ["simulate", rel, "--csv", "-"])[2].stdout)
        new = read_csv(run_tree(ROOT, ["simulate", rel, "--csv", "-"])[2].stdout)
        T = min(oracle_ticks, scenario.run.ticks)
        ref = read_csv(oracle_csv(path, T))
        entry = {
            "ticks": scenario.run.ticks,
            "new_vs_base": compare(new, old),
            "oracle_ticks": T,
            "base_vs_oracle": compare(old, ref, T),
            "new_vs_oracle": compare(new, ref, T),
        }
        if path.name == "paper.toml":
            entry["x1_after_transient"] = {
                "base": x1_after_transient(old, scenario),
                "new": x1_after_transient(new, scenario),
            }
        out[path.name] = entry
    return out


# --------------------------------------------------------------------------- section


def run(args: argparse.Namespace) -> dict:
    if args.nonlinear:
        return {"nonlinear": nonlinear.run(args)}
    scenario = sc.load(args.scenario)
    repeats = max(1, args.repeats)
    specs, calls = collect(scenario, args.ticks)
    rep = replay(specs, calls, repeats)
    rep["_repeats"] = repeats
    problems = by_problem_table(calls, rep)
    result: dict = {
        "scenario": str(args.scenario),
        "ticks": args.ticks,
        "repeats": repeats,
        "casadi": ca.__version__,
        "calls": len(calls),
        "problems": problems,
        "by_status": by_status_table(calls, rep),
        "agreement": agreement(calls, rep),
        "targets": targets(calls, rep, problems),
        "simulate_in_process_ms": time_simulate(scenario, args.ticks, repeats),
        "qp_plugins": qp_plugins(specs, calls, rep, repeats),
    }
    if args.rounds > 0 or args.csv_check:
        with tempfile.TemporaryDirectory(prefix="ncs-baseline-") as tmp:
            try:
                commit = export_tree(args.baseline, Path(tmp))
            except (OSError, subprocess.CalledProcessError) as exc:
                result["baseline"] = {"skipped": f"cannot export {args.baseline}: {exc}"}
            else:
                result["baseline"] = {"revision": args.baseline, "commit": commit}
                if args.rounds > 0:
                    # as this shell runs it (PYTHONDONTWRITEBYTECODE=1 here: every run
                    # compiles its sources), and with a bytecode cache (outside the trees)
                    result["process"] = {
                        "environment as is": whole_process(Path(tmp), args.rounds),
                        "bytecode cached": whole_process(
                            Path(tmp),
                            args.rounds,
                            {
                                "PYTHONDONTWRITEBYTECODE": "",
                                "PYTHONPYCACHEPREFIX": str(Path(tmp) / ".pycache"),
                            },
                        ),
                    }
                if args.csv_check:
                    result["csv_check"] = csv_check(Path(tmp), args.oracle_ticks)
    return result


def report(r: dict) -> str:
    if "nonlinear" in r:
        return nonlinear.report(r["nonlinear"])
    lines = [
        f"solvers: {r['scenario']} (casadi {r['casadi']}), {r['calls']} OCP solves recorded "
        f"along {r['ticks']} ticks, {r['repeats']} repeats each (IPOPT once); medians [ms]",
        "",
        f"{'problem':<12} {'calls':>5} {'infeas':>6} | {'ours':>7} {'general':>7} "
        f"{'ipopt':>7} | ours solved by",
    ]
    for name, p in r["problems"].items():
        lines.append(
            f"{name:<12} {p['calls']:>5} {p['infeasible']:>6} | {p['ours_ms']:>7.3f} "
            f"{p['general_ms']:>7.3f} {p['ipopt_ms']:>7.2f} | " + ", ".join(p["ours_solvers"])
        )
    lines += ["", f"{'by status':<20} {'solves':>6} {'median':>8} {'mean':>8} {'total/run':>10}"]
    for name, rows in r["by_status"].items():
        for st, v in rows.items():
            lines.append(
                f"{name + ' ' + st:<32} {v['solves']:>6} {v['median_ms']:>8.3f} "
                f"{v['mean_ms']:>8.3f} {v['total_ms_per_round']:>10.1f}"
            )
    lines += ["", "against IPOPT (tol 1e-10): statuses differing, max |du| of optimal solves"]
    for name, v in r["agreement"].items():
        lines.append(
            f"  {name:<8} {v['status_differs']:>4} differ   max|du| {v['max_du_vs_ipopt']:.1e}   "
            f"IPOPT fallbacks {v['ipopt_fallbacks']}"
        )
    t = r["targets"]
    m, a, i = t["median_every_problem"], t["mean_all_solves"], t["infeasible_median"]
    verdict = {True: "met", False: "NOT met"}
    lines += [
        "",
        f"target median of every problem <= {m['target_ms']} ms: worst {m['worst_problem']} "
        f"{m['worst_ms']:.3f} ms -> {verdict[m['met']]}",
        f"target mean of all solves <= {a['target_ms']} ms: {a['ms']:.3f} ms -> "
        f"{verdict[a['met']]}",
        f"target infeasible decided <= {i['target_ms']} ms (median): {i['solves']} solves, "
        f"{i['ms']:.3f} ms -> {verdict[i['met']]}",
    ]
    s = r["simulate_in_process_ms"]
    lines.append(f"simulate in-process (median) [ms]: ours {s['ours']:.0f}, ipopt {s['ipopt']:.0f}")
    if "process" in r:
        first = next(iter(r["process"].values()))
        lines += [
            "",
            f"whole process, `{first['command']}`, baseline {r['baseline']['commit'][:10]}, "
            f"{len(first['rounds'])} rounds:",
        ]
        solves_s = sum(v["total_ms_per_round"] for v in r["by_status"]["ours"].values()) / 1e3
        for label, p in r["process"].items():
            ceiling = p["base_cpu_s"] / max(p["new_cpu_s"] - solves_s, 1e-9)
            lines += [
                f"  {label}: median wall {p['base_s']:.2f} s -> {p['new_s']:.2f} s, CPU "
                f"{p['base_cpu_s']:.2f} s -> {p['new_cpu_s']:.2f} s ({p['cpu_ratio']:.2f}x); "
                "wall ratio per round " + ", ".join(f"{x:.2f}" for x in p["ratios"]),
                f"    target >= {p['target']:.0f}x in wall and CPU time: {p['speedup']:.2f}x, "
                f"{p['cpu_ratio']:.2f}x -> {verdict[p['met']]}   (CPU ratio if our "
                f"{solves_s * 1e3:.0f} ms of solves took no time: {ceiling:.2f}x)",
            ]
    elif "baseline" in r and "skipped" in r["baseline"]:
        lines += ["", f"whole process: {r['baseline']['skipped']}"]
    qp = r.get("qp_plugins", {})
    if "solvers" in qp:
        lines += [
            "",
            f"condensed QP at our multiplier, OCP-1 ({qp['calls']} calls), one call per plugin:",
        ]
        for name, v in qp["solvers"].items():
            if "error" in v:
                lines.append(f"  {name:<20} not built: {v['error']}")
            else:
                lines.append(
                    f"  {name:<20} {v['median_ms']:>7.3f} ms   ok {v['ok']:>3}   "
                    f"max|du| vs ours {v['max_du']:.1e}"
                )
    if "csv_check" in r:
        lines += [
            "",
            "CSV check (ncs simulate --csv -), max |difference|: new vs baseline; both vs the "
            "oracle (first ticks)",
        ]
        for name, v in r["csv_check"].items():
            lines.append(
                f"  {name:<18} {v['new_vs_base']['max_abs']:.1e} ({v['new_vs_base']['status']} "
                f"status rows differ) | oracle {v['oracle_ticks']} ticks: base "
                f"{v['base_vs_oracle']['max_abs']:.1e}, new {v['new_vs_oracle']['max_abs']:.1e}"
            )
            for loop, d in v["new_vs_base"]["per_loop"].items():
                lines.append(
                    f"      {loop:<16} {d:.1e}   oracle: base "
                    f"{v['base_vs_oracle']['per_loop'].get(loop, 0.0):.1e}, new "
                    f"{v['new_vs_oracle']['per_loop'].get(loop, 0.0):.1e}"
                )
            if "x1_after_transient" in v:
                xa = v["x1_after_transient"]
                for loop in xa["base"]:
                    lines.append(
                        f"      max|x1| t>=M {loop:<16} base {xa['base'][loop]:.12f}  "
                        f"new {xa['new'][loop]:.12f}"
                    )
    return "\n".join(lines)
