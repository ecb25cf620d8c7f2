"""Sweep throughput: points per minute of ``ncs sweep`` with one and with two worker processes.

The workload is the sequence search of ``scenarios/three-loops.toml`` (three different plants
on one channel, pruned as ``ncs sweep --sequences`` prunes) up to ``--max-period`` (default 6:
52 points of 60 ticks), each point run in-process and recorded to MCAP in a temporary
directory, exactly as ``ncs sweep SCENARIO --sequences --max-period K --jobs J`` runs them.
Timings on the shared two-core machines depend on what else runs: ``--repeats`` interleaves
the configurations and reports medians, and the load average is part of the result. The
wall time of each ``--jobs`` value includes everything a user waits for: worker start-up
(forkserver, CasADi imported once per server), certification, solver construction, the runs
and the recordings. Every configuration must give the same numbers; the section checks it.

Target (issue 5): speed-up of ``--jobs 2`` over ``--jobs 1`` >= 1.6 on two cores.

    python -m bench sweep [--max-period K] [--jobs 1 2 4] [--ticks T] [--repeats R]
    python -m bench.sweep ...   (the same, without the bench runner)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "three-loops.toml"
TARGET_SPEEDUP = 1.6


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, default=SCENARIO, help="scenario to search")
    p.add_argument("--max-period", type=int, default=6, help="longest access sequence (6)")
    p.add_argument("--ticks", type=int, default=None, help="ticks per point ([run] ticks)")
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 2], help="worker counts (1 2)")
    p.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="interleaved repetitions of every --jobs value; medians reported (1)",
    )
    p.add_argument("--no-record", action="store_true", help="no MCAP per point")


def _time_sweep(points, opts, jobs: int) -> tuple[float, list]:
    from ncs.sweep import metrics, runner

    metrics._certified.cache_clear()  # every configuration pays for its own certification
    t0 = time.perf_counter()
    outcome = runner.run_points(points, opts, jobs=jobs)
    wall = time.perf_counter() - t0
    if outcome.failed or outcome.interrupted:
        raise RuntimeError(f"sweep with --jobs {jobs} did not finish: {outcome.failed}")
    return wall, outcome.results


def run(args: argparse.Namespace | None = None) -> dict:
    from ncs.sweep import points as sweep_points
    from ncs.sweep import runner, sequences
    from schemas import scenario as sc

    scenario_path = Path(getattr(args, "scenario", None) or SCENARIO)
    max_period = getattr(args, "max_period", None) or 6
    ticks = getattr(args, "ticks", None)
    jobs_list = list(getattr(args, "jobs", None) or [1, 2])
    record = not getattr(args, "no_record", False)
    repeats = max(1, getattr(args, "repeats", None) or 1)
    scenario = sc.load(scenario_path)
    seqs = sequences.access_sequences(
        len(scenario.loops), max_period, once=sequences.once_loops(scenario, None)
    )
    points = sweep_points.sequence_points(scenario, seqs, ticks=ticks)
    walls: dict[int, list[float]] = {j: [] for j in jobs_list}
    same: dict[int, bool] = dict.fromkeys(jobs_list, True)
    reference = None
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        for rep in range(repeats):  # interleaved, so that a busy moment hits every value
            for jobs in jobs_list:
                opts = runner.RunOptions(
                    out_dir=os.path.join(tmp, f"r{rep}-jobs{jobs}"), record=record
                )
                wall, results = _time_sweep(points, opts, jobs)
                numbers = [
                    (r.point.label, {k: m.to_json() for k, m in r.loops.items()}) for r in results
                ]
                if reference is None:
                    reference = numbers
                same[jobs] &= numbers == reference
                walls[jobs].append(wall)
    load_after = os.getloadavg()
    rows: dict[str, dict] = {}
    for jobs in jobs_list:
        wall = statistics.median(walls[jobs])
        rows[str(jobs)] = {
            "jobs": jobs,
            "wall_s": round(wall, 3),
            "wall_s_all": [round(w, 3) for w in walls[jobs]],
            "points_per_minute": round(60.0 * len(points) / wall, 1),
            "same_numbers_as_first": same[jobs],
        }
    base = rows[str(jobs_list[0])]["wall_s"]
    for row in rows.values():
        row["speedup"] = round(base / row["wall_s"], 2)
    out = {
        "scenario": str(
            scenario_path.relative_to(ROOT) if scenario_path.is_relative_to(ROOT) else scenario_path
        ),
        "mode": f"sequences up to length {max_period} (pruned)",
        "points": len(points),
        "ticks": ticks or scenario.run.ticks,
        "record": record,
        "cpus": os.cpu_count(),
        "repeats": repeats,
        "runs": rows,
        "target_speedup": TARGET_SPEEDUP,
        "load_average_1min": [round(load_before[0], 2), round(load_after[0], 2)],
    }
    if "1" in rows and "2" in rows:
        out["speedup_2_over_1"] = round(rows["1"]["wall_s"] / rows["2"]["wall_s"], 2)
        out["target_met"] = out["speedup_2_over_1"] >= TARGET_SPEEDUP
    return out


def report(result: dict) -> str:
    lines = [
        f"ncs sweep throughput: {result['scenario']}, {result['mode']}: "
        f"{result['points']} points of {result['ticks']} ticks, {result['cpus']} cpus, "
        f"median of {result['repeats']}, load average {result['load_average_1min']}",
        f"{'jobs':>4} {'wall s':>8} {'points/min':>10} {'speed-up':>8} {'same numbers':>12}",
    ]
    for row in result["runs"].values():
        same = "yes" if row["same_numbers_as_first"] else "NO"
        lines.append(
            f"{row['jobs']:>4} {row['wall_s']:>8.2f} {row['points_per_minute']:>10.1f} "
            f"{row['speedup']:>8.2f} {same:>12}"
        )
    if "speedup_2_over_1" in result:
        lines.append(
            f"speed-up --jobs 2 / --jobs 1: {result['speedup_2_over_1']:.2f} (target >= "
            f"{result['target_speedup']}: {'met' if result['target_met'] else 'NOT met'})"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.sweep", description=__doc__.splitlines()[0])
    add_arguments(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    result = run(args)
    print(json.dumps(result, indent=2) if args.json else report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
