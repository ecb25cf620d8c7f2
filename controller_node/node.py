"""The controller process: Algorithms 1-3 for one or more loops on the bus (spec §4, §5).

Each measurement of a hosted loop gets exactly one reply: a time-stamped
sequence with its solver statistics, or "grant unused". Logic:
controller_node.core.
"""

from __future__ import annotations

import argparse
import logging
import time

from controller_node.core import ControllerLoop
from ncs.net import add_network_flags
from ncs.node import IDLE_TIMEOUT_S, Node, Stop, node_main
from schemas import keys
from schemas import scenario as sc
from schemas.errors import NcsError
from schemas.messages import Measurement, NodeState, RunStop

log = logging.getLogger(__name__)


def serve(
    *, scenario: sc.Scenario, run_id: str, loops: list[str], node: Node, solver: str = "sqp"
) -> int:
    hosted = [scenario.loop(n) for n in loops]
    ctrls = {lp.index: ControllerLoop(lp, solver=solver) for lp in hosted}
    k_reply = {lp.index: keys.reply(run_id, lp.name) for lp in hosted}
    for lp in hosted:
        node.subscribe(keys.measurement(run_id, lp.name), Measurement)
    node.subscribe(keys.run_stop(run_id), RunStop)
    node.join(scenario, [f"controller/{lp.name}" for lp in hosted])
    node.status(NodeState.READY, f"loops={','.join(loops)}")
    handled = 0
    try:
        while True:
            item = node.next(IDLE_TIMEOUT_S)
            if item is None:
                raise NcsError(f"{node.node}: no message for {IDLE_TIMEOUT_S:.0f} s")
            _, msg = item
            if isinstance(msg, Measurement):
                if msg.loop not in ctrls:
                    node.protocol_error(
                        keys.measurement(run_id, "?"),
                        f"measurement for loop index {msg.loop} not hosted here",
                    )
                    continue
                reply = ctrls[msg.loop].on_measurement(msg, time.time_ns())
                node.publish(k_reply[msg.loop], reply)
                handled += 1
            elif isinstance(msg, RunStop):
                node.status(NodeState.DONE, f"{handled} measurements handled: {msg.reason}")
                return 0
    except Stop:
        node.status(NodeState.DONE, f"interrupted after {handled} measurements")
        return 130


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ncs-controller", description=__doc__.splitlines()[0])
    add_network_flags(p)
    p.add_argument("--solver", choices=("sqp", "ipopt"), default="sqp")
    args = p.parse_args(argv)
    return node_main(
        args,
        role="controller",
        hosts_loops=True,
        serve=lambda **kw: serve(run_id=args.run_id, solver=args.solver, **kw),
    )


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
