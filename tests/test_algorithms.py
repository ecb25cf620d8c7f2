"""Closed-loop properties of Algorithms 1-3 (../shared/spec/fsclf-mpc.md §4-§6), real solves.

Every number asserted here was measured first (see the comment at each bound);
the bounds leave a margin for solver tolerance, not for a different behaviour.
Simulations are run once per module (``paper`` fixtures) and shared.
"""

from __future__ import annotations

import csv
import io
import json
import math
import subprocess
import sys
import tomllib
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from controller_node.ocp import Ocp
from ncs.inprocess import SimResult, simulate
from schemas import scenario as sc
from schemas.messages import (
    ChannelEvent,
    ChannelEventKind,
    ControllerReply,
    InputSource,
    ReplyKind,
    SolveStatus,
    decode,
    encode,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
ROUND_ROBIN = ROOT / "scenarios" / "round-robin.toml"

# The reference example of spec §6, written out again so that the checks below do not
# reuse the code under test.
A_REF = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.5]])
B_REF = np.array([[0.0], [0.0], [1.0]])
P_REF = np.array([[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]])
M_REF = 6


def disturbance(t: int) -> np.ndarray:
    """The perturbed plant's additive term on ``x1+`` (spec §6), at tick ``t``."""
    return np.array([0.1 * math.sin(t / 4.0), 0.0, 0.0])


@dataclass
class Run:
    result: SimResult
    replies: dict[int, list[ControllerReply]]  # loop index -> replies in tick order
    events: list[ChannelEvent]

    def loop_index(self, name: str) -> int:
        return self.result.scenario.loop(name).index

    def states(self, name: str):
        return self.result.loops[name].states

    def x(self, name: str) -> np.ndarray:
        return np.array([s.x for s in self.states(name)])

    def u(self, name: str) -> np.ndarray:
        return np.array([s.u for s in self.states(name)])

    def sequences(self, name: str) -> list[ControllerReply]:
        return [r for r in self.replies[self.loop_index(name)] if r.kind == ReplyKind.SEQUENCE]


def run(scenario: sc.Scenario, **kw) -> Run:
    replies: dict[int, list[ControllerReply]] = {lp.index: [] for lp in scenario.loops}
    events: list[ChannelEvent] = []

    def emit(key: str, msg: object) -> None:
        if isinstance(msg, ControllerReply):
            replies[msg.loop].append(msg)
        elif isinstance(msg, ChannelEvent):
            events.append(msg)

    return Run(simulate(scenario, emit=emit, **kw), replies, events)


@pytest.fixture(scope="module")
def paper() -> Run:
    return run(sc.load(PAPER))


@pytest.fixture(scope="module")
def paper_ipopt() -> Run:
    return run(sc.load(PAPER), solver="ipopt")


def max_abs_x1_after_transient(r: Run, name: str) -> float:
    return float(np.abs(r.x(name)[M_REF:, 0]).max())


def input_roughness(r: Run, name: str) -> float:
    """Sum of squared input differences over the ticks after the transient (t >= M)."""
    return float(np.sum(np.diff(r.u(name)[M_REF:], axis=0) ** 2))


def ncs_command() -> list[str]:
    script = Path(sys.executable).with_name("ncs")
    return [str(script)] if script.exists() else [sys.executable, "-m", "ncs.cli"]


# ------------------------------------------------------------------ Algorithms 1 and 2, nominal


def test_nominal_alg1_and_alg2_give_the_same_trajectory(paper):
    """Principle of optimality: the OCP-1 plan's tail solves OCP-2_h (measured 1.1e-13 with
    the condensed path's exact solves, 4.1e-8 with SQP's)."""
    x1, x2 = paper.x("alg1-nominal"), paper.x("alg2-nominal")
    assert x1.shape == x2.shape == (60, 3)
    np.testing.assert_allclose(x2, x1, rtol=0, atol=1e-10)
    np.testing.assert_allclose(paper.u("alg2-nominal"), paper.u("alg1-nominal"), rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["alg1-nominal", "alg2-nominal"])
def test_nominal_alg1_and_alg2_converge(paper, name):
    states = paper.states(name)
    assert states[0].v == pytest.approx(3.0)  # V(-1, 1, 1)
    assert states[-1].v < 1e-10  # measured 3.9e-14
    # the contraction holds block by block: V(x(kM + M)) <= c V(x(kM))
    v = np.array([s.v for s in states])
    blocks = v[::M_REF]
    assert np.all(blocks[1:] <= 0.9 * blocks[:-1] + 1e-12)


def test_alg1_sends_one_sequence_per_block_and_leaves_other_grants_unused(paper):
    """Schedule "all": 60 grants, 10 block starts with an M-step sequence, 50 unused grants."""
    i = paper.loop_index("alg1-nominal")
    replies = paper.replies[i]
    assert len(replies) == 60
    seqs = [r for r in replies if r.kind == ReplyKind.SEQUENCE]
    assert [r.t for r in seqs] == list(range(0, 60, M_REF))
    assert all(r.sequence.steps == M_REF and r.stats.problem == "OCP-1" for r in seqs)
    assert sum(r.kind == ReplyKind.UNUSED_GRANT for r in replies) == 50
    # the reply says it; the channel no longer adds an event for each unused grant


# ------------------------------------------------------------------ under the perturbation


def test_alg2_shrinks_the_deviation_of_x1_after_the_transient(paper):
    """Spec §6: re-optimising clearly beats Algorithm 1 (measured 0.386 vs 0.589, ratio 0.66)."""
    a1 = max_abs_x1_after_transient(paper, "alg1-perturbed")
    a2 = max_abs_x1_after_transient(paper, "alg2-perturbed")
    assert a2 < 0.8 * a1


def test_infeasible_ocp2_is_reported_as_tail_and_the_run_goes_on(paper):
    states = paper.states("alg2-perturbed")
    assert [s.t for s in states] == list(range(60))  # no tick missing
    bad = [s.t for s in states if s.seq_status == SolveStatus.INFEASIBLE_TAIL]
    assert bad  # measured: t = 23, 34, 35, 46, 47, 58, 59
    assert paper.result.loops["alg2-perturbed"].infeasible == len(bad)
    # never at a block start: OCP-1 is feasible there, V being a 3-step fs-CLF and U = R
    steps_left = [M_REF - t % M_REF for t in bad]
    assert all(h < M_REF for h in steps_left)
    # "most often for small h" (measured: all have h <= 2)
    assert sum(h <= 2 for h in steps_left) > len(steps_left) / 2

    seqs = {r.t: r for r in paper.sequences("alg2-perturbed")}
    assert sorted(seqs) == list(range(60))  # Algorithm 2 answers every grant
    for t in bad:
        reply = seqs[t]
        assert reply.stats is not None and reply.stats.status == SolveStatus.INFEASIBLE_TAIL
        assert reply.stats.slack < 0  # the failed solve's contraction violation is reported
        assert reply.sequence.status == SolveStatus.INFEASIBLE_TAIL
        # the fallback is the not yet applied tail of the last accepted plan
        t_acc = max(k for k, r in seqs.items() if k < t and r.stats.status == SolveStatus.OPTIMAL)
        plan = np.array(seqs[t_acc].sequence.u).reshape(-1, 1)
        np.testing.assert_array_equal(np.array(reply.sequence.u).reshape(-1, 1), plan[t - t_acc :])
        assert states[t].u == tuple(plan[t - t_acc])
    # the controller goes on re-optimising after every failure
    assert all(
        seqs[t + 1].stats.status == SolveStatus.OPTIMAL
        for t in bad
        if t + 1 < 60 and t + 1 not in bad
    )


def soft_variant(tmp_path: Path) -> Path:
    """paper.toml reduced to the alg2-perturbed loop, with ``infeasible = "soft"``."""
    text = PAPER.read_text(encoding="utf-8")
    head, *loops = text.split("[[loops]]")
    (body,) = [b for b in loops if 'name = "alg2-perturbed"' in b]
    path = tmp_path / "paper-soft.toml"
    path.write_text(f'{head}[[loops]]{body.rstrip()}\ninfeasible = "soft"\n', encoding="utf-8")
    return path


def test_soft_contraction_reports_infeasible_soft(tmp_path):
    scenario = sc.load(soft_variant(tmp_path))
    assert [lp.infeasible for lp in scenario.loops] == ["soft"]
    r = run(scenario)
    states = r.states("alg2-perturbed")
    assert [s.t for s in states] == list(range(60))
    statuses = Counter(SolveStatus(s.seq_status) for s in states)
    assert statuses[SolveStatus.INFEASIBLE_TAIL] == 0
    assert statuses[SolveStatus.INFEASIBLE_SOFT] > 0  # measured 7, at the same ticks as tail
    soft = [
        x for x in r.sequences("alg2-perturbed") if x.stats.status == SolveStatus.INFEASIBLE_SOFT
    ]
    assert len(soft) == statuses[SolveStatus.INFEASIBLE_SOFT]
    for x in soft:
        assert x.sequence.status == SolveStatus.INFEASIBLE_SOFT
        assert x.stats.slack < 0  # the violation of the softened constraint is visible
        assert x.sequence.steps == M_REF - x.t % M_REF  # a fresh soft plan, not a tail


# ------------------------------------------------------------------ Algorithm 3


def test_alg3_nominal_converges(paper):
    assert paper.states("alg3-nominal")[-1].v < 1e-10  # measured 3.3e-17


def test_alg3_perturbed_is_comparable_to_alg2(paper):
    """Criterion: max |x1| after the transient within a factor 2 of Algorithm 2's.

    Measured 0.363 (Algorithm 3) vs 0.386 (Algorithm 2), ratio 0.94.
    """
    a2 = max_abs_x1_after_transient(paper, "alg2-perturbed")
    a3 = max_abs_x1_after_transient(paper, "alg3-perturbed")
    assert 0.5 * a2 <= a3 <= 2.0 * a2


def test_alg3_perturbed_is_smoother_than_the_contractive_algorithms(paper):
    """Sum of squared input differences for t >= M.

    Measured 0.0033 (Algorithm 3) vs 1.25 (Algorithm 2) and 3.07 (Algorithm 1).
    Over the whole run the first inputs dominate (63.4 vs 65.2 and 66.9): not asserted.
    """
    r3 = input_roughness(paper, "alg3-perturbed")
    assert r3 < 0.1 * input_roughness(paper, "alg2-perturbed")
    assert r3 < 0.1 * input_roughness(paper, "alg1-perturbed")


# ------------------------------------------------------------------ round robin over 3 loops


def test_round_robin_alg1_one_sequence_per_block_and_no_underrun():
    scenario = sc.load(ROUND_ROBIN)
    L = len(scenario.loops)
    assert L == 3 and all(lp.algorithm == 1 and lp.M == L for lp in scenario.loops)
    # schedule arithmetic: slot t mod 3 grants loop t mod 3 only, so loop i is granted at
    # t = i, i + 3, ...: every grant is at t_block + M, a block start; none inside a block
    assert scenario.channel.slots == ((0,), (1,), (2,))
    r = run(scenario)
    assert not [rp for rps in r.replies.values() for rp in rps if rp.kind == ReplyKind.UNUSED_GRANT]
    for lp in scenario.loops:
        replies = r.replies[lp.index]
        assert [x.t for x in replies] == list(range(lp.index, 60, L))
        assert all(x.kind == ReplyKind.SEQUENCE and x.sequence.steps == lp.M for x in replies)
        assert all(x.stats.status == SolveStatus.OPTIMAL for x in replies)
        states = r.states(lp.name)
        fallback = [
            s.t
            for s in states
            if s.source in (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD)
        ]
        assert fallback == list(range(lp.index))  # only before the loop's first grant
        assert r.result.loops[lp.name].underruns == lp.index
        assert states[-1].v < 1e-6  # measured <= 5.4e-9


# ------------------------------------------------------------------ fast solver vs IPOPT


def test_sqp_and_ipopt_give_the_same_trajectories(paper, paper_ipopt):
    """Measured max |x_sqp - x_ipopt|: 4.2e-6 (alg2-perturbed), <= 4.1e-8 on the other loops."""
    worst = {}
    for name in paper.result.loops:
        worst[name] = float(np.abs(paper.x(name) - paper_ipopt.x(name)).max())
        np.testing.assert_allclose(paper.u(name), paper_ipopt.u(name), rtol=0, atol=5e-5)
    assert max(worst.values()) < 1e-5, worst
    assert [s.seq_status for s in paper.states("alg2-perturbed")] == [
        s.seq_status for s in paper_ipopt.states("alg2-perturbed")
    ]


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.stem)
def test_no_shipped_scenario_solves_with_ipopt(path, monkeypatch):
    """Linear loops solve on the condensed path, nonlinear ones by SQP (and its phase-1);
    no OCP so much as builds an IPOPT solver (first 150 ticks of each scenario)."""
    built: list[Ocp] = []
    used: Counter = Counter()
    init, solve = Ocp.__init__, Ocp.solve

    def recording_init(self, **kw):
        init(self, **kw)
        built.append(self)

    def recording_solve(self, *args, **kw):
        sol = solve(self, *args, **kw)
        used[(self.path, sol.solver)] += 1
        return sol

    monkeypatch.setattr(Ocp, "__init__", recording_init)
    monkeypatch.setattr(Ocp, "solve", recording_solve)
    scenario = sc.load(path)
    simulate(sc.with_settings(scenario, {"run.ticks": min(150, scenario.run.ticks)}))
    assert used
    allowed = {("qcqp", "qcqp"), ("qcqp", "qcqp-phase1"), ("nlp", "sqp"), ("nlp", "sqp-phase1")}
    assert set(used) <= allowed, used
    linear = {lp.name for lp in scenario.loops if lp.model.is_linear}
    assert sum(n for (p, _), n in used.items() if p == "qcqp") > 0 or not linear
    assert not [o.problem for o in built if "ipopt" in o.built_solvers()]


# ------------------------------------------------------------------ command line


def test_simulate_csv_matches_the_dynamics_and_V():
    proc = subprocess.run(
        [*ncs_command(), "simulate", str(PAPER), "--csv", "-"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    rows = list(csv.reader(io.StringIO(proc.stdout)))
    assert rows[0] == ["loop", "t", "x0", "x1", "x2", "u0", "V", "status"]
    body = rows[1:]
    assert len(body) == 6 * 60
    with PAPER.open("rb") as fh:
        perturbed = {
            lp["name"]: lp.get("plant") == "reference-perturbed" for lp in tomllib.load(fh)["loops"]
        }
    assert len(perturbed) == 6 and sum(perturbed.values()) == 3
    by_loop: dict[str, list] = {}
    for row in body:
        assert len(row) == 8
        by_loop.setdefault(row[0], []).append(
            (
                int(row[1]),
                np.array([float(v) for v in row[2:5]]),
                float(row[5]),
                float(row[6]),
                row[7],
            )
        )
    assert set(by_loop) == set(perturbed)
    for name, recs in by_loop.items():
        assert [t for t, *_ in recs] == list(range(60))
        for _t, x, u, v, status in recs:
            assert np.isfinite(x).all() and math.isfinite(u) and math.isfinite(v)
            assert v == pytest.approx(x @ P_REF @ x, rel=1e-12, abs=1e-15)
            assert status in {"optimal", "buffer", "infeasible_tail"}
        for (t, x, u, *_), (_, x_next, *_) in zip(recs, recs[1:], strict=False):
            want = A_REF @ x + B_REF[:, 0] * u + (disturbance(t) if perturbed[name] else 0.0)
            np.testing.assert_allclose(
                x_next, want, rtol=1e-13, atol=1e-13, err_msg=f"{name} t={t}"
            )
    assert Counter(r[7] for r in body)["infeasible_tail"] == 7  # all from alg2-perturbed


def certify_json(path: Path, *extra: str) -> dict:
    proc = subprocess.run(
        [*ncs_command(), "certify", str(path), "--json", *extra],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_certify_json_paper_is_exact_with_smallest_M_3():
    out = certify_json(PAPER)
    assert set(out) == {"loops"}
    names = [lp.name for lp in sc.load(PAPER).loops]
    assert list(out["loops"]) == names
    for entry in out["loops"].values():
        assert entry["smallest_M"] == 3 and entry["method"] == "exact"
        assert entry["c"] == 0.9 and entry["M"] == 6 and entry["certified_for_M"] is True
        ratios = {int(k): v for k, v in entry["ratios"].items()}
        assert ratios[1] > 0.9 and ratios[2] > 0.9 and ratios[3] <= 0.9


def test_certify_json_with_input_bounds_is_sampled(tmp_path):
    text = PAPER.read_text(encoding="utf-8")
    head, first, *_ = text.split("[[loops]]")
    path = tmp_path / "bounded.toml"
    path.write_text(
        f"{head}[[loops]]{first.rstrip()}\nu_min = [-5.0]\nu_max = [5.0]\n", encoding="utf-8"
    )
    out = certify_json(path, "--samples", "16")
    (entry,) = out["loops"].values()
    assert entry["method"] == "sampled" and entry["samples"] == 16
    assert entry["smallest_M"] == 3  # bounds cannot make it smaller than the exact 3
    fractions = {int(k): v for k, v in entry["feasible_fraction"].items()}
    assert fractions[3] == 1.0 and fractions[1] < 1.0 and fractions[2] < 1.0


# ------------------------------------------------------------------ controller node


def test_a_controller_behind_answers_only_the_newest_measurement_of_each_loop():
    from controller_node.node import newest_per_loop, skipped_event
    from schemas.messages import Measurement, RunStop

    def meas(loop: int, t: int) -> Measurement:
        return Measurement(loop=loop, t=t, stamp_ns=0, x=(0.0,))

    a0, b1, a3, b4, a6 = meas(0, 0), meas(1, 1), meas(0, 3), meas(1, 4), meas(0, 6)
    stop = RunStop(stamp_ns=0, ticks_done=7, reason="completed", detail="")
    newest = newest_per_loop([a0, b1, a3, stop, b4, a6])
    assert newest == {0: a6, 1: b4} and newest[0] is a6
    assert newest_per_loop([a3]) == {0: a3}  # alone in the inbox: answered (lockstep case)
    ev = skipped_event(0, [3, 0], 6)  # one event for every measurement of a loop skipped
    assert ev.kind == ChannelEventKind.SKIPPED_MEASUREMENT and (ev.t, ev.loop) == (0, 0)
    assert ev.ticks == (0, 3) and "2 of t=0..3" in ev.detail and "t=6" in ev.detail


def test_the_soak_plants_stay_finite_on_fallback_inputs_where_the_reference_plant_overflows():
    """Why scenarios/soak.toml exists: a real-time soak that misses its deadlines leaves the
    plants on fallback inputs; the reference plant (a pole at 1.5) then overflows to inf and
    the controllers would solve from inf for the rest of the run."""
    from plant_node.core import PlantLoop

    def open_loop_max(path: Path, ticks: int) -> float:
        s = sc.load(path)
        worst = 0.0
        for lp in s.loops:
            plant = PlantLoop(lp, seed=s.run.seed)
            for t in range(ticks):
                state, _ = plant.apply(t, (), 0)
                worst = max(worst, float(np.max(np.abs(state.x))))
        return worst

    assert open_loop_max(ROUND_ROBIN, 2_000) == math.inf
    soak = open_loop_max(ROOT / "scenarios" / "soak.toml", 20_000)
    assert math.isfinite(soak) and soak < 100, soak


def test_the_soak_loops_stay_bounded_when_sequences_come_late_or_not_at_all():
    """Closed loop through a channel that delays half the sequences by a tick and drops 30 %
    (what an overloaded real-time run does to them): the soak's boxed input keeps its
    stable plants bounded (without the box they reached |x| ~ 1e19 in 5000 ticks)."""
    text = (ROOT / "scenarios" / "soak.toml").read_text()
    text = text.replace(
        "capacity = 1\n",
        "capacity = 1\ndelay_probability = 0.5\ndelay_ticks = 1\ndrop_probability = 0.3\n",
    )
    scen = sc.loads(text)
    assert scen.channel.drop_probability == 0.3 and all(lp.u_max == (1.0,) for lp in scen.loops)
    res = simulate(sc.with_settings(scen, {"run.ticks": 900}))
    for name, lr in res.loops.items():
        worst = max(float(np.max(np.abs(s.x))) for s in lr.states)
        assert worst < 1e3, (name, worst)
        assert lr.underruns > 100  # the channel did hurt


DIVERGING = """
[run]
ticks = 40
seed = 2
[channel]
schedule = "round-robin"
capacity = 1
drop_probability = 0.95
[models.wild]
kind = "linear"
A = [[1e40]]
B = [[1.0]]
[[loops]]
name = "wild"
model = "wild"
x0 = [1.0]
P = [[1.0]]
c = 0.5
algorithm = 1
M = 1
[[loops]]
name = "calm"
model = "wild"
x0 = [0.0]
P = [[1.0]]
c = 0.5
algorithm = 1
M = 1
"""


def test_a_loop_whose_state_overflows_is_reported_once_where_it_diverged(tmp_path):
    """A plant state that overflows to inf (an unstable plant whose sequences are dropped)
    is a DIVERGED channel event at the tick whose step produced it, once, and ``ncs
    inspect`` names the first tick whose state is not finite; the run goes on (a sweep
    wants the verdict, not a crash) and the loop that stays at 0 is untouched."""
    from ncs.analysis.report import inspect_recording
    from recording.layout import simulation_writer

    scen = sc.with_settings(sc.loads(DIVERGING), {"run.ticks": 40})
    writer, emit = simulation_writer(tmp_path / "d.mcap", scen, run_id="d")
    events: list = []

    def keep(key, msg) -> None:
        if key.endswith("/channel/event"):
            events.append(msg)
        emit(key, msg)

    res = simulate(scen, emit=keep, run_id="d")
    writer.close()
    div = [e for e in events if e.kind == ChannelEventKind.DIVERGED]
    assert [e.loop for e in div] == [0], div  # once, for "wild" only
    xs = [s.x[0] for s in res.loops["wild"].states]
    first_bad = next(i for i, x in enumerate(xs) if not math.isfinite(x))
    assert div[0].t == first_bad - 1 and "not finite" in div[0].detail
    assert all(s.x == (0.0,) for s in res.loops["calm"].states)
    rep = inspect_recording(tmp_path / "d.mcap")
    assert rep["loops"]["wild"]["diverged_at"] == first_bad
    assert rep["loops"]["calm"]["diverged_at"] is None
    assert rep["channel"]["events"]["DIVERGED"] == 1


# ----------------------------------------------------------------------------- deadlines

CUT_LOOP = """
[[loops]]
name = "a"
model = "reference"
x0 = [-1.0, 1.0, 1.0]
P = [[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]]
c = 0.9
algorithm = {alg}
M = 3
N = 6
"""
PAST = -(10**18)  # a perf_counter_ns instant long gone


def cut_policy(alg: int):
    from controller_node.algorithms import make_policy

    return make_policy(sc.loads(CUT_LOOP.format(alg=alg)).loops[0])


@pytest.mark.parametrize("alg", [2, 3])
def test_a_solve_cut_at_its_deadline_sends_the_tail_of_the_plan(alg):
    policy = cut_policy(alg)
    x0 = np.array([-1.0, 1.0, 1.0])
    first = policy.on_grant(0, x0)
    assert first.status == SolveStatus.OPTIMAL
    d = policy.on_grant(1, x0, deadline_ns=PAST)
    assert d.status == SolveStatus.DEADLINE_CUT and d.solution.status == SolveStatus.DEADLINE_CUT
    np.testing.assert_array_equal(d.u, first.u[1:])  # the not yet applied part, unchanged
    if alg == 2:
        assert policy.t_block == 0  # still the block of t = 0: h = 1 at t = 2
        assert policy.on_grant(2, x0).solution.problem == "OCP-2_1"


@pytest.mark.parametrize("alg", [1, 2, 3])
def test_a_cut_without_a_plan_sends_nothing_and_starts_no_block(alg):
    from controller_node.core import reply_of

    policy = cut_policy(alg)
    x0 = np.array([-1.0, 1.0, 1.0])
    d = policy.on_grant(0, x0, deadline_ns=PAST)
    assert d.unused and d.status == SolveStatus.DEADLINE_CUT
    assert policy.t_block is None and policy.plan is None
    reply = reply_of(policy.loop, d, 123)  # an unused grant that says why: counted as a cut
    assert reply.kind == ReplyKind.UNUSED_GRANT and reply.sequence is None
    assert reply.stats.status == SolveStatus.DEADLINE_CUT
    assert encode(decode(ControllerReply, encode(reply))) == encode(reply)  # valid on the bus
    nxt = policy.on_grant(1, x0)  # the next grant starts the first block
    assert nxt.status == SolveStatus.OPTIMAL and not nxt.unused
    if alg != 3:
        assert policy.t_block == 1 and nxt.solution.problem == "OCP-1"


def test_a_measurement_past_its_solve_deadline_is_cut_by_the_controller():
    import time

    from controller_node.core import ControllerLoop
    from schemas.messages import Measurement

    ctrl = ControllerLoop(sc.loads(CUT_LOOP.format(alg=1)).loops[0])
    late = Measurement(loop=0, t=0, stamp_ns=1, x=(-1.0, 1.0, 1.0), solve_deadline_ns=1)
    r = ctrl.on_measurement(late, time.time_ns())
    assert r.kind == ReplyKind.UNUSED_GRANT and r.stats.status == SolveStatus.DEADLINE_CUT
    in_time = Measurement(
        loop=0, t=1, stamp_ns=1, x=(-1.0, 1.0, 1.0), solve_deadline_ns=time.time_ns() + 60 * 10**9
    )
    r = ctrl.on_measurement(in_time, time.time_ns())
    assert r.kind == ReplyKind.SEQUENCE and r.stats.status == SolveStatus.OPTIMAL


# ----------------------------------------------------------------------------- priming

CUBIC = """
[run]
ticks = 60
[channel]
schedule = "round-robin"
[models.cubic]
kind = "expr"
m = 1
f = ["x0 + 0.1*x1", "x1 + 0.1*x0 - 0.05*x1^3 + 0.1*u0"]
[[loops]]
name = "c1"
model = "cubic"
x0 = [1.0, -0.5]
P = [[2.0, 0.5], [0.5, 1.0]]
c = 0.9
algorithm = {alg}
M = 3
N = 5
u_min = [-0.5]
u_max = [0.5]
"""


def _shipped_and_cubic():
    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        yield pytest.param(sc.load(path), path.stem == "soak", id=path.stem)
    for alg in (1, 2, 3):
        yield pytest.param(sc.loads(CUBIC.format(alg=alg)), False, id=f"cubic-alg{alg}")


def _untimed(reply: ControllerReply) -> ControllerReply:
    """``reply`` without its solver's times, the one thing two identical solves differ in."""
    if reply.stats is None:
        return reply
    return replace(reply, stats=replace(reply.stats, solve_time_ns=0, starts_time_ns=0))


@pytest.mark.parametrize(("scenario", "builds"), list(_shipped_and_cubic()))
def test_a_primed_controller_replies_bit_for_bit_as_an_unprimed_one(scenario, builds, monkeypatch):
    """A real-time controller primes each loop before the run (the first solves built the
    condensed faces, the guard's rollouts and the soft problems inside their ticks). Its
    replies over the first ticks of every shipped scenario and of a nonlinear loop under
    each algorithm are those of an unprimed controller, to the byte. In soak.toml (inputs
    boxed) priming builds faces, rollouts and soft problems; elsewhere the first solves
    need none, and priming only runs each code path once."""
    import ncs.inprocess as inprocess
    from controller_node import qcqp
    from controller_node.core import ControllerLoop
    from controller_node.qcqp import CondensedOcp

    primed: list[int] = []  # what priming built, per loop

    def controllers(prime: bool):
        class Controller(ControllerLoop):  # as in a real-time run: timed solvers
            def __init__(self, loop, **kw) -> None:
                super().__init__(loop, **kw, deadlines=True)
                if prime:
                    before = _cached(self.policy)
                    self.prime()
                    primed.append(_cached(self.policy) - before)

        return Controller

    def _cached(policy) -> int:
        faces = sum(
            len(o._cq._faces)
            for o in vars(policy).values()
            if isinstance(o, Ocp) and isinstance(o._cq, CondensedOcp)
        )
        faces += sum(len(o._cq._faces) for o in getattr(policy, "ocps", {}).values() if o._cq)
        return faces + len(policy.guard._rollouts) + len(policy._softs)

    replies = {}
    short = sc.with_settings(scenario, {"run.ticks": min(120, scenario.run.ticks)})
    for prime in (False, True):
        qcqp._shared.cache_clear()  # the faces are shared in a process: each run starts cold
        monkeypatch.setattr(inprocess, "ControllerLoop", controllers(prime))
        res = simulate(short, clock_ns=lambda: 0)
        replies[prime] = [encode(_untimed(r)) for lp in res.loops.values() for r in lp.replies]
    assert replies[True] == replies[False]
    assert len(primed) == len(short.loops)
    if builds:
        assert sum(primed) > 0, primed  # loops of one model share their faces


def test_priming_that_fails_stops_with_a_warning_and_changes_nothing(caplog):
    """The nominal run of priming visits states the run may never reach; a decision that
    raises there stops the priming with a warning instead of the controller, and the policy
    is as built: no block, no plan."""
    from controller_node.algorithms import Algorithm1

    class FailsLater(Algorithm1):
        def on_grant(self, t, x, *, deadline_ns=None):
            if t >= 3:
                raise FloatingPointError("a state the run never reaches")
            return super().on_grant(t, x, deadline_ns=deadline_ns)

    loop = sc.loads(CUBIC.format(alg=1)).loops[0]
    policy = FailsLater(loop)
    with caplog.at_level("WARNING"):
        policy.prime(np.asarray(loop.x0), 2 * loop.M)
    assert "c1: priming stopped at t=3: a state the run never reaches" in caplog.text
    assert policy.t_block is None and policy.plan is None
    assert policy.on_grant(0, np.asarray(loop.x0)).status == SolveStatus.OPTIMAL
