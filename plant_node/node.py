"""The plant process: hosts one or more loops' plants on the bus (spec §5).

On a ``Tick`` it sends the measurement of each granted loop it hosts; on the
``Apply`` of that tick it offers the delivered sequences to each loop's
buffer, applies ``u(t)`` and publishes the ``PlantState``. Logic: plant_node.core.
"""

from __future__ import annotations

import argparse
import logging
import time

from ncs.net import add_network_flags, net_config, parse_loops
from ncs.node import Node, Stop
from plant_node.core import PlantLoop
from schemas import keys
from schemas import scenario as sc
from schemas.errors import NcsError
from schemas.messages import Apply, NodeState, RunStop, Tick

log = logging.getLogger(__name__)

IDLE_TIMEOUT_S = 120.0  # no tick for this long: the scheduler is gone


def serve(*, scenario: sc.Scenario, run_id: str, loops: list[str], node: Node) -> int:
    hosted = [scenario.loop(n) for n in loops]
    plants = {lp.index: PlantLoop(lp, seed=scenario.run.seed) for lp in hosted}
    k_meas = {lp.index: keys.measurement(run_id, lp.name) for lp in hosted}
    k_state = {lp.index: keys.state(run_id, lp.name) for lp in hosted}
    k_event = keys.channel_event(run_id)
    node.subscribe(keys.tick(run_id), Tick)
    node.subscribe(keys.apply(run_id), Apply)
    node.subscribe(keys.run_stop(run_id), RunStop)
    node.join(scenario, [f"plant/{lp.name}" for lp in hosted])
    node.status(NodeState.READY, f"loops={','.join(loops)}")
    applied = -1
    try:
        while True:
            item = node.next(IDLE_TIMEOUT_S)
            if item is None:
                raise NcsError(
                    f"{node.node}: no message from the scheduler for {IDLE_TIMEOUT_S:.0f} s"
                )
            _, msg = item
            if isinstance(msg, Tick):
                for i in msg.granted:
                    if i in plants:
                        node.publish(k_meas[i], plants[i].measurement(msg.t, time.time_ns()))
            elif isinstance(msg, Apply):
                if msg.t <= applied:
                    continue
                applied = msg.t
                by_loop: dict[int, list] = {}
                for seq in msg.deliveries:
                    by_loop.setdefault(seq.loop, []).append(seq)
                for i, plant in plants.items():
                    state, evs = plant.apply(msg.t, by_loop.get(i, ()), time.time_ns())
                    node.publish(k_state[i], state)
                    for ev in evs:
                        node.publish(k_event, ev)
            elif isinstance(msg, RunStop):
                node.status(NodeState.DONE, f"stopped at t={applied}: {msg.reason}")
                return 0
    except Stop:
        node.status(NodeState.DONE, f"interrupted after t={applied}")
        return 130


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ncs-plant", description=__doc__.splitlines()[0])
    add_network_flags(p)
    args = p.parse_args(argv)
    return run_node(args, role="plant", serve_fn=serve)


def run_node(args: argparse.Namespace, *, role: str, serve_fn) -> int:
    """Shared ``main`` of plant and controller processes: load, open, serve, report."""
    import sys

    logging.basicConfig(level=logging.INFO, format=f"%(levelname)s {role}: %(message)s")
    try:
        scenario = sc.load(args.scenario)
        loops = parse_loops(args.loops, [lp.name for lp in scenario.loops])
        name = (
            loops[0]
            if len(loops) == 1
            else "group-" + "-".join(str(scenario.loop(n).index) for n in loops)[:60]
        )
        with Node(
            role=role,
            name=name,
            run_id=keys.check_run_id(args.run_id),
            net=net_config(args),
            config_file=args.zenoh_config,
            exit_with_parent=args.exit_with_parent,
        ) as node:
            try:
                return serve_fn(scenario=scenario, run_id=args.run_id, loops=loops, node=node)
            except Exception as exc:
                node.status(NodeState.FAILED, f"{type(exc).__name__}: {exc}")
                raise
    except NcsError as exc:
        print(f"ncs-{role}: {exc}", file=sys.stderr)
        return 2 if exc.__class__.__name__ == "ConfigError" else 1


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
