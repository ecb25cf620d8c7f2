"""Bus: ``ncs run`` against ``ncs simulate``, lockstep ticks per second, scaling with loops.

(a) the paper scenario as separate processes vs in-process, same machine, one
run: the bus's ticking time (first Tick to RunStop, from the MCAP stamps)
against the simulation's loop time, as a ratio; process start-up is reported
separately. (b) lockstep ticks per second for one loop whose controller is
almost trivial (a scalar plant, Algorithm 1 with a long block: one small
solve per block, "grant unused" otherwise). (c) ticks per second for 1, 8 and
32 such loops with ``--group`` (one plant and one controller process), to
show the cost per tick grows linearly with the loops.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from ncs.launch.launcher import launch
from ncs.recording.reader import open_recording
from ncs.simulate import simulate
from schemas import scenario as sc
from schemas.messages import decode

ROOT = Path(__file__).resolve().parents[1]

TRIVIAL_LOOP = """
[[loops]]
name = "l{i}"
model = "scalar"
x0 = [1.0]
P = [[1.0]]
c = 0.5
algorithm = 1
M = 10
"""


def add_arguments(p) -> None:
    p.add_argument("--ticks", type=int, default=2000, help="ticks for (b) and (c) (2000)")
    p.add_argument("--loops", default="1,8,32", help="loop counts for (c) (1,8,32)")
    p.add_argument(
        "--repeat",
        type=int,
        default=3,
        help="(a): simulate / bus / bus --group rounds, one after the other; the ratios "
        "are taken within each round and the median reported (3)",
    )


def trivial_scenario(n_loops: int, ticks: int) -> sc.Scenario:
    text = (
        f'[run]\nticks = {ticks}\n[channel]\nschedule = "all"\n'
        '[models.scalar]\nkind = "linear"\nA = [[1.2]]\nB = [[1.0]]\n'
        + "".join(TRIVIAL_LOOP.format(i=i) for i in range(n_loops))
    )
    return sc.loads(text, source=f"<trivial x{n_loops}>")


def tick_span_s(path: Path) -> tuple[float, int]:
    """Seconds from the first Tick to the RunStop, and the number of ticks, from stamps."""
    first = stop = None
    n = 0
    for topic, schema, _t, data in open_recording(path).iter():
        if topic.endswith("/clock/tick"):
            n += 1
            if first is None:
                first = decode(schema, data).stamp_ns
        elif topic.endswith("/run/stop"):
            stop = decode(schema, data).stamp_ns
    return (stop - first) / 1e9, n


def _bus(scenario: sc.Scenario, out: Path, *, group: bool) -> dict:
    t0 = time.monotonic()
    rep = launch(scenario, out=out, group=group, timeout_s=900)
    total = time.monotonic() - t0
    if rep.returncode != 0:
        raise RuntimeError(rep.message)
    span, n = tick_span_s(out)
    return {
        "ticks": n,
        "ticking_s": span,
        "startup_s": rep.startup_s,
        "total_s": total,
        "ticks_per_s": n / span,
    }


def run(args) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="ncs-bench-bus-"))
    paper = sc.load(ROOT / "scenarios" / "paper.toml")
    simulate(paper)  # the first simulation in a process is slower (~126 against ~95 ms)
    # The machine's speed drifts by 1.5x within a minute: each round puts the in-process
    # loop and the two bus runs side by side, and the ratio is taken within the round.
    rounds = []
    for i in range(max(1, args.repeat)):
        sim_s = simulate(paper).wall_ns / 1e9
        bus = _bus(paper, tmp / f"paper-{i}.mcap", group=False)
        bus_g = _bus(paper, tmp / f"paper-group-{i}.mcap", group=True)
        rounds.append(
            {
                "simulate_loop_s": sim_s,
                "bus": bus,
                "bus_group": bus_g,
                "ratio_bus_over_simulate": bus["ticking_s"] / sim_s,
                "ratio_group_over_simulate": bus_g["ticking_s"] / sim_s,
            }
        )
    mid = sorted(rounds, key=lambda r: r["ratio_group_over_simulate"])[len(rounds) // 2]
    out = {
        "paper": {
            **mid,  # the round with the median --group ratio
            "ratio_bus_over_simulate": float(
                np.median([r["ratio_bus_over_simulate"] for r in rounds])
            ),
            "ratio_group_over_simulate": float(
                np.median([r["ratio_group_over_simulate"] for r in rounds])
            ),
            "rounds": rounds,
            "target_ratio": 1.3,
        },
        "scaling": {},
    }
    for n in [int(x) for x in args.loops.split(",")]:
        s = trivial_scenario(n, args.ticks)
        t = time.perf_counter_ns()
        r = simulate(s)
        sim_s = (time.perf_counter_ns() - t) / 1e9
        b = _bus(s, tmp / f"trivial-{n}.mcap", group=True)
        out["scaling"][str(n)] = {
            **b,
            "simulate_ticks_per_s": args.ticks / sim_s,
            "us_per_loop_tick": 1e6 * b["ticking_s"] / (b["ticks"] * n),
            "solves": sum(lr.solves for lr in r.loops.values()),
        }
    out["one_loop_ticks_per_s"] = out["scaling"].get("1", {}).get("ticks_per_s")
    out["target_one_loop_ticks_per_s"] = 1000
    return out


def report(res: dict) -> str:
    p = res["paper"]
    lines = [
        f"paper.toml, lockstep, 6 loops x 60 ticks; the round with the median ratio of "
        f"{len(p['rounds'])}",
        f"  simulate (in-process loop)     {p['simulate_loop_s'] * 1e3:8.0f} ms",
        f"  ncs run, 12 node processes     {p['bus']['ticking_s'] * 1e3:8.0f} ms ticking, "
        f"start-up {p['bus']['startup_s']:.2f} s  ratio {p['ratio_bus_over_simulate']:.2f}",
        f"  ncs run --group (2 nodes)      {p['bus_group']['ticking_s'] * 1e3:8.0f} ms ticking, "
        f"start-up {p['bus_group']['startup_s']:.2f} s  ratio "
        f"{p['ratio_group_over_simulate']:.2f}   (target <= {p['target_ratio']})",
        "  ratios by round: --group "
        + ", ".join(f"{r['ratio_group_over_simulate']:.2f}" for r in p["rounds"])
        + "; 12 processes "
        + ", ".join(f"{r['ratio_bus_over_simulate']:.2f}" for r in p["rounds"])
        + "; simulate "
        + ", ".join(f"{r['simulate_loop_s'] * 1e3:.0f}" for r in p["rounds"])
        + " ms",
        "",
        "trivial loops (scalar plant, Algorithm 1, M = 10), --group, lockstep",
        f"  {'loops':>5} {'bus ticks/s':>12} {'us/loop/tick':>13} {'sim ticks/s':>12}",
    ]
    for n, s in res["scaling"].items():
        lines.append(
            f"  {n:>5} {s['ticks_per_s']:12.0f} {s['us_per_loop_tick']:13.1f} "
            f"{s['simulate_ticks_per_s']:12.0f}"
        )
    lines.append(
        f"  one loop: {res['one_loop_ticks_per_s']:.0f} ticks/s "
        f"(target >= {res['target_one_loop_ticks_per_s']})"
    )
    return "\n".join(lines)
