"""The plant process: hosts one or more loops' plants on the bus (spec §5).

On an ``Advance`` of a loop it hosts, it applies the ticks the Advance names (each with the
sequences delivered at it: ``plant_node.core``), records each tick's ``PlantState`` and
events, and, when the Advance grants the loop its next tick, sends that tick's measurement
to the controller: in lockstep at once, in real time at the start of that tick on the run's
clock (one period before the Advance's ``solve_deadline_ns``), as a time-triggered sensor
does; the scheduler sends a granted Advance as early as it can, so the measurement is not
held up by it. Advances of one loop are applied in order (one that overtook its predecessor
waits for it). The run ends with the ``RunStop``; a vanished scheduler ends the plant too.
"""

from __future__ import annotations

import argparse
import heapq
import logging
import time

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import IDLE_TIMEOUT_S, Lost, Node, Stop
from plant_node.core import PlantLoop
from schemas import keys
from schemas import scenario as sc
from schemas.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, NcsError
from schemas.messages import Advance, NodeState, RunStop
from schemas.validate import RunContext

log = logging.getLogger(__name__)

STOP_DRAIN_S = 5.0  # after RunStop: wait this long at most for the Advances before it


class PlantNode:
    """The loops of one plant process and their pending Advances."""

    def __init__(self, scenario: sc.Scenario, run_id: str, loops: list[str], node: Node) -> None:
        self.node = node
        hosted = [scenario.loop(n) for n in loops]
        self.plants = {lp.index: PlantLoop(lp, seed=scenario.run.seed) for lp in hosted}
        self.k_meas = {lp.index: keys.measurement(run_id, lp.name) for lp in hosted}
        self.k_state = {lp.index: keys.state(run_id, lp.name) for lp in hosted}
        self.k_event = keys.channel_event(run_id)
        self.held: dict[int, dict[int, Advance]] = {i: {} for i in self.plants}
        # real time: measurements to send at the start of their tick, (wall ns, loop, adv)
        self.period_ns = scenario.run.tick_period_ns if scenario.run.realtime else 0
        self.due: list[tuple[int, int, Advance]] = []
        node.context = RunContext.of(scenario, run_id=run_id)
        for lp in hosted:
            node.subscribe(keys.advance(run_id, lp.name), Advance)
        node.subscribe(keys.run_stop(run_id), RunStop)
        node.will_publish(self.k_meas.values())

    def on_advance(self, adv: Advance) -> None:
        plant = self.plants[adv.loop]
        if adv.t_apply < plant.pos or adv.t_apply in self.held[adv.loop]:
            self.node.protocol_error(
                keys.advance(self.node.run_id, plant.loop.name),
                f"an advance from t={adv.t_apply} again (applied up to t={plant.pos})",
            )
            return
        if adv.t_apply != plant.pos:  # it overtook the one before it: apply that first
            self.held[adv.loop][adv.t_apply] = adv
            return
        while adv is not None:
            now = time.time_ns()
            for state, events in plant.advance(adv, now):
                self.node.log(self.k_state[adv.loop], state)
                self.node.log_all((self.k_event, ev) for ev in events)
            if adv.granted:
                at = adv.solve_deadline_ns - self.period_ns if self.period_ns else 0
                if at > time.time_ns():
                    heapq.heappush(self.due, (at, adv.loop, adv))
                else:
                    self.measure(adv)
            adv = self.held[adv.loop].pop(plant.pos, None)

    def measure(self, adv: Advance) -> None:
        plant = self.plants[adv.loop]
        self.node.publish(
            self.k_meas[adv.loop], plant.measurement(adv.t, time.time_ns(), adv.solve_deadline_ns)
        )

    def due_in(self) -> float | None:
        """Seconds until the next measurement is due (real time), None if none waits."""
        return max(0.0, (self.due[0][0] - time.time_ns()) / 1e9) if self.due else None

    def measure_due(self) -> None:
        """Send every measurement whose tick has started."""
        now = time.time_ns()
        while self.due and self.due[0][0] <= now:
            self.measure(heapq.heappop(self.due)[2])

    def applied(self) -> int:
        """Every hosted loop has applied the ticks before this one."""
        return min(p.pos for p in self.plants.values())


def serve(*, scenario: sc.Scenario, run_id: str, loops: list[str], node: Node) -> int:
    plant = PlantNode(scenario, run_id, loops, node)
    node.watch()
    node.join(scenario, [f"plant/{n}" for n in loops])
    node.need({"scheduler"})
    node.status(NodeState.READY, f"loops={','.join(loops)}")
    stop: RunStop | None = None
    stop_by = 0.0
    try:
        while stop is None or plant.applied() < stop.ticks_done:
            wait = IDLE_TIMEOUT_S if stop is None else max(0.0, stop_by - time.monotonic())
            due = plant.due_in()
            item = node.next(wait if due is None else min(wait, due))
            if item is None and plant.due:
                with node.batching():
                    plant.measure_due()
                continue
            if item is None:
                if stop is not None:  # an Advance before the RunStop never came
                    log.warning(
                        "%s: stopping at t=%d; the run stopped at t=%d",
                        node.node,
                        plant.applied(),
                        stop.ticks_done,
                    )
                    break
                raise NcsError(
                    f"{node.node}: no message from the scheduler for {IDLE_TIMEOUT_S:.0f} s"
                )
            with node.batching():  # the measurements of what is waiting: one put
                plant.measure_due()
                while item is not None:
                    msg = item[1]
                    if isinstance(msg, Advance):
                        plant.on_advance(msg)
                    elif isinstance(msg, RunStop):
                        # the RunStop may overtake the last Advances (other key): apply
                        # every tick the run did before stopping, for at most STOP_DRAIN_S
                        stop, stop_by = msg, time.monotonic() + STOP_DRAIN_S
                        node.need(())  # the scheduler may leave now
                        if msg.reason != "completed":
                            break
                    item = node.next(0.0)
            if stop is not None and stop.reason != "completed":
                break
        reason = stop.reason if stop is not None else "?"
        ok = node.finish(NodeState.DONE, f"stopped at t={plant.applied()}: {reason}")
        return EXIT_OK if ok else EXIT_FAILED
    except Stop:
        node.finish(NodeState.DONE, f"interrupted after t={plant.applied()}")
        return EXIT_INTERRUPTED
    except Lost as exc:
        node.finish(NodeState.FAILED, f"{exc}; stopped at t={plant.applied()}")
        log.error("%s: %s", node.node, exc)
        return EXIT_FAILED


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
