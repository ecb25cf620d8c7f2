"""Benchmark: ``ncs inspect`` and ``ncs view --save`` on a recording of >= 200 000 messages.

Section of ``python -m bench inspect [--loops 4] [--ticks 14000] [--repeat 3] [--keep DIR]``
(``add_arguments``, ``run(args) -> dict``, ``report``); also standalone as
``python -m bench.inspect [same options] [--json]``.
Run it with ``-m`` from the repository root (``python bench/inspect.py`` would put
``bench/`` first on ``sys.path``, where this file shadows the standard ``inspect`` module).

The recording is synthetic but has the layout and message mix of a real run: every tick one
Tick, per loop a Measurement, a ControllerReply (a 6-step sequence with SolverStats) and a
PlantState, one Apply carrying the delivered sequences, and ChannelEvents (drops, delays,
an idle slot every 50 ticks); metadata holds a valid scenario. It is written with
:class:`ncs.recording.writer.RecordingWriter` from bytes encoded once per message with the protobuf
classes, to a temporary directory (or ``--keep DIR``).

Measured, best of ``--repeat`` runs each, in this process (no interpreter start-up):

* inspect: :func:`ncs.analysis.report.inspect_recording` (read + decode + summary), messages / s;
* view: :func:`ncs.viz.rerun.view_recording` with ``save=`` an .rrd (read + columns + Rerun
  ``send_columns`` + flush), messages / s.

Targets: inspect >= 200 000 msg/s, view >= 100 000 msg/s.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

TARGET_INSPECT_MSG_S = 200_000
TARGET_VIEW_MSG_S = 100_000

_SCENARIO_HEAD = """[run]
ticks = {ticks}
seed = 3

[channel]
schedule = "all"
drop_probability = 0.05
delay_probability = 0.1
delay_ticks = 1
"""
_SCENARIO_LOOP = """
[[loops]]
name = "loop-{i}"
model = "reference"
x0 = [-1.0, 1.0, 1.0]
P = [[1.0, 0.0, 0.25], [0.0, 1.0, 0.25], [0.25, 0.25, 1.0]]
c = 0.9
algorithm = 2
M = 6
"""


def write_recording(path: Path, *, loops: int = 4, ticks: int = 14_000, seed: int = 0) -> int:
    """Write the synthetic run to ``path``; the number of messages written."""
    import numpy as np

    from ncs.recording.writer import RecordingWriter
    from schemas import keys
    from schemas import messages as m

    run = "bench"
    names = [f"loop-{i}" for i in range(loops)]
    toml = _SCENARIO_HEAD.format(ticks=ticks) + "".join(
        _SCENARIO_LOOP.format(i=i) for i in range(loops)
    )
    meta = {
        "run": {
            "run_id": run,
            "kind": "in-process",
            "mode": "lockstep",
            "seed": "3",
            "ticks": str(ticks),
            "tick_period_ns": "0",
            "scenario_path": "bench.toml",
            "loops": ",".join(names),
        },
        "scenario": {"path": "bench.toml", "toml": toml},
        "versions": {"ncs-cosim": "bench"},
    }
    pb = {name: m.proto_class(name) for name in m.MESSAGE_TYPES}
    Tick, Meas, Reply = pb["ncs.v1.Tick"], pb["ncs.v1.Measurement"], pb["ncs.v1.ControllerReply"]
    Apply, State = pb["ncs.v1.Apply"], pb["ncs.v1.PlantState"]
    Event, Start, Stop = pb["ncs.v1.ChannelEvent"], pb["ncs.v1.RunStart"], pb["ncs.v1.RunStop"]
    k_tick, k_apply, k_event = keys.tick(run), keys.apply(run), keys.channel_event(run)
    k_meas = [keys.measurement(run, n) for n in names]
    k_reply = [keys.reply(run, n) for n in names]
    k_state = [keys.state(run, n) for n in names]
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(loops, 3))
    ns = 1_800_000_000_000_000_000
    n = 0
    with RecordingWriter(path, metadata=meta) as w:

        def put(key: str, schema: str, msg: Any) -> None:
            nonlocal n
            w.write(key, schema, msg.SerializeToString(), log_time_ns=ns)
            n += 1

        put(
            keys.run_start(run),
            "ncs.v1.RunStart",
            Start(
                run_id=run,
                scenario_path="bench.toml",
                scenario_toml=toml,
                seed=3,
                mode="lockstep",
                ticks=ticks,
                loops=names,
                stamp_ns=ns,
            ),
        )
        for t in range(ticks):
            ns += 1_000_000
            idle = t % 50 == 49
            granted = [] if idle else list(range(loops))
            put(k_tick, "ncs.v1.Tick", Tick(t=t, stamp_ns=ns, granted=granted, slot=0))
            if idle:
                put(
                    k_event,
                    "ncs.v1.ChannelEvent",
                    Event(t=t, stamp_ns=ns, loop=-1, kind=3, detail="slot 0 is idle"),
                )
            deliveries = []
            for i in granted:
                put(k_meas[i], "ncs.v1.Measurement", Meas(loop=i, t=t, stamp_ns=ns, x=x[i]))
                seq = {
                    "loop": i,
                    "t_sent": t,
                    "t0": t,
                    "m": 1,
                    "u": rng.normal(size=6),
                    "status": 1,
                }
                status = 1 if rng.random() > 0.02 else 2
                put(
                    k_reply[i],
                    "ncs.v1.ControllerReply",
                    Reply(
                        loop=i,
                        t=t,
                        stamp_ns=ns,
                        kind=1,
                        sequence=seq,
                        stats={
                            "status": status,
                            "iterations": 2,
                            "solve_time_ns": int(rng.lognormal(12, 0.5)),
                            "objective": 1.0,
                            "slack": 0.1,
                            "problem": "OCP-1" if t % 6 == 0 else f"OCP-2_{6 - t % 6}",
                            "horizon": 6 - t % 6,
                        },
                    ),
                )
                r = rng.random()
                if r < 0.05:
                    put(
                        k_event,
                        "ncs.v1.ChannelEvent",
                        Event(t=t, stamp_ns=ns, loop=i, kind=1, detail=f"dropped t={t}"),
                    )
                elif r < 0.15:
                    put(
                        k_event,
                        "ncs.v1.ChannelEvent",
                        Event(
                            t=t, stamp_ns=ns, loop=i, kind=2, delay_ticks=1, detail=f"delayed t={t}"
                        ),
                    )
                else:
                    deliveries.append(seq)
            put(k_apply, "ncs.v1.Apply", Apply(t=t, stamp_ns=ns, deliveries=deliveries))
            for i in range(loops):
                u = float(rng.normal())
                x[i] = 0.9 * x[i] + 0.01 * rng.normal(size=3)
                put(
                    k_state[i],
                    "ncs.v1.PlantState",
                    State(
                        loop=i,
                        t=t,
                        stamp_ns=ns,
                        x=x[i],
                        u=[u],
                        v=float(x[i] @ x[i]),
                        source=2,
                        seq_t0=t,
                        seq_status=1,
                    ),
                )
        put(
            keys.run_stop(run),
            "ncs.v1.RunStop",
            Stop(stamp_ns=ns, ticks_done=ticks, reason="completed"),
        )
    return n


def _best(fn: Any, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The section's options (``python -m bench inspect --help``)."""
    p.add_argument("--loops", type=int, default=4, help="control loops (4)")
    p.add_argument(
        "--ticks",
        type=int,
        default=14_000,
        help="ticks (14000: about 210 000 messages with 4 loops)",
    )
    p.add_argument("--repeat", type=int, default=3, help="runs per measurement, best kept (3)")
    p.add_argument(
        "--keep",
        type=Path,
        metavar="DIR",
        help="write the .mcap and .rrd here (e.g. bench/results) and keep them",
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.inspect", description=__doc__.split("\n")[0])
    add_arguments(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    return p


def _args(args: Any) -> argparse.Namespace:
    """``args`` may be None, a list of command-line words, or a namespace from a dispatcher."""
    if args is None or isinstance(args, Sequence) and not isinstance(args, str):
        return parser().parse_args(list(args or []))
    defaults = vars(parser().parse_args([]))
    return argparse.Namespace(**{k: getattr(args, k, v) for k, v in defaults.items()})


def run(args: Any = None) -> dict[str, Any]:
    """Write the recording, time inspect and view --save; the measurements as a dict."""
    from ncs.analysis.report import inspect_recording
    from ncs.viz.rerun import view_recording

    a = _args(args)
    with tempfile.TemporaryDirectory(prefix="ncs-bench-inspect-") as tmp:
        where = a.keep or Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        mcap_path, rrd_path = where / "bench-inspect.mcap", where / "bench-inspect.rrd"
        t0 = time.perf_counter()
        n = write_recording(mcap_path, loops=a.loops, ticks=a.ticks)
        t_write = time.perf_counter() - t0
        report = inspect_recording(mcap_path)
        assert report["messages"] == n, (report["messages"], n)
        t_inspect = _best(lambda: inspect_recording(mcap_path), a.repeat)
        t_view = _best(lambda: view_recording(mcap_path, save=rrd_path), a.repeat)
        result = {
            "messages": n,
            "file_bytes": mcap_path.stat().st_size,
            "rrd_bytes": rrd_path.stat().st_size,
            "write_s": t_write,
            "inspect_s": t_inspect,
            "inspect_msg_per_s": n / t_inspect,
            "inspect_target_msg_per_s": TARGET_INSPECT_MSG_S,
            "inspect_ok": n / t_inspect >= TARGET_INSPECT_MSG_S,
            "view_s": t_view,
            "view_msg_per_s": n / t_view,
            "view_target_msg_per_s": TARGET_VIEW_MSG_S,
            "view_ok": n / t_view >= TARGET_VIEW_MSG_S,
            "repeat": a.repeat,
        }
    return result


def report(res: dict[str, Any]) -> str:
    """The compact table ``python -m bench inspect`` prints."""
    lines = [
        f"recording: {res['messages']} messages, {res['file_bytes'] / 2**20:.1f} MiB "
        f"(written in {res['write_s']:.1f} s); best of {res['repeat']}"
    ]
    for what in ("inspect", "view"):
        ok = "ok" if res[f"{what}_ok"] else "BELOW TARGET"
        lines.append(
            f"{what:<8} {res[f'{what}_s']:.3f} s  {res[f'{what}_msg_per_s']:>10,.0f} "
            f"msg/s  (target {res[f'{what}_target_msg_per_s']:,} msg/s: {ok})"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    a = parser().parse_args(argv)
    res = run(a)
    print(json.dumps(res, indent=2) if a.json else report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
