"""A sweep's results for people and programs: ranking, tables, the JSON document."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ncs.sweep.metrics import criterion_text
from ncs.sweep.runner import Outcome, PointResult
from schemas import scenario as sc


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


def report_json(
    outcome: Outcome,
    *,
    mode: str,
    scenario: sc.Scenario,
    ticks: int,
    seed: int,
    settle: float,
    sequences_total: int | None = None,
) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "scenario": scenario.path,
        "mode": mode,
        "ticks": ticks,
        "seed": seed,
        "criterion": criterion_text(settle),
        "interrupted": outcome.interrupted,
        "failed": outcome.failed,
        "points": [r.to_json() for r in outcome.results],
    }
    if mode == "sequences":
        doc["sequences_total"] = sequences_total
        doc["ranking"] = [r.point.label for r in ranking(outcome.results)]
        doc["best_per_length"] = [
            {
                "period": k,
                "sequences_run": n,
                "label": b.point.label,
                "sequence": list(b.point.sequence or ()),
                "total_cost": b.total_cost,
                "stable": b.stable,
            }
            for k, (b, n) in best_per_length(outcome.results).items()
        ]
    return doc


def _g(x: float) -> str:
    return f"{x:.4g}"


def period_table(results: Sequence[PointResult], settle: float) -> str:
    """One row per period and loop."""
    head = (
        f"{'period':>6}  {'loop':<16} {'alg':>3} {'M':>3} {'cert':>4} {'feasible':>9} "
        f"{'underrun':>8} {'max|x| late':>11} {'cost':>11} {'V_end/V0':>9} {'stable':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        for i, (name, m) in enumerate(r.loops.items()):
            lines.append(
                f"{(str(r.point.period) if i == 0 else ''):>6}  {name:<16} {m.algorithm:>3} "
                f"{m.M:>3} {'yes' if m.certified else 'no':>4} "
                f"{f'{m.feasible_solves}/{m.solves}':>9} {m.underruns:>8} "
                f"{_g(m.max_abs_x):>11} {_g(m.cost):>11} {m.v_end_ratio:>9.2e} "
                f"{'yes' if m.stable else 'no':>6}"
            )
    lines.append(
        f"criterion: {criterion_text(settle)}; max|x| late = max |x_i(t)| after the "
        "transient (second half of the run unless --transient); cert = V is a "
        "p-step fs-CLF (ncs certify)"
    )
    return "\n".join(lines)


def _seq_text(r: PointResult, index: dict[str, int]) -> str:
    return " ".join(str(index[n] + 1) for n in (r.point.sequence or ()))


def sequence_table(
    results: Sequence[PointResult], loop_names: Sequence[str], settle: float, *, top: int = 10
) -> str:
    index = {n: i for i, n in enumerate(loop_names)}
    legend = ", ".join(f"{i + 1} = {n}" for i, n in enumerate(loop_names))
    per = "".join(f" {n[:12]:>12}" for n in loop_names)
    head = f"{'length':>6} {'run':>5}  {'best sequence':<24} {'total cost':>11}{per} {'stable':>6}"
    lines = ["best access sequence per length (" + legend + ")", head, "-" * len(head)]
    for k, (b, n) in best_per_length(results).items():
        costs = "".join(f" {_g(b.loops[nm].cost):>12}" for nm in loop_names)
        lines.append(
            f"{k:>6} {n:>5}  {_seq_text(b, index):<24} {_g(b.total_cost):>11}{costs} "
            f"{'yes' if b.stable else 'no':>6}"
        )
    ranked = ranking(results)
    lines += [
        "",
        f"ranking by total cost (top {min(top, len(ranked))} of {len(ranked)})",
        f"{'rank':>4} {'length':>6}  {'sequence':<24} {'total cost':>11} {'stable':>6} "
        f"{'all certified':>13}",
    ]
    for i, r in enumerate(ranked[:top]):
        cert = all(m.certified for m in r.loops.values())
        lines.append(
            f"{i + 1:>4} {r.point.period:>6}  {_seq_text(r, index):<24} "
            f"{_g(r.total_cost):>11} {'yes' if r.stable else 'no':>6} "
            f"{'yes' if cert else 'no':>13}"
        )
    lines.append(f"criterion: {criterion_text(settle)}")
    return "\n".join(lines)
