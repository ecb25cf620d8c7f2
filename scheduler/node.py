"""The scheduler process: owns the channel and the clock of a run (spec §5).

Per tick: publish ``Tick`` (the slot's grants), collect the controllers'
replies to the grants, pass them through the channel (drops, delays), publish
``Apply`` with the sequences due, and, in real time, make sure every loop's
``PlantState`` arrives within the tick (see ``SchedulerRun.tick``).

Clock modes (one ``Clock`` object):

* lockstep: the next phase starts as soon as the previous one is complete;
  deterministic, as fast as the nodes are. A missing reply is an error after
  ``--reply-timeout`` seconds.
* realtime: tick ``t`` starts at ``t * tick_period``; replies must arrive
  within ``deadline_fraction`` of the period. A late reply is a deadline miss
  (counted, logged as a channel event with its lateness) and is delivered with
  the next ``Apply``; the plant keeps applying its buffer meanwhile. A reply
  that has not come ``GIVE_UP_S`` (1 s) after its tick never arrived: one miss,
  logged then; should it come after all, it is dropped.

Liveliness: before tick 0 every loop's plant and controller and the recorder
must be alive; a token that vanishes mid-run ends the run with an error that
names the node.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections import deque

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import READY_PREFIX, Node, Stop, run_nodes
from scheduler.channel import ChannelCore, event
from scheduler.clock import Clock
from schemas import keys
from schemas import scenario as sc
from schemas.errors import RunError
from schemas.messages import (
    ChannelEventKind,
    ControllerReply,
    NodeState,
    PlantState,
    RunStart,
    RunStop,
)
from schemas.versions import versions

log = logging.getLogger(__name__)

GIVE_UP_S = 1.0  # real time: a reply this late after its tick is taken as never arriving


class SchedulerRun:
    """One run's clock loop on the bus; ``run()`` returns the exit code (see ``serve``)."""

    def __init__(
        self,
        *,
        scenario: sc.Scenario,
        run_id: str,
        node: Node,
        ticks: int,
        clock: Clock,
        reply_timeout_s: float,
    ) -> None:
        self.scenario, self.run_id, self.node = scenario, run_id, node
        self.ticks, self.clock, self.reply_timeout_s = ticks, clock, reply_timeout_s
        self.channel = ChannelCore(scenario.channel, seed=scenario.run.seed)
        self.names = [lp.name for lp in scenario.loops]
        self.k_tick, self.k_apply = keys.tick(run_id), keys.apply(run_id)
        self.k_event = keys.channel_event(run_id)
        self.need = run_nodes(scenario)
        self.need_ready = {READY_PREFIX + n for n in self.need}
        self.prefix = keys.liveliness(run_id, "x")[:-1]
        self.alive: set[str] = set()
        self.started = False
        self.t = -1
        self.misses = 0
        self.late: list[ControllerReply] = []  # replies after their deadline, sent next tick
        self.overdue: set[tuple[int, int]] = set()  # (loop, t) whose reply missed its deadline
        self.overdue_order: deque[tuple[int, int]] = deque()  # the same, oldest grant first
        # real time: a reply not in GIVE_UP_S after its tick never arrived; one that comes
        # even later (its grant at or before this tick) is dropped, its miss counted already
        self.given_up_to = -1
        self.give_up_ticks = (
            max(1, math.ceil(GIVE_UP_S * 1e9 / clock.period_ns)) if clock.realtime else 0
        )
        self.states: dict[int, set[int]] = {}  # tick -> loops whose PlantState arrived
        self.closed = -1  # real time: the last tick whose states were collected
        node.subscribe(keys.every_loop(run_id, "reply"), ControllerReply)
        if clock.realtime:  # in lockstep the replies pace the run (see tick)
            node.subscribe(keys.every_loop(run_id, "state"), PlantState)
        node.watch_liveliness(keys.every_liveliness(run_id))

    # -- helpers

    def _event(self, loop: int, kind: ChannelEventKind, detail: str, **kw) -> None:
        self.node.publish(self.k_event, event(self.t, time.time_ns(), loop, kind, detail, **kw))

    def _alive(self, payload) -> None:
        key, up = payload
        who = key[len(self.prefix) :]
        if up:
            self.alive.add(who)
        elif who in self.alive:
            self.alive.discard(who)
            if self.started and who in self.need:
                raise RunError(
                    f"node {who} disappeared at t={self.t} (its process died or "
                    "lost the network); the run cannot go on"
                )

    def _limit_ns(self, realtime_deadline_ns: int) -> int:
        if self.clock.realtime:
            return realtime_deadline_ns
        return time.monotonic_ns() + int(self.reply_timeout_s * 1e9)

    def _next(self, limit_ns: int):
        """The next bus message before ``limit_ns`` (liveliness handled here), or None."""
        while True:
            item = self.node.next(max(0, limit_ns - time.monotonic_ns()) / 1e9)
            if item is None or item[0] != "__alive__":
                return item
            self._alive(item[1])

    def _late_reply(self, msg: ControllerReply) -> None:
        """A reply after its grant's deadline: one miss with its lateness, sent next tick."""
        if msg.t <= self.given_up_to and (msg.loop, msg.t) not in self.overdue:
            log.debug("dropped the reply of loop %d to t=%d: given up", msg.loop, msg.t)
            return
        self.overdue.discard((msg.loop, msg.t))
        self.misses += 1
        lateness = self.node.arrived_ns - self.clock.reply_deadline_ns(msg.t)
        self._event(
            msg.loop,
            ChannelEventKind.DEADLINE_MISS,
            f"reply of loop {msg.loop} to the grant at t={msg.t} arrived late",
            lateness_ns=max(0, lateness),
        )
        self.late.append(msg)

    # -- phases

    def wait_ready(self, timeout_s: float) -> None:
        """Join the run, then wait until every node has seen every other (all ready)."""
        self.node.join(self.scenario, timeout_s=timeout_s)
        deadline = time.monotonic() + timeout_s
        while not self.need_ready <= self.alive:
            item = self.node.next(max(0.0, deadline - time.monotonic()))
            if item is None:
                missing = ", ".join(sorted(self.need_ready - self.alive))
                raise RunError(f"timed out after {timeout_s:.0f} s waiting for: {missing}")
            if item[0] == "__alive__":
                self._alive(item[1])

    def collect_replies(self, granted: tuple[int, ...]) -> dict[int, ControllerReply]:
        t, waiting, replies = self.t, set(granted), {}
        limit = self._limit_ns(self.clock.reply_deadline_ns(t))
        while waiting:
            item = self._next(limit)
            if item is None:
                if not self.clock.realtime:
                    name = self.names[min(waiting)]
                    raise RunError(
                        f"no reply from controller/{name} to the grant at t={t} within "
                        f"{self.reply_timeout_s:.0f} s (nor, then, a measurement from "
                        f"plant/{name})"
                    )
                for i in sorted(waiting):  # counted when they arrive, or when given up
                    self.overdue.add((i, t))
                    self.overdue_order.append((i, t))
                break
            msg = item[1]
            if isinstance(msg, ControllerReply):
                # in real time, what arrived after the deadline is late even if it is only
                # read now (the scheduler itself may be behind)
                on_time = (
                    not self.clock.realtime
                    or self.node.arrived_ns <= self.clock.reply_deadline_ns(msg.t)
                )
                if msg.t == t and msg.loop in waiting and on_time:
                    waiting.discard(msg.loop)
                    replies[msg.loop] = msg
                else:
                    if msg.t == t:
                        waiting.discard(msg.loop)
                    self._late_reply(msg)
            elif isinstance(msg, PlantState):
                self._state(msg)
        return replies

    def give_up(self, before: int) -> None:
        """Every reply still missing to a grant before tick ``before`` never arrived: one
        miss each, now (not all at the end of the run, and the set stays small)."""
        while self.overdue_order and self.overdue_order[0][1] < before:
            loop, t = self.overdue_order.popleft()
            self.given_up_to = max(self.given_up_to, t)
            if (loop, t) in self.overdue:
                self.overdue.discard((loop, t))
                self._never_arrived(loop, t, f"not within {GIVE_UP_S:g} s")

    def _never_arrived(self, loop: int, t: int, why: str) -> None:
        self.misses += 1
        self._event(
            loop,
            ChannelEventKind.DEADLINE_MISS,
            f"reply of loop {loop} to the grant at t={t} never arrived ({why})",
        )

    def _state(self, msg: PlantState) -> None:
        if msg.t > self.closed:  # a state after its tick was closed is a miss already counted
            self.states.setdefault(msg.t, set()).add(msg.loop)

    def collect_states(self, t: int) -> None:
        """Real time: wait until the end of tick ``t`` for every loop's PlantState of it
        (some may have come already); each one missing is a deadline miss."""
        L = len(self.names)
        limit = self.clock.state_deadline_ns(t)
        while len(self.states.get(t, ())) < L:
            item = self._next(limit)
            if item is None:
                missing = [i for i in range(L) if i not in self.states.get(t, ())]
                self.misses += len(missing)
                for i in missing:
                    self._event(
                        i,
                        ChannelEventKind.DEADLINE_MISS,
                        f"plant of loop {i} did not report t={t} within the tick",
                    )
                break
            msg = item[1]
            if isinstance(msg, PlantState):
                self._state(msg)
            elif isinstance(msg, ControllerReply):
                self._late_reply(msg)
        self.states.pop(t, None)
        self.closed = t

    def tick(self, t: int) -> None:
        """One tick. In real time every tick is closed (every PlantState in) before the
        next starts, so that a late plant is a miss of its own tick. In lockstep the
        scheduler does not listen to PlantState at all: a plant node applies ``t - 1``
        before it measures ``t`` (it holds a Tick until the Apply before it), so the
        replies of ``t`` already prove that the granted plants are done with ``t - 1``;
        a plant that is not granted may lag (its messages wait, in order, in its inbox),
        and its final state still reaches the recorder before the plant's final count.
        Waiting for the states cost a network hop per tick, then one message per loop
        and tick that woke the scheduler while it waited for the replies."""
        self.t = t
        if self.clock.realtime:
            self.clock.wait_until(self.clock.tick_start_ns(t))
        tick, evs = self.channel.begin(t, time.time_ns())
        self.node.publish(self.k_tick, tick)
        for ev in evs:
            self.node.publish(self.k_event, ev)
        if self.clock.realtime:
            self.give_up(t - self.give_up_ticks)
        late, self.late = self.late, []
        replies = self.collect_replies(tick.granted)
        events: list = []  # the channel's events go out after the Apply the plants wait for
        for r in late:
            events += self.channel.submit(r, t, time.time_ns())
        for i in sorted(replies):
            events += self.channel.submit(replies[i], t, time.time_ns())
        self.node.publish(self.k_apply, self.channel.apply(t, time.time_ns()))
        with self.node.batching():
            for ev in events:
                self.node.publish(self.k_event, ev)
        if self.clock.realtime:
            self.collect_states(t)

    def run(self, ready_timeout_s: float) -> int:
        self.wait_ready(ready_timeout_s)
        sc_, clock = self.scenario, self.clock
        self.node.status(NodeState.RUNNING, f"{len(self.names)} loops, {self.ticks} ticks")
        self.node.publish(
            keys.run_start(self.run_id),
            RunStart(
                run_id=self.run_id,
                scenario_path=sc_.path,
                scenario_toml=sc_.text,
                seed=sc_.run.seed,
                mode="realtime" if clock.realtime else "lockstep",
                ticks=self.ticks,
                tick_period_ns=clock.period_ns,
                loops=tuple(self.names),
                versions=versions(),
                stamp_ns=time.time_ns(),
            ),
        )
        self.started = True
        reason, detail = "completed", ""
        clock.start()
        try:
            for t in range(self.ticks):
                self.tick(t)
        except Stop:
            reason, detail = "interrupted", f"stopped by signal at t={self.t}"
        except RunError as exc:
            reason, detail = "failed", str(exc)
        for loop, t in sorted(self.overdue):
            self._never_arrived(loop, t, "by the end of the run")
        done = self.t + 1 if reason == "completed" else self.t
        self.node.publish(
            keys.run_stop(self.run_id),
            RunStop(stamp_ns=time.time_ns(), ticks_done=done, reason=reason, detail=detail),
        )
        self.node.status(
            NodeState.DONE if reason == "completed" else NodeState.FAILED,
            f"{reason} at t={self.t}; deadline misses {self.misses}. {detail}".strip(),
        )
        if reason == "failed":
            raise RunError(detail)
        return 0 if reason == "completed" else 130


def serve(
    *,
    scenario: sc.Scenario,
    run_id: str,
    node: Node,
    ticks: int,
    clock: Clock,
    ready_timeout_s: float = 60.0,
    reply_timeout_s: float = 30.0,
) -> int:
    """Wait until every node is alive, run ``ticks`` ticks, publish RunStop; exit code."""
    return SchedulerRun(
        scenario=scenario,
        run_id=run_id,
        node=node,
        ticks=ticks,
        clock=clock,
        reply_timeout_s=reply_timeout_s,
    ).run(ready_timeout_s)


def main(argv: list[str] | None = None) -> int:

    p = argparse.ArgumentParser(prog="ncs-scheduler", description=__doc__.splitlines()[0])
    add_network_flags(p)
    p.add_argument("--ticks", type=int, help="number of ticks (default: [run] ticks)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="default: [run] mode")
    p.add_argument(
        "--tick-period",
        type=float,
        metavar="S",
        help="real time tick period in seconds (default: [run] tick_period_s)",
    )
    p.add_argument(
        "--deadline-fraction",
        type=float,
        default=0.5,
        help="real time: replies are due this fraction of a period after the tick",
    )
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S")
    p.add_argument(
        "--reply-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="lockstep: a missing reply or state is an error after this long",
    )
    args = p.parse_args(argv)

    def work(*, scenario: sc.Scenario, node: Node, loops: list[str]) -> int:
        mode = args.clock or scenario.run.mode
        period = args.tick_period or scenario.run.tick_period_s
        clock = Clock(
            period_ns=int(period * 1e9) if mode == "realtime" else 0,
            deadline_fraction=args.deadline_fraction,
        )
        return serve(
            scenario=scenario,
            run_id=args.run_id,
            node=node,
            ticks=args.ticks or scenario.run.ticks,
            clock=clock,
            ready_timeout_s=args.ready_timeout,
            reply_timeout_s=args.reply_timeout,
        )

    return node_main(args, role="scheduler", serve=work)


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
