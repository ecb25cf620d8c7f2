"""The controller process: Algorithms 1-3 for one or more loops on the bus (spec §4, §5).

Each measurement of a hosted loop gets exactly one reply: a time-stamped
sequence with its solver statistics, or "grant unused". Except when the
controller is behind real time: of the measurements of a loop waiting in its
inbox only the newest is answered, each older one becomes a
``SKIPPED_MEASUREMENT`` channel event (its reply would miss its deadline
anyway, and answering every one let a controller fall seconds behind, its
plant running on fallbacks, states diverging and solves getting slower). In
lockstep a loop's next measurement comes only after its reply, so nothing is
ever skipped there. In real time no solve runs past the end of its measurement's tick
(``solve_deadline_ns``): it is cut and answered with the tail of the plan, or nothing,
counted as ``DEADLINE_CUT``. Logic: controller_node.core.
"""

from __future__ import annotations

import argparse
import logging
import time

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import IDLE_TIMEOUT_S, Lost, Node, Stop
from controller_node.core import ControllerLoop, guard_event
from schemas import keys
from schemas import scenario as sc
from schemas.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, NcsError
from schemas.messages import ChannelEvent, ChannelEventKind, Measurement, NodeState, RunStop
from schemas.validate import RunContext

log = logging.getLogger(__name__)

# real time: replies held for a batch go out once the oldest waited this long (the time of
# about one small solve): trivial answers ("grant unused") still share a message, and loops
# answered first need not wait for the others' solves. In lockstep the answers to what
# arrived together leave together, one message per kind: a process that hosts several loops
# pays per tick, not per loop and tick.
SEND_AFTER_NS = 200_000


def serve(
    *,
    scenario: sc.Scenario,
    run_id: str,
    loops: list[str],
    node: Node,
    solver: str = "sqp",
) -> int:
    hosted = [scenario.loop(n) for n in loops]
    realtime = scenario.run.realtime
    ctrls = {lp.index: ControllerLoop(lp, solver=solver, deadlines=realtime) for lp in hosted}
    if realtime:  # the first solves of a loop, not inside its first ticks
        for ctrl in ctrls.values():
            ctrl.prime()
    k_reply = {lp.index: keys.reply(run_id, lp.name) for lp in hosted}
    node.context = RunContext.of(scenario, run_id=run_id)
    for lp in hosted:
        node.subscribe(keys.measurement(run_id, lp.name), Measurement)
    node.subscribe(keys.run_stop(run_id), RunStop)
    node.will_publish(k_reply.values())
    node.watch()
    node.join(scenario, [f"controller/{lp.name}" for lp in hosted])
    node.need({"scheduler"})
    node.status(NodeState.READY, f"loops={','.join(loops)}")
    handled = skipped = 0
    last: dict[int, int] = {}  # loop -> the tick of the last measurement answered
    k_event = keys.channel_event(run_id)
    try:
        while True:
            item = node.next(IDLE_TIMEOUT_S)
            if item is None:
                raise NcsError(f"{node.node}: no message for {IDLE_TIMEOUT_S:.0f} s")
            batch = [item[1]]
            while (more := node.next(0.0)) is not None:  # everything already waiting
                batch.append(more[1])
            newest = newest_per_loop(batch)
            passed: dict[int, list[int]] = {}  # loop -> ticks of measurements skipped now
            stop = None
            with node.batching():  # the replies to what was waiting: one put
                for msg in batch:
                    if isinstance(msg, Measurement):
                        if msg.t <= last.get(msg.loop, -1) or newest[msg.loop] is not msg:
                            # older than one answered, or than one waiting: answered no more
                            passed.setdefault(msg.loop, []).append(msg.t)
                            continue
                        reply = ctrls[msg.loop].on_measurement(msg, time.time_ns())
                        node.publish(k_reply[msg.loop], reply)
                        if (ev := guard_event(reply)) is not None:
                            node.log(k_event, ev)
                        last[msg.loop] = msg.t
                        handled += 1
                        if realtime:  # as solves finish (see SEND_AFTER_NS)
                            node.send_held(older_than_ns=SEND_AFTER_NS)
                    elif isinstance(msg, RunStop):
                        stop = msg
                        node.need(())  # the scheduler may leave now
                        break
                for loop, ticks in passed.items():  # one event per loop and drain
                    skipped += len(ticks)
                    node.log(k_event, skipped_event(loop, ticks, newest[loop].t))
            if stop is not None:  # after the batch went out, so that the counts hold it
                ok = node.finish(
                    NodeState.DONE,
                    f"{handled} measurements handled, {skipped} skipped: {stop.reason}",
                )
                return EXIT_OK if ok else EXIT_FAILED
    except Stop:
        node.finish(NodeState.DONE, f"interrupted after {handled} measurements")
        return EXIT_INTERRUPTED
    except Lost as exc:
        node.finish(NodeState.FAILED, f"{exc}; {handled} measurements handled")
        log.error("%s: %s", node.node, exc)
        return EXIT_FAILED


def newest_per_loop(batch: list) -> dict[int, Measurement]:
    """loop -> the measurement to answer among ``batch`` (messages in arrival order): the
    one of the latest tick; every other measurement of that loop in it is skipped."""
    newest: dict[int, Measurement] = {}
    for m in batch:
        if isinstance(m, Measurement) and (m.loop not in newest or m.t >= newest[m.loop].t):
            newest[m.loop] = m
    return newest


def skipped_event(loop: int, ticks: list[int], newer_t: int) -> ChannelEvent:
    """One event for the measurements of ``loop`` at ``ticks`` that the controller skipped
    at once (logging each on its own was itself a cost that grew with the backlog)."""
    ticks = sorted(ticks)
    span = f"t={ticks[0]}" if len(ticks) == 1 else f"{len(ticks)} of t={ticks[0]}..{ticks[-1]}"
    return ChannelEvent(
        t=ticks[0],
        stamp_ns=time.time_ns(),
        loop=loop,
        kind=ChannelEventKind.SKIPPED_MEASUREMENT,
        detail=f"measurements {span} skipped: t={newer_t} was answered (or had been)",
        ticks=tuple(ticks),
    )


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
