"""The plant process: hosts one or more loops' plants on the bus (spec §5).

On a ``Tick`` it sends the measurement of each granted loop it hosts; on the
``Apply`` of that tick it offers the delivered sequences to each loop's
buffer, applies ``u(t)`` and publishes the ``PlantState`` (after the
measurements of the next tick if that Tick is already in). Logic:
plant_node.core.
"""

from __future__ import annotations

import argparse
import logging
import time

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import IDLE_TIMEOUT_S, Node, Stop
from plant_node.core import PlantLoop
from schemas import keys
from schemas import scenario as sc
from schemas.errors import NcsError
from schemas.messages import Apply, NodeState, RunStop, Tick

log = logging.getLogger(__name__)

STOP_DRAIN_S = 5.0  # after RunStop: wait this long at most for the Apply messages before it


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
    early: list[Tick] = []  # ticks waiting for the Apply of the tick before them
    # states and events of the last Apply not sent yet: when the next Tick has already
    # arrived (lockstep), its measurements go first, since the run waits for them
    pending: list[tuple[str, object]] = []

    def flush() -> None:
        with node.batching():  # one put per kind for all hosted loops
            for key, out in pending:
                node.publish(key, out)
        pending.clear()

    stop: RunStop | None = None
    stop_by = 0.0
    try:
        while True:
            wait = IDLE_TIMEOUT_S if stop is None else max(0.0, stop_by - time.monotonic())
            item = node.next(0.0 if pending else wait)
            if item is None:
                if pending:
                    flush()
                    continue
                if stop is not None:  # an Apply before the RunStop never came
                    log.warning(
                        "%s: stopping at t=%d; the Apply of t=%d never arrived",
                        node.node,
                        applied,
                        stop.ticks_done - 1,
                    )
                    break
                raise NcsError(
                    f"{node.node}: no message from the scheduler for {IDLE_TIMEOUT_S:.0f} s"
                )
            _, msg = item
            if isinstance(msg, Tick):
                # x(t) exists once u(t-1) is applied: a Tick that overtook the Apply of the
                # tick before waits for it
                early.append(msg)
            elif isinstance(msg, Apply):
                if msg.t <= applied:
                    continue
                flush()
                applied = msg.t
                by_loop: dict[int, list] = {}
                for seq in msg.deliveries:
                    by_loop.setdefault(seq.loop, []).append(seq)
                for i, plant in plants.items():
                    state, evs = plant.apply(msg.t, by_loop.get(i, ()), time.time_ns())
                    pending.append((k_state[i], state))
                    pending.extend((k_event, ev) for ev in evs)
            elif isinstance(msg, RunStop):
                # the RunStop may overtake the last Apply (other key, other route): apply
                # every tick the run did before stopping, for at most STOP_DRAIN_S
                stop, stop_by = msg, time.monotonic() + STOP_DRAIN_S
            while early and early[0].t <= applied + 1:
                tick = early.pop(0)
                with node.batching():
                    for i in tick.granted:
                        if i in plants:
                            m = plants[i].measurement(tick.t, time.time_ns())
                            node.publish(k_meas[i], m)
            if stop is not None and applied >= stop.ticks_done - 1:
                break
        flush()
        node.status(NodeState.DONE, f"stopped at t={applied}: {stop.reason}")
        return 0
    except Stop:
        flush()
        node.status(NodeState.DONE, f"interrupted after t={applied}")
        return 130


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ncs-plant", description=__doc__.splitlines()[0])
    add_network_flags(p)
    args = p.parse_args(argv)
    return node_main(
        args,
        role="plant",
        hosts_loops=True,
        serve=lambda **kw: serve(run_id=args.run_id, **kw),
    )


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
