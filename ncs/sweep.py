"""``ncs sweep``: which schedule period, which periodic access sequence keeps every loop stable?

Answered with runs, not guesses (issue 5). Two modes:

* **Period sweep** (``--period A..B``): for each period ``p`` the scenario's channel is re-made
  as round-robin over its loops with ``p`` slots (idle slots where ``p`` exceeds what the loops
  need), the block length ``M`` of every Algorithm 1 and 2 loop is set to ``p`` (unless
  ``--keep-M`` pins it) and the scenario is run.
* **Sequence search** (``--sequences --max-period K``): every periodic access sequence of
  length ``L..K`` over the scenario's ``L`` loops (one loop per slot, each loop at least once per
  period, up to rotation; pruned by :func:`access_sequences`' rule) becomes a slot table
  (``M = `` the sequence length for Algorithms 1 and 2); all are run and ranked by total cost.

Every point is a scenario TOML of its own (``DIR/<label>.toml``, written by
:func:`point_toml`), run exactly as ``ncs simulate DIR/<label>.toml`` would run it (or, with
``--bus``, by ``ncs run`` as separate processes), and recorded to ``DIR/<label>.mcap``.

Metrics of one loop in one run of ``T`` ticks (``V`` the loop's fs-CLF, ``p`` the period):

* ``certified``: ``controller_node.fsclf.is_fsclf(loop, p)``, i.e. ``V`` is a ``p``-step fs-CLF
  with the loop's rate ``c`` (spec §2: exact formula when it applies, else sampled evidence);
* ``solves`` / ``infeasible_solves``: controller solves, and those whose status is not optimal
  (the controller then used the plan's tail or the soft problem, spec §4);
* ``underruns``: ticks the plant applied its fallback input (empty buffer, spec §5);
* ``max_abs_x``: ``max |x_i(t)|`` over ``t >= transient`` (default ``T // 2``);
* ``cost``: ``sum_{t<T} V(x(t))`` (closed-loop cost);
* ``stable``: the criterion in :data:`CRITERION` (the number it uses is ``v_end_ratio``).

Maths in ``../shared/spec/fsclf-mpc.md`` §2-5. Library code logs; only ``cmd_sweep`` prints.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import logging
import math
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ncs.argtypes import nonneg_int, positive_int
from ncs.argtypes import ratio as ratio_arg
from schemas import scenario as sc
from schemas.errors import ConfigError, RunError

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

DEFAULT_SETTLE = 1e-3
CRITERION = (
    "stable = max V(x(t)) over the last period-aligned window of the run "
    "(ticks [(q-1)p, qp), q = T div p) <= {settle:g} * V(x(0)); "
    "infeasible solves do not enter the verdict"
)
MAX_NECKLACES = 200_000  # refuse sequence searches that would enumerate more words


# --------------------------------------------------------------------------- TOML


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.match(key) else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(e)}" for k, e in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(e, dict) for e in v)


def dump_toml(data: dict[str, Any]) -> str:
    """TOML text of ``data`` (what :mod:`tomllib` reads back to the same dict)."""
    out: list[str] = []

    def table(path: list[str], body: dict[str, Any], header: str | None) -> None:
        scalars = [(k, v) for k, v in body.items()
                   if not isinstance(v, dict) and not _is_table_array(v)]
        if header is not None:
            if out:
                out.append("")
            out.append(header)
        for k, v in scalars:
            out.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in body.items():
            sub = [*path, _toml_key(k)]
            if isinstance(v, dict):
                table(sub, v, f"[{'.'.join(sub)}]")
            elif _is_table_array(v):
                for e in v:
                    table(sub, e, f"[[{'.'.join(sub)}]]")

    table([], data, None)
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- points


@dataclass(frozen=True, slots=True, kw_only=True)
class Point:
    """One run of a sweep: a scenario TOML text and what it stands for."""

    label: str  # file stem: "p03", "seq-1-2-1-3"
    period: int
    sequence: tuple[str, ...] | None  # loop names per slot (sequence search), None: round-robin
    toml: str


def parse_period_range(text: str) -> tuple[int, int]:
    """``"A..B"`` (or ``"A"``) -> ``(A, B)``, ``1 <= A <= B``; ConfigError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:\.\.\s*(\d+)\s*)?", text or "")
    if not m:
        raise ConfigError(f"--period: expected A..B (e.g. 1..6) or a single period, got {text!r}")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) is not None else a
    if a < 1 or b < a:
        raise ConfigError(f"--period: expected 1 <= A <= B, got {a}..{b}")
    return a, b


def _names(loops: str | Sequence[str] | None) -> list[str]:
    if loops is None:
        return []
    if isinstance(loops, str):
        return [n.strip() for n in loops.split(",") if n.strip()]
    return list(loops)


def _pinned(scenario: sc.Scenario, keep_M: str | Sequence[str] | None) -> set[str]:
    """Loop names whose scenario ``M`` is kept: ``"all"``, else the names given."""
    if keep_M is None:
        return set()
    if keep_M == "all":
        return {lp.name for lp in scenario.loops}
    return {lp.name for lp in scenario.select(_names(keep_M))}


def point_toml(
    scenario: sc.Scenario,
    slots: Sequence[Sequence[str]],
    *,
    block_length: int,
    loops: Sequence[str] | None = None,
    keep_M: Iterable[str] = (),
    capacity: int | None = None,
    ticks: int | None = None,
    seed: int | None = None,
    note: str = "",
) -> str:
    """The scenario's TOML with the slot table ``slots`` (loop names) and ``M = block_length``.

    Only the selected ``loops`` (all when empty) are kept. Algorithm 1 and 2 loops not in
    ``keep_M`` get ``M = block_length``; everything else (models, impairments, bounds, N,
    algorithm 3 loops) is the scenario's. ``ticks``/``seed`` override ``[run]``.
    """
    data = tomllib.loads(scenario.text)
    pinned = set(keep_M)
    keep = {lp.name for lp in scenario.select(_names(loops))}
    run = dict(data.get("run", {}))
    run["ticks"] = ticks if ticks is not None else scenario.run.ticks
    if seed is not None:
        run["seed"] = seed
    channel = {k: v for k, v in data.get("channel", {}).items()
               if k in ("drop_probability", "delay_probability", "delay_ticks")}
    channel["schedule"] = "table"
    channel["capacity"] = capacity if capacity is not None else max(1, *map(len, slots))
    channel["slots"] = [list(s) for s in slots]
    out_loops = []
    for body in data["loops"]:
        if body.get("name") not in keep:
            continue
        body = dict(body)
        if body.get("algorithm") in (1, 2) and body["name"] not in pinned:
            body["M"] = block_length
        out_loops.append(body)
    out: dict[str, Any] = {"run": run, "channel": channel}
    if "models" in data:
        out["models"] = data["models"]
    out["loops"] = out_loops
    head = f"# generated by ncs sweep from {scenario.path}" + (f": {note}" if note else "") + "\n"
    return head + dump_toml(out)


def period_points(
    scenario: sc.Scenario,
    periods: Iterable[int],
    *,
    loops: Sequence[str] | None = None,
    keep_M: Iterable[str] = (),
    ticks: int | None = None,
    seed: int | None = None,
) -> list[Point]:
    """One point per period: round-robin over the selected loops with ``p`` slots (§5)."""
    chosen = scenario.select(_names(loops))
    cap = min(scenario.channel.capacity, len(chosen))
    need = -(-len(chosen) // cap)
    points = []
    for p in periods:
        if p < need:
            raise ConfigError(
                f"period {p}: round-robin over {len(chosen)} loops with capacity {cap} needs at "
                f"least {need} slots (start the range at {need})", source=scenario.path)
        slots = [[chosen[i].name for i in s] for s in sc.round_robin_slots(
            len(chosen), capacity=cap, period=p)]
        text = point_toml(scenario, slots, block_length=p, loops=loops, keep_M=keep_M,
                          capacity=cap, ticks=ticks, seed=seed,
                          note=f"round-robin, period {p}")
        points.append(Point(label=f"p{p:02d}", period=p, sequence=None, toml=text))
    return points


def sequence_label(seq: Sequence[int]) -> str:
    return "seq-" + "-".join(str(i + 1) for i in seq)


def sequence_points(
    scenario: sc.Scenario,
    sequences: Iterable[Sequence[int]],
    *,
    loops: Sequence[str] | None = None,
    keep_M: Iterable[str] = (),
    ticks: int | None = None,
    seed: int | None = None,
) -> list[Point]:
    """One point per access sequence (indices into the selected loops), one loop per slot."""
    chosen = scenario.select(_names(loops))
    points = []
    for seq in sequences:
        names = tuple(chosen[i].name for i in seq)
        text = point_toml(scenario, [[n] for n in names], block_length=len(seq), loops=loops,
                          keep_M=keep_M, capacity=1, ticks=ticks, seed=seed,
                          note="access sequence " + " ".join(names))
        points.append(Point(label=sequence_label(seq), period=len(seq), sequence=names,
                            toml=text))
    return points


# --------------------------------------------------------------------------- sequences


def canonical_rotation(seq: Sequence[int]) -> tuple[int, ...]:
    """The lexicographically least rotation of ``seq`` (its representative up to rotation)."""
    s = tuple(seq)
    return min((s[i:] + s[:i] for i in range(len(s))), default=())


def _necklaces(n: int, k: int) -> Iterator[tuple[int, ...]]:
    """Every necklace of length ``n`` over ``0..k-1`` as its least rotation, in lex order.

    Fredricksen-Kessler-Maiorana (Ruskey's recursive form); ``n % p == 0`` keeps periodic
    necklaces as well as the aperiodic (Lyndon) ones.
    """
    a = [0] * (n + 1)

    def gen(t: int, p: int) -> Iterator[tuple[int, ...]]:
        if t > n:
            if n % p == 0:
                yield tuple(a[1:])
            return
        a[t] = a[t - p]
        yield from gen(t + 1, p)
        for j in range(a[t - p] + 1, k):
            a[t] = j
            yield from gen(t + 1, t)

    if n >= 1 and k >= 1:
        yield from gen(1, 1)


def primitive(seq: Sequence[int]) -> bool:
    """Whether ``seq`` is not a repetition ``w w .. w`` of a shorter word."""
    n = len(seq)
    s = tuple(seq)
    return all(s != s[d:] + s[:d] for d in range(1, n) if n % d == 0)


def access_sequences(
    n_loops: int,
    max_len: int,
    *,
    min_len: int | None = None,
    once: Iterable[int] = (),
    primitive_only: bool = True,
) -> list[tuple[int, ...]]:
    """The periodic access sequences of one-loop slots over loops ``0..n_loops-1``.

    A sequence ``(s_0 .. s_{k-1})`` grants loop ``s_j`` the slot ``j`` of a period of ``k``
    ticks, repeated forever. Listed are all lengths ``k`` from ``min_len`` (default
    ``n_loops``) to ``max_len``, shortest first, each length in lexicographic order.

    *Every loop at least once per period*: each ``0..n_loops-1`` occurs in each sequence.

    *Rotation rule*: sequences that are rotations of each other are one periodic schedule
    (the same slot table started at another tick), so each class is listed once, as its
    lexicographically least rotation (:func:`canonical_rotation`): the run starts with the
    lowest-numbered loop it can. The list is complete: every sequence satisfying the rules
    below is a rotation of exactly one listed sequence.

    *Pruning rule* (stated, and both parts can be switched off):

    1. ``primitive_only``: a sequence that repeats a shorter one (``0 1 0 1`` = ``(0 1)`` twice)
       grants every loop exactly as its root does, so it is the same channel schedule; it is
       left out and the schedule is run once, at its root's length.
    2. ``once``: these loops appear exactly once per period. They are the loops that cannot use
       a second grant inside their block (Algorithm 1 with ``M`` = the period, whose grants
       inside a block stay unused, spec §5; Algorithm 2 on its exact, undisturbed model,
       where re-optimising reproduces the plan, spec §4): a second slot for them is an idle
       slot, and giving it to a loop that re-optimises is assumed not to hurt.

    Enumeration is by the FKM necklace algorithm (amortised constant time per necklace), the
    rules are applied as filters.
    """
    if n_loops < 1:
        raise ConfigError("sequence search needs at least one loop")
    lo = n_loops if min_len is None else max(min_len, n_loops)
    once = frozenset(once)
    if any(not 0 <= i < n_loops for i in once):
        raise ConfigError(f"once: loop indices must be in 0..{n_loops - 1}, got {sorted(once)}")
    est = sum(n_loops**k / k for k in range(lo, max_len + 1))
    if est > MAX_NECKLACES:
        raise ConfigError(
            f"sequence search over {n_loops} loops up to length {max_len} would enumerate about "
            f"{est:.3g} sequences (limit {MAX_NECKLACES}): lower --max-period")
    out = []
    everyone = set(range(n_loops))
    for k in range(lo, max_len + 1):
        for s in _necklaces(k, n_loops):
            if set(s) != everyone:
                continue
            if once and any(s.count(i) != 1 for i in once):
                continue
            if primitive_only and not primitive(s):
                continue
            out.append(s)
    return out


def once_loops(scenario: sc.Scenario, loops: Sequence[str] | None,
               keep_M: Iterable[str] = ()) -> list[int]:
    """Indices (among the selected loops) that pruning rule 2 of :func:`access_sequences` fixes.

    Algorithm 1 loops, and Algorithm 2 loops whose plant is their nominal model without
    disturbance or noise, both with ``M`` following the period (not in ``keep_M``).
    """
    out = []
    pinned = set(keep_M)
    for i, lp in enumerate(scenario.select(_names(loops))):
        if lp.name in pinned:
            continue
        exact = lp.plant == lp.model and not lp.plant.has_disturbance
        if lp.algorithm == 1 or (lp.algorithm == 2 and exact):
            out.append(i)
    return out


# --------------------------------------------------------------------------- metrics


@dataclass
class LoopMetrics:
    algorithm: int
    M: int
    certified: bool
    solves: int
    infeasible_solves: int
    underruns: int
    max_abs_x: float
    cost: float
    v0: float
    v_end: float
    v_end_ratio: float
    stable: bool

    @property
    def feasible_solves(self) -> int:
        return self.solves - self.infeasible_solves

    def to_json(self) -> dict[str, Any]:
        return {
            "algorithm": self.algorithm, "M": self.M, "certified": self.certified,
            "solves": self.solves, "feasible_solves": self.feasible_solves,
            "infeasible_solves": self.infeasible_solves, "underruns": self.underruns,
            "max_abs_x": self.max_abs_x, "cost": self.cost, "v0": self.v0,
            "v_end": self.v_end, "v_end_ratio": self.v_end_ratio, "stable": self.stable,
        }


def end_window(ticks: int, period: int) -> range:
    """The last period-aligned window ``[(q-1)p, qp)`` of a run, ``q = ticks // p``."""
    q = ticks // period
    return range((q - 1) * period, q * period) if q >= 1 else range(ticks)


def loop_metrics(
    states: Sequence[Any],
    *,
    solves: int,
    infeasible: int,
    underruns: int,
    period: int,
    certified: bool,
    algorithm: int,
    M: int,
    transient: int | None = None,
    settle: float = DEFAULT_SETTLE,
) -> LoopMetrics:
    """Metrics of one loop from its ``PlantState`` per tick (sorted by ``t``), see module doc."""
    T = len(states)
    if T == 0:
        raise RunError("a loop produced no plant states")
    t_tr = T // 2 if transient is None else min(transient, T - 1)
    v = [float(s.v) for s in states]
    max_x = max((abs(float(x)) for s in states[t_tr:] for x in s.x), default=0.0)
    v0 = v[0]
    v_end = max(v[t] for t in end_window(T, period))
    ratio = v_end / v0 if v0 > 0 else (0.0 if v_end == 0 else math.inf)
    return LoopMetrics(
        algorithm=algorithm, M=M, certified=certified, solves=solves,
        infeasible_solves=infeasible, underruns=underruns, max_abs_x=max_x, cost=math.fsum(v),
        v0=v0, v_end=v_end, v_end_ratio=ratio,
        stable=bool(math.isfinite(ratio) and ratio <= settle),
    )


@functools.lru_cache(maxsize=256)
def _certified(loop: sc.LoopSpec, period: int, samples: int, seed: int) -> bool:
    from controller_node.fsclf import is_fsclf

    return bool(is_fsclf(loop, period, samples=samples, seed=seed))


def certified(loop: sc.LoopSpec, period: int, *, samples: int = 64, seed: int = 0) -> bool:
    """``V`` of ``loop`` is a ``period``-step fs-CLF (cached per process; M, N, index ignored)."""
    return _certified(replace(loop, index=0, M=1, N=1), period, samples, seed)


# --------------------------------------------------------------------------- running


@dataclass(frozen=True, slots=True, kw_only=True)
class RunOptions:
    out_dir: str
    bus: bool = False
    solver: str = "sqp"
    transient: int | None = None
    settle: float = DEFAULT_SETTLE
    samples: int = 64
    record: bool = True
    bus_timeout_s: float | None = None  # --timeout of ncs run (its default when None)


@dataclass
class PointResult:
    point: Point
    loops: dict[str, LoopMetrics]
    wall_s: float
    files: dict[str, str] = field(default_factory=dict)

    @property
    def total_cost(self) -> float:
        return math.fsum(m.cost for m in self.loops.values())

    @property
    def stable(self) -> bool:
        return all(m.stable for m in self.loops.values())

    def to_json(self) -> dict[str, Any]:
        return {
            "label": self.point.label, "period": self.point.period,
            "sequence": list(self.point.sequence) if self.point.sequence else None,
            "total_cost": self.total_cost, "stable": self.stable,
            "loops": {k: m.to_json() for k, m in self.loops.items()},
            "files": self.files, "wall_s": self.wall_s,
        }


def _recording_writer():
    """``ncs.recording.simulation_writer`` if that module exists, else None (CSV instead)."""
    try:
        from ncs.recording import simulation_writer
    except ImportError:
        return None
    return simulation_writer


def run_point(point: Point, opts: RunOptions) -> PointResult:
    """Run one point (in this process, or with ``opts.bus`` by ``ncs run``) and measure it."""
    start = time.perf_counter()
    out = Path(opts.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    toml_path = out / f"{point.label}.toml"
    toml_path.write_text(point.toml, encoding="utf-8")
    scenario = sc.loads(point.toml, source=str(toml_path))
    for w in scenario.warnings:
        log.debug("%s", w)
    files = {"scenario": str(toml_path)}
    if opts.bus:
        per_loop = _run_bus(scenario, toml_path, out, point.label, opts, files)
    else:
        per_loop = _run_inprocess(scenario, out, point.label, opts, files)
    metrics = {}
    seed = scenario.run.seed
    for lp in scenario.loops:
        states, solves, infeasible, underruns = per_loop[lp.name]
        metrics[lp.name] = loop_metrics(
            states, solves=solves, infeasible=infeasible, underruns=underruns,
            period=point.period,
            certified=certified(lp, point.period, samples=opts.samples, seed=seed),
            algorithm=lp.algorithm, M=lp.M, transient=opts.transient, settle=opts.settle)
    return PointResult(point=point, loops=metrics, wall_s=time.perf_counter() - start,
                       files=files)


# What a pool worker is doing, so that SIGTERM (the parent stopping the pool after Ctrl-C) can
# stop it at once: the `ncs run` of a --bus point, the partial file of the point.
_worker_child: subprocess.Popen | None = None
_worker_partial: Path | None = None


def _track(*, partial: Path | None = None, child: subprocess.Popen | None = None) -> None:
    global _worker_partial, _worker_child
    _worker_partial, _worker_child = partial, child


def _partial(path: Path) -> Path:
    return path.with_name(path.name + ".part")


def _run_inprocess(scenario: sc.Scenario, out: Path, label: str, opts: RunOptions,
                   files: dict[str, str]) -> dict[str, tuple]:
    from ncs.simulate import simulate

    T = scenario.run.ticks
    writer = emit = None
    make_writer = _recording_writer() if opts.record else None
    if make_writer is not None:
        final = out / f"{label}.mcap"
        part = _partial(final)
        _track(partial=part)
        writer, emit = make_writer(part, scenario, ticks=T, run_id=run_id(label))
    try:
        res = simulate(scenario, ticks=T, emit=emit, solver=opts.solver, run_id=run_id(label))
    except BaseException:
        if writer is not None:
            writer.close()
            _partial(out / f"{label}.mcap").unlink(missing_ok=True)
        raise
    if writer is not None:
        writer.close()
        os.replace(part, final)
        _track()
        files["mcap"] = str(final)
    elif opts.record:
        from ncs.cli import write_csv

        final = out / f"{label}.csv"
        part = _partial(final)
        write_csv(str(part), scenario, [s for r in res.loops.values() for s in r.states])
        os.replace(part, final)
        files["csv"] = str(final)
    return {name: (r.states, r.solves, r.infeasible, r.underruns)
            for name, r in res.loops.items()}


def run_id(label: str) -> str:
    """The run id of a point's recording (its topics are ``ncs/<run id>/...``)."""
    return f"sweep-{label}"


def bus_command(toml_path: Path, mcap: Path, label: str,
                timeout_s: float | None = None) -> list[str]:
    """The ``ncs run`` command line of a ``--bus`` point."""
    cmd = [sys.executable, "-m", "ncs.cli", "run", str(toml_path), "--out", str(mcap),
           "--run-id", run_id(label), "--no-progress"]
    if timeout_s is not None:
        cmd += ["--timeout", str(timeout_s)]
    return cmd


def bus_available() -> bool:
    """Whether this installation has the multi-process ``ncs run`` (module ``ncs.launcher``)."""
    try:
        from ncs import launcher
    except ImportError:
        return False
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    launcher.register(sub)
    return "run" in sub.choices


def _run_bus(scenario: sc.Scenario, toml_path: Path, out: Path, label: str, opts: RunOptions,
             files: dict[str, str]) -> dict[str, tuple]:
    final = out / f"{label}.mcap"
    part = _partial(final)
    part.unlink(missing_ok=True)
    cmd = bus_command(toml_path, part, label, opts.bus_timeout_s)
    log.info("bus point %s: %s", label, " ".join(cmd))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)
    _track(partial=part, child=proc)
    try:
        stdout, stderr = proc.communicate()
    except BaseException:  # Ctrl-C (--jobs 1): let ncs run stop its processes
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        part.unlink(missing_ok=True)
        raise
    finally:
        _track()
    if proc.returncode != 0:
        part.unlink(missing_ok=True)
        tail = (stderr or stdout or "").strip().splitlines()[-5:]
        raise RunError(f"ncs run for {label} exited with {proc.returncode}: "
                       + " | ".join(tail))
    os.replace(part, final)
    files["mcap"] = str(final)
    return read_recording(final, scenario)


def read_recording(path: str | Path, scenario: sc.Scenario) -> dict[str, tuple]:
    """Per loop ``(states, solves, infeasible, underruns)`` from an MCAP of a run.

    States come from ``ncs/<run>/loop/<name>/state``, solves from the replies on
    ``ncs/<run>/loop/<name>/reply`` that carry solver stats (whatever the run id). A recording
    that misses a plant state or a reply (one per grant of the slot table) raises RunError:
    counts from an incomplete recording would be wrong without anyone noticing.
    """
    from ncs.mcapio import open_recording
    from schemas import keys
    from schemas.errors import ProtocolError
    from schemas.messages import InputSource, SolveStatus, decode

    names = {lp.name for lp in scenario.loops}
    states: dict[str, list] = {n: [] for n in names}
    replies: dict[str, list[int]] = {n: [] for n in names}
    solves = dict.fromkeys(names, 0)
    infeasible = dict.fromkeys(names, 0)
    rec = open_recording(path)
    for topic, schema, _t, data in rec.iter(log_time_order=False):
        try:
            _run, kind, loop = keys.parse(topic)
        except ProtocolError:
            continue
        if loop not in names or kind not in ("state", "reply"):
            continue
        msg = decode(schema, data)
        if kind == "state":
            states[loop].append(msg)
            continue
        replies[loop].append(msg.t)
        if msg.stats is not None:
            solves[loop] += 1
            infeasible[loop] += msg.stats.status != SolveStatus.OPTIMAL
    if rec.truncated:
        raise RunError(f"{path}: recording is truncated ({'; '.join(rec.warnings)})")
    fallback = (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD)
    T = scenario.run.ticks
    out = {}
    for lp in scenario.loops:
        n = lp.name
        st = sorted(states[n], key=lambda s: s.t)
        grants = [t for t in range(T) if lp.index in scenario.channel.granted(t)]
        if len(st) != T or len(replies[n]) != len(grants):
            lost_st = sorted(set(range(T)) - {s.t for s in st})
            lost_rep = sorted(set(grants) - set(replies[n]))
            raise RunError(
                f"{path}: the recording misses messages of loop {n!r}: {len(st)} of {T} plant "
                f"states (lost t = {lost_st[:10]}), {len(replies[n])} of {len(grants)} "
                f"controller replies, one per grant (lost t = {lost_rep[:10]})")
        out[n] = (st, solves[n], infeasible[n], sum(s.source in fallback for s in st))
    return out


def _ignore(signum, frame) -> None:  # pragma: no cover - runs in pool workers
    pass


def _stop_worker(signum, frame) -> None:  # pragma: no cover - runs in pool workers
    """Stop this worker now: no unwinding (a lock held by the interrupted code would hang it)."""
    child = _worker_child
    if child is not None and child.poll() is None:
        child.send_signal(signal.SIGINT)  # ncs run stops its processes and finalises the MCAP
        try:
            child.wait(timeout=30)
        except subprocess.TimeoutExpired:
            child.kill()
    if _worker_partial is not None:
        with contextlib.suppress(OSError):
            _worker_partial.unlink()
    os._exit(128 + signum)


def _worker_init() -> None:  # pragma: no cover - runs in pool workers
    # Ctrl-C is the parent's to handle. A caught (not ignored) signal is reset to the default
    # on exec, so an `ncs run` started from here still stops on Ctrl-C itself.
    signal.signal(signal.SIGINT, _ignore)
    signal.signal(signal.SIGTERM, _stop_worker)


def _pool_context():
    """Forkserver with the heavy imports preloaded: fast workers, no CasADi state forked."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["ncs.sweep", "ncs.simulate", "controller_node.fsclf"])
    return ctx


@dataclass
class Outcome:
    results: list[PointResult]  # finished points, in the order of the points given
    interrupted: bool = False
    failed: dict[str, str] = field(default_factory=dict)  # label -> error


def _pool_call(task: tuple[Point, RunOptions]) -> tuple[str, PointResult | None, str | None]:
    """One point in a pool worker: ``(label, result, None)`` or ``(label, None, error)``."""
    point, opts = task
    try:
        return point.label, run_point(point, opts), None
    except Exception as exc:  # reported by the parent; the other points go on
        return point.label, None, f"{type(exc).__name__}: {exc}"


def run_points(
    points: Sequence[Point],
    opts: RunOptions,
    *,
    jobs: int = 1,
    on_done: Callable[[PointResult | None], None] | None = None,
) -> Outcome:
    """Run ``points`` (in ``jobs`` worker processes when > 1); Ctrl-C keeps what finished.

    ``on_done`` is called after each point (None for a failed one). A KeyboardInterrupt
    raised while running (also from ``on_done``) drops what has not finished, stops the
    workers (``Pool.terminate``: each stops its point at once, a ``--bus`` point's ``ncs run``
    included) and returns the finished points with ``interrupted`` set.
    """
    done: dict[str, PointResult] = {}
    failed: dict[str, str] = {}
    interrupted = False
    order = {p.label: i for i, p in enumerate(points)}

    def finish(label: str, res: PointResult | None, err: str | None) -> None:
        if res is None:
            log.error("point %s failed: %s", label, err)
            failed[label] = err or "failed"
        else:
            done[label] = res
            log.info("point %s finished (%d of %d) in %.2f s", label,
                     len(done) + len(failed), len(points), res.wall_s)
        if on_done:
            on_done(res)

    if jobs <= 1:
        try:
            for p in points:
                try:
                    res = run_point(p, opts)
                except Exception as exc:
                    finish(p.label, None, f"{type(exc).__name__}: {exc}")
                    continue
                finish(p.label, res, None)
        except KeyboardInterrupt:
            interrupted = True
    else:
        pool = _pool_context().Pool(processes=jobs, initializer=_worker_init)
        try:
            # longest first (a point's run time grows with its period: M OCPs per loop),
            # so that no long point is left alone at the end
            tasks = [(p, opts) for p in sorted(points, key=lambda p: -p.period)]
            for label, res, err in pool.imap_unordered(_pool_call, tasks):
                finish(label, res, err)
            pool.close()
        except KeyboardInterrupt:
            interrupted = True
            pool.terminate()
        except BaseException:
            pool.terminate()
            raise
        finally:
            pool.join()
        if interrupted:
            _remove_partials(opts.out_dir)
    results = sorted(done.values(), key=lambda r: order[r.point.label])
    return Outcome(results=results, interrupted=interrupted, failed=failed)


def _remove_partials(out_dir: str) -> None:
    for f in Path(out_dir).glob("*.part"):
        f.unlink(missing_ok=True)


# --------------------------------------------------------------------------- reports


def criterion_text(settle: float) -> str:
    return CRITERION.format(settle=settle)


def ranking(results: Sequence[PointResult]) -> list[PointResult]:
    """Sequences by total cost, ties by length then sequence: deterministic for a seed."""
    return sorted(results, key=lambda r: (r.total_cost, r.point.period, r.point.label))


def best_per_length(results: Sequence[PointResult]) -> dict[int, tuple[PointResult, int]]:
    """Length -> (cheapest result, number of sequences of that length run)."""
    out: dict[int, tuple[PointResult, int]] = {}
    for r in ranking(results):
        k = r.point.period
        best, n = out.get(k, (r, 0))
        out[k] = (best, n + 1)
    return dict(sorted(out.items()))


def report_json(outcome: Outcome, *, mode: str, scenario: sc.Scenario, ticks: int, seed: int,
                settle: float, sequences_total: int | None = None) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "scenario": scenario.path, "mode": mode, "ticks": ticks, "seed": seed,
        "criterion": criterion_text(settle), "interrupted": outcome.interrupted,
        "failed": outcome.failed, "points": [r.to_json() for r in outcome.results],
    }
    if mode == "sequences":
        doc["sequences_total"] = sequences_total
        doc["ranking"] = [r.point.label for r in ranking(outcome.results)]
        doc["best_per_length"] = [
            {"period": k, "sequences_run": n, "label": b.point.label,
             "sequence": list(b.point.sequence or ()), "total_cost": b.total_cost,
             "stable": b.stable}
            for k, (b, n) in best_per_length(outcome.results).items()]
    return doc


def _g(x: float) -> str:
    return f"{x:.4g}"


def period_table(results: Sequence[PointResult], settle: float) -> str:
    """One row per period and loop."""
    head = (f"{'period':>6}  {'loop':<16} {'alg':>3} {'M':>3} {'cert':>4} {'feasible':>9} "
            f"{'underrun':>8} {'max|x| late':>11} {'cost':>11} {'V_end/V0':>9} {'stable':>6}")
    lines = [head, "-" * len(head)]
    for r in results:
        for i, (name, m) in enumerate(r.loops.items()):
            lines.append(
                f"{(str(r.point.period) if i == 0 else ''):>6}  {name:<16} {m.algorithm:>3} "
                f"{m.M:>3} {'yes' if m.certified else 'no':>4} "
                f"{f'{m.feasible_solves}/{m.solves}':>9} {m.underruns:>8} "
                f"{_g(m.max_abs_x):>11} {_g(m.cost):>11} {m.v_end_ratio:>9.2e} "
                f"{'yes' if m.stable else 'no':>6}")
    lines.append(f"criterion: {criterion_text(settle)}; max|x| late = max |x_i(t)| after the "
                 "transient (second half of the run unless --transient); cert = V is a "
                 "p-step fs-CLF (ncs certify)")
    return "\n".join(lines)


def _seq_text(r: PointResult, index: dict[str, int]) -> str:
    return " ".join(str(index[n] + 1) for n in (r.point.sequence or ()))


def sequence_table(results: Sequence[PointResult], loop_names: Sequence[str], settle: float,
                   *, top: int = 10) -> str:
    index = {n: i for i, n in enumerate(loop_names)}
    legend = ", ".join(f"{i + 1} = {n}" for i, n in enumerate(loop_names))
    per = "".join(f" {n[:12]:>12}" for n in loop_names)
    head = f"{'length':>6} {'run':>5}  {'best sequence':<24} {'total cost':>11}{per} {'stable':>6}"
    lines = ["best access sequence per length (" + legend + ")", head, "-" * len(head)]
    for k, (b, n) in best_per_length(results).items():
        costs = "".join(f" {_g(b.loops[nm].cost):>12}" for nm in loop_names)
        lines.append(f"{k:>6} {n:>5}  {_seq_text(b, index):<24} {_g(b.total_cost):>11}{costs} "
                     f"{'yes' if b.stable else 'no':>6}")
    ranked = ranking(results)
    lines += ["", f"ranking by total cost (top {min(top, len(ranked))} of {len(ranked)})",
              f"{'rank':>4} {'length':>6}  {'sequence':<24} {'total cost':>11} {'stable':>6} "
              f"{'all certified':>13}"]
    for i, r in enumerate(ranked[:top]):
        cert = all(m.certified for m in r.loops.values())
        lines.append(f"{i + 1:>4} {r.point.period:>6}  {_seq_text(r, index):<24} "
                     f"{_g(r.total_cost):>11} {'yes' if r.stable else 'no':>6} "
                     f"{'yes' if cert else 'no':>13}")
    lines.append(f"criterion: {criterion_text(settle)}")
    return "\n".join(lines)


def plot_png(path: str | Path, results: Sequence[PointResult], *, mode: str,
             title: str) -> None:
    """Summary figure: cost and late deviation against the period (Agg, no display)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_c, ax_x = fig.subplots(2, 1, sharex=True)
    names = list(results[0].loops) if results else []
    if mode == "period":
        for name in names:
            ps = [r.point.period for r in results]
            cost = [r.loops[name].cost for r in results]
            dev = [r.loops[name].max_abs_x for r in results]
            (line,) = ax_c.plot(ps, cost, "-", label=name)
            ax_x.plot(ps, dev, "-", color=line.get_color())
            for r, c, d in zip(results, cost, dev, strict=True):
                mk = "o" if r.loops[name].stable else "x"
                ax_c.plot([r.point.period], [c], mk, color=line.get_color())
                ax_x.plot([r.point.period], [d], mk, color=line.get_color())
        ax_c.set_ylabel("closed-loop cost  sum V(x(t))")
        ax_x.set_ylabel("max |x| after the transient")
        ax_c.set_title(title + "   (o stable, x unstable)")
    else:
        ks = [r.point.period for r in results]
        ax_c.plot(ks, [r.total_cost for r in results], ".", color="0.6", label="all sequences")
        best = best_per_length(results)
        bk = list(best)
        ax_c.plot(bk, [best[k][0].total_cost for k in bk], "o-", label="best per length")
        for name in names:
            ax_x.plot(bk, [best[k][0].loops[name].max_abs_x for k in bk], "o-", label=name)
        ax_c.set_ylabel("total closed-loop cost")
        ax_x.set_ylabel("max |x| after the transient\n(best sequence per length)")
        ax_c.set_title(title)
    for ax in (ax_c, ax_x):
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small")
    ax_x.set_xlabel("period (ticks)" if mode == "period" else "sequence length (ticks)")
    fig.savefig(str(path), dpi=110)


# --------------------------------------------------------------------------- CLI


HELP = """\
Runs, not guesses: which schedule period (or periodic access sequence) keeps every loop stable,
at what cost. Each point is written as DIR/<label>.toml (re-run it with `ncs simulate`), run, and
recorded to DIR/<label>.mcap; DIR/sweep.png plots cost and deviation against the period.

--period A..B: the channel becomes round-robin over the loops with p slots (idle slots where p
exceeds what the loops need, capacity as in the scenario); M of every Algorithm 1 and 2 loop
follows the period (M = p) unless --keep-M pins it (--keep-M all, or --keep-M a,b: the scenario's
M for those loops). Algorithm 3 loops keep their N.

--sequences --max-period K: every access sequence of lengths L..K over the L loops (one loop per
slot, each loop at least once, up to rotation), M = the length; ranked by total cost. Pruning
(--no-prune switches it off): (1) a sequence that repeats a shorter one is the same schedule and
runs once, at its root length; (2) Algorithm 1 loops and Algorithm 2 loops on their exact,
undisturbed model (with M following the period) appear exactly once per period, since a second
grant inside their block stays unused.

Stable verdict: max V over the last period-aligned window of the run <= SETTLE * V(x(0))
(--settle, default 1e-3); infeasible solves do not enter it. Ctrl-C keeps the finished points,
prints their table and exits 130."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sweep", help="sweep schedule periods or search periodic access sequences",
        description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", type=Path, help="scenario TOML file")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--period", metavar="A..B", help="sweep the round-robin period from A to B")
    what.add_argument("--sequences", action="store_true",
                      help="search periodic access sequences (with --max-period)")
    p.add_argument("--max-period", type=positive_int, metavar="K",
                   help="longest access sequence (with --sequences)")
    p.add_argument("--min-period", type=positive_int, metavar="K",
                   help="shortest access sequence (default: the number of loops)")
    p.add_argument("--no-prune", action="store_true",
                   help="sequence search without the pruning rules (complete up to rotation)")
    p.add_argument("--top", type=positive_int, default=10,
                   help="rows of the sequence ranking to print (10)")
    p.add_argument("--loops", help="comma-separated loop names to keep (default: all)")
    p.add_argument("--keep-M", default=None, metavar="LOOPS",
                   help="pin M to the scenario's value for the comma-separated loops, or 'all' "
                   "(default: M of every Algorithm 1 and 2 loop follows the period)")
    p.add_argument("--jobs", type=positive_int, default=1, metavar="K",
                   help="run K points in parallel processes (1)")
    p.add_argument("--bus", action="store_true",
                   help="run every point as a real multi-process run (`ncs run`) instead of "
                   "in-process")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="output directory (default: runs/sweep-<scenario name>)")
    p.add_argument("--json", action="store_true", help="print a JSON object instead of tables")
    p.add_argument("--ticks", type=positive_int, help="ticks per run (default: [run] ticks)")
    p.add_argument("--seed", type=nonneg_int, help="seed of every run (default: [run] seed)")
    p.add_argument("--settle", type=ratio_arg, default=DEFAULT_SETTLE,
                   help=f"stable if V at the end <= SETTLE * V(x0) ({DEFAULT_SETTLE:g})")
    p.add_argument("--transient", type=nonneg_int, metavar="TICKS",
                   help="ticks of transient left out of max|x| (default: half the run)")
    p.add_argument("--samples", type=positive_int, default=64,
                   help="sampled states for certification when no exact formula applies (64)")
    p.add_argument("--solver", choices=("sqp", "ipopt"), default="sqp", help="NLP solver (sqp)")
    p.add_argument("--no-record", action="store_true", help="no MCAP (or CSV) per point")
    p.add_argument("--no-plot", action="store_true", help="no summary PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from ncs.cli import load_scenario

    scenario = load_scenario(args.scenario, args.loops)
    loops = _names(args.loops)
    keep_M = _pinned(scenario, args.keep_M)
    chosen = scenario.select(loops)
    ticks = args.ticks or scenario.run.ticks
    seed = scenario.run.seed if args.seed is None else args.seed
    out_dir = args.out or Path("runs") / f"sweep-{Path(scenario.path).stem}"
    total = None
    if args.sequences:
        if args.max_period is None:
            raise ConfigError("--sequences needs --max-period K")
        mode = "sequences"
        once = [] if args.no_prune else once_loops(scenario, loops, keep_M)
        seqs = access_sequences(len(chosen), args.max_period, min_len=args.min_period,
                                once=once, primitive_only=not args.no_prune)
        total = len(seqs)
        if not seqs:
            raise ConfigError(f"no access sequence of length <= {args.max_period} grants all "
                              f"{len(chosen)} loops")
        points = sequence_points(scenario, seqs, loops=loops, keep_M=keep_M, ticks=ticks,
                                 seed=seed)
    else:
        if args.max_period is not None or args.min_period is not None or args.no_prune:
            raise ConfigError("--max-period, --min-period and --no-prune go with --sequences")
        mode = "period"
        a, b = parse_period_range(args.period)
        points = period_points(scenario, range(a, b + 1), loops=loops, keep_M=keep_M,
                               ticks=ticks, seed=seed)
    if args.bus and not bus_available():
        raise ConfigError("--bus needs the multi-process launcher `ncs run`, which this "
                          "installation does not have")
    opts = RunOptions(out_dir=str(out_dir), bus=args.bus, solver=args.solver,
                      transient=args.transient, settle=args.settle, samples=args.samples,
                      record=not args.no_record)
    if not args.no_record and not args.bus and _recording_writer() is None:
        log.warning("ncs.recording is not available: writing one CSV per point instead of MCAP")
    bar = None
    if not args.no_progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(points), desc=f"sweep ({args.jobs} job{'s' * (args.jobs > 1)})",
                   unit="point", file=sys.stderr)
    started = time.perf_counter()
    try:
        outcome = run_points(points, opts, jobs=args.jobs,
                             on_done=(lambda r: bar.update(1)) if bar else None)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - started
    names = [lp.name for lp in chosen]
    title = f"{Path(scenario.path).name}: {ticks} ticks, seed {seed}"
    png = None
    if outcome.results and not args.no_plot:
        png = Path(out_dir) / "sweep.png"
        try:
            plot_png(png, outcome.results, mode=mode, title=title)
        except KeyboardInterrupt:
            png = None
            outcome.interrupted = True
    if args.json:
        doc = report_json(outcome, mode=mode, scenario=scenario, ticks=ticks, seed=seed,
                          settle=args.settle, sequences_total=total)
        doc["png"] = str(png) if png else None
        doc["wall_s"] = wall
        print(json.dumps(doc, indent=2))
    else:
        print(f"{title}; {len(outcome.results)} of {len(points)} points in {wall:.1f} s "
              f"({'bus' if args.bus else 'in-process'}, {args.jobs} job"
              f"{'s' * (args.jobs > 1)}); files in {out_dir}")
        if outcome.results:
            print(period_table(outcome.results, args.settle) if mode == "period" else
                  sequence_table(outcome.results, names, args.settle, top=args.top))
        if png:
            print(f"summary plot {png}")
        for label, err in outcome.failed.items():
            print(f"point {label} failed: {err}")
    sys.stdout.flush()
    if outcome.interrupted:
        print(f"ncs sweep: interrupted: {len(outcome.results)} of {len(points)} points finished",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_FAILED if outcome.failed else EXIT_OK
