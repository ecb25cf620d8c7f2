"""The scheduler process: owns the channel and the clock of a run (spec §5).

Per loop, the scheduler tells the loop's plant how far to go with an ``Advance`` (apply the
ticks ``t_apply .. t-1``, each with the sequences the channel delivers at it, then tick
``t`` begins, and if ``t`` grants the loop, measure); the plant's measurement goes to the
controller, whose reply comes back here, passes through the channel (drops, delays) and
goes out with the loop's next ``Advance``. Loops do not wait for each other: each is its
own group (:mod:`scheduler.channel` says why). The scheduler logs a ``Tick`` record for
every tick (the slot and its grants) when the first loop reaches it.

Clock modes (one ``Clock`` object):

* lockstep: a loop's next Advance goes out as soon as the reply it waits for is in, straight
  to the loop's next grant; deterministic, as fast as each loop's nodes are. No loop runs
  more than ``[run] max_lead`` ticks ahead of the slowest one (memory and the recorder's
  backlog stay bounded). A missing reply is an error after ``--reply-timeout`` seconds.
* realtime (:mod:`scheduler.realtime`): tick ``t`` starts at ``t * tick_period`` on one clock;
  a plant measures at the start of its granted tick on that clock, and the scheduler sends a
  loop's next Advance (its deliveries, and the next grant) as soon as the ticks before it are
  closed, normally right after the reply to the last grant. Replies are due
  ``deadline_fraction`` of a period after their tick; a late one is a deadline miss (counted,
  logged with its lateness) delivered at the first tick whose deadline it met; one that has
  not come ``GIVE_UP_S`` (1 s) after its tick never arrived. A granted Advance carries the
  end of its tick as ``solve_deadline_ns``: no solve runs past it (controller_node.algorithms,
  "Deadlines"), and the plant samples one period before it.

Liveliness: before tick 0 every loop's plant and controller and the recorder must be alive;
a token that vanishes mid-run ends the run (``RunStop`` "failed") naming the node.
"""

from __future__ import annotations

import argparse
import logging
import time

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import POLL_S, READY_PREFIX, Lost, Node, Stop, run_nodes
from scheduler.channel import ChannelCore, event
from scheduler.clock import Clock
from scheduler.realtime import RealtimeLoops
from schemas import keys
from schemas import scenario as sc
from schemas.errors import EXIT_INTERRUPTED, EXIT_OK, RunError
from schemas.messages import (
    ChannelEventKind,
    ControllerReply,
    NodeState,
    RunStart,
    RunStop,
)
from schemas.validate import RunContext
from schemas.versions import versions

log = logging.getLogger(__name__)

HEARTBEAT_S = 0.5  # the RUNNING status (with the tick every loop has reached) this often
# real time: tick 0 starts this long after the RunStart, so that the first Advances (sent at
# once) reach the plants before it and x(0) is measured on the tick like every other x(t)
REALTIME_LEAD_NS = 20_000_000


class SchedulerRun:
    """One run's clock loop on the bus; ``run()`` returns the exit code (see ``serve``)."""

    def __init__(
        self,
        *,
        scenario: sc.Scenario,
        run_id: str,
        node: Node,
        clock: Clock,
        reply_timeout_s: float,
    ) -> None:
        self.scenario, self.run_id, self.node = scenario, run_id, node
        self.ticks, self.clock, self.reply_timeout_s = scenario.run.ticks, clock, reply_timeout_s
        self.max_lead = scenario.run.max_lead
        self.names = [lp.name for lp in scenario.loops]
        L = len(self.names)
        self.channel = ChannelCore(scenario.channel, seed=scenario.run.seed, n_loops=L)
        self.k_tick = keys.tick(run_id)
        self.k_event = keys.channel_event(run_id)
        self.k_advance = [keys.advance(run_id, n) for n in self.names]
        self.need = run_nodes(scenario)
        self.need_ready = {READY_PREFIX + n for n in self.need}
        self.pos = [0] * L  # loop i has applied (or been told to apply) every tick < pos[i]
        self.search = [0] * L  # lockstep: loop i's next grant is at or after this tick
        self.waiting: dict[int, int] = {}  # loop -> the tick of the grant whose reply is due
        self.blocked: set[int] = set()  # lockstep: loops held at the lead bound
        self.done: set[int] = set()
        self.logged = 0  # Tick records logged: every t < logged
        self.t = -1  # real time: the current tick; lockstep: the slowest loop's position
        self.misses = 0
        self.next_beat = 0.0
        self.rt: RealtimeLoops | None = None
        node.context = RunContext.of(scenario, run_id=run_id)
        node.subscribe(keys.every_loop(run_id, "reply"), ControllerReply)
        node.watch()

    # -- helpers

    def _event(self, t: int, loop: int, kind: ChannelEventKind, detail: str, **kw) -> None:
        self.node.log(self.k_event, event(t, time.time_ns(), loop, kind, detail, **kw))

    def _log_ticks(self, upto: int) -> None:
        """The Tick records (and idle-slot events) of every tick < ``upto`` not logged yet."""
        while self.logged < min(upto, self.ticks):
            clock = self.clock  # a real-time tick is stamped with its start, on the wall clock
            stamp = clock.wall_ns(clock.tick_start_ns(self.logged)) if clock.realtime else 0
            tick, evs = self.channel.tick(self.logged, stamp or time.time_ns())
            self.node.log(self.k_tick, tick)
            self.node.log_all((self.k_event, ev) for ev in evs)
            self.logged += 1

    def _send_advance(self, i: int, t: int, granted: bool) -> None:
        self._log_ticks(t + 1)
        now = time.time_ns()
        deadline = 0
        if self.clock.realtime and t < self.ticks:  # the end of tick t, on the wall clock
            deadline = self.clock.wall_ns(self.clock.tick_start_ns(t + 1))
        adv = self.channel.advance(i, self.pos[i], t, granted, now, deadline)
        self.node.publish(self.k_advance[i], adv)
        self.pos[i] = t
        if granted:
            self.waiting[i] = t
        elif t >= self.ticks:
            self.done.add(i)

    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now >= self.next_beat:
            self.next_beat = now + HEARTBEAT_S
            # every loop has reached it, and its Tick record is logged (in real time a loop's
            # Advance may be ahead of the clock)
            self.node.status(NodeState.RUNNING, tick=max(0, min(min(self.pos), self.logged - 1)))

    def _next(self, limit_ns: int):
        """The next reply before ``limit_ns`` (heartbeats go out meanwhile), or None."""
        while True:
            self._heartbeat()
            left = max(0, limit_ns - time.monotonic_ns()) / 1e9
            item = self.node.next(min(left, HEARTBEAT_S))
            if item is not None:
                return item
            if time.monotonic_ns() >= limit_ns:
                return None

    # -- lockstep

    def _advance_lockstep(self, i: int) -> None:
        """Send loop ``i`` as far as it may go: to its next grant, the end of the run, or
        the lead bound (then it waits in ``blocked`` for the slowest loop)."""
        limit = min(self.ticks, min(self.pos) + self.max_lead)
        t, granted = self.channel.next_stop(i, self.search[i], limit)
        if t == self.pos[i] and not granted:  # at the lead bound already
            self.blocked.add(i)
            return
        self._send_advance(i, t, granted)
        self.search[i] = t + 1 if granted else t
        if not granted and t < self.ticks:
            self.blocked.add(i)

    def _unblock(self) -> None:
        for i in sorted(self.blocked):
            self.blocked.discard(i)
            self._advance_lockstep(i)

    def _reply_lockstep(self, msg: ControllerReply) -> None:
        i = msg.loop
        if self.waiting.get(i) != msg.t:
            self.node.protocol_error(
                keys.reply(self.run_id, self.names[i]),
                f"a reply of loop {i} to t={msg.t}, which is not the grant it waits for "
                f"({self.waiting.get(i)})",
            )
            return
        del self.waiting[i]
        self.node.log_all(
            (self.k_event, ev) for ev in self.channel.submit(msg, msg.t, time.time_ns())
        )
        self._advance_lockstep(i)
        self._unblock()

    def run_lockstep(self) -> None:
        with self.node.batching():
            for i in range(len(self.names)):
                self._advance_lockstep(i)
        while len(self.done) < len(self.names):
            limit = time.monotonic_ns() + int(self.reply_timeout_s * 1e9)
            item = self._next(limit)
            if item is None:
                waiting = ", ".join(
                    f"controller/{self.names[i]} (t={t})" for i, t in sorted(self.waiting.items())
                )
                raise RunError(
                    f"no reply within {self.reply_timeout_s:.0f} s from {waiting} (nor, then, "
                    "a measurement from its plant)"
                )
            with self.node.batching():  # what is waiting now: its advances go out together
                while item is not None:
                    if isinstance(item[1], ControllerReply):
                        self._reply_lockstep(item[1])
                    item = self.node.next(0.0)
            self.t = min(self.pos)

    # -- real time

    def run_realtime(self) -> None:
        """Real time (:mod:`scheduler.realtime`): a loop's next Advance leaves as soon as the
        ticks before its next grant are closed; replies are judged against their deadlines
        as they arrive; the scheduler wakes for replies and for the deadlines of the loops
        that wait for one."""
        rt = self.rt = RealtimeLoops(self.channel, self.clock, self.ticks, len(self.names))
        self._rt_advance(time.monotonic_ns())
        while not rt.finished:
            timer = rt.next_timer_ns(time.monotonic_ns())
            item = self._next(timer if timer is not None else time.monotonic_ns() + 10**9)
            now = time.monotonic_ns()
            evs = rt.give_up(now, time.time_ns())
            if item is not None and isinstance(item[1], ControllerReply):
                evs += rt.on_reply(item[1], self.node.arrived_ns, time.time_ns())
            self.t = rt.tick_at(now)
            self._log_ticks(min(self.t + 1, self.ticks))
            self.node.log_all((self.k_event, ev) for ev in evs)
            self._rt_advance(now)
        # the replies the run still waits for when its last tick ends are misses
        self.node.sleep_until(self.clock.reply_deadline_ns(self.ticks - 1))
        while (item := self.node.next(0.0)) is not None:
            if isinstance(item[1], ControllerReply):
                evs = rt.on_reply(item[1], self.node.arrived_ns, time.time_ns())
                self.node.log_all((self.k_event, ev) for ev in evs)
        self.node.log_all((self.k_event, ev) for ev in rt.at_end(time.time_ns()))
        self._log_ticks(self.ticks)
        self.t = self.ticks
        self.misses = rt.misses

    def _rt_advance(self, now_ns: int) -> None:
        """Every loop whose next ticks are closed gets its Advance (one put per kind)."""
        rt = self.rt
        with self.node.batching():
            for i in range(len(self.names)):
                step = rt.step(i, now_ns)
                if step is None:
                    continue
                deadline = rt.deadline_wall_ns(step.t) if step.granted else 0
                adv = self.channel.advance(i, step.t_apply, step.t, step.granted,
                                           time.time_ns(), deadline)  # fmt: skip
                self.node.publish(self.k_advance[i], adv)
                self.pos[i] = step.t

    # -- the run

    def wait_ready(self, timeout_s: float) -> None:
        """Join the run, then wait until every node has seen every other (all ready)."""
        self.node.will_publish(self.k_advance)
        self.node.join(self.scenario, timeout_s=timeout_s)
        deadline = time.monotonic() + timeout_s
        while not self.need_ready <= self.node.alive:
            if time.monotonic() > deadline:
                missing = ", ".join(sorted(self.need_ready - self.node.alive))
                raise RunError(f"timed out after {timeout_s:.0f} s waiting for: {missing}")
            self.node.next(POLL_S)

    def run(self, ready_timeout_s: float) -> int:
        self.wait_ready(ready_timeout_s)
        self.node.need(self.need)  # from now on a vanished node ends the run
        sc_, clock = self.scenario, self.clock
        self.node.status(NodeState.RUNNING, f"{len(self.names)} loops, {self.ticks} ticks")
        self.node.publish(
            keys.run_start(self.run_id),
            RunStart(
                run_id=self.run_id,
                scenario_path=sc_.origin,
                scenario_toml=sc_.text,
                seed=sc_.run.seed,
                mode=sc_.run.mode,
                ticks=self.ticks,
                tick_period_ns=sc_.run.tick_period_ns,
                loops=tuple(self.names),
                versions=versions(),
                stamp_ns=time.time_ns(),
            ),
        )
        reason, detail = "completed", ""
        clock.start(REALTIME_LEAD_NS if clock.realtime else 0)
        try:
            if clock.realtime:
                self.run_realtime()
            else:
                self.run_lockstep()
        except Stop:
            reason, detail = "interrupted", f"stopped by signal at t={max(self.t, 0)}"
        except Lost as exc:
            reason, detail = "failed", f"{exc} at t={max(self.t, 0)}; the run cannot go on"
        except RunError as exc:
            reason, detail = "failed", str(exc)
        done = self.ticks if reason == "completed" else min(self.pos)
        self.node.publish(
            keys.run_stop(self.run_id),
            RunStop(stamp_ns=time.time_ns(), ticks_done=done, reason=reason, detail=detail),
        )
        self.node.need(())  # the others leave now
        ok = self.node.finish(
            NodeState.DONE if reason == "completed" else NodeState.FAILED,
            f"{reason} at t={done}; deadline misses {self.misses}. {detail}".strip(),
        )
        if reason == "failed":
            raise RunError(detail)
        if reason == "interrupted":
            return EXIT_INTERRUPTED
        if not ok:
            raise RunError("the recorder did not confirm that it holds every message")
        return EXIT_OK


def serve(
    *,
    scenario: sc.Scenario,
    run_id: str,
    node: Node,
    ready_timeout_s: float = 60.0,
    reply_timeout_s: float = 30.0,
) -> int:
    """Wait until every node is alive, run the scenario's ticks, publish RunStop; exit code."""
    return SchedulerRun(
        scenario=scenario,
        run_id=run_id,
        node=node,
        clock=Clock.of(scenario.run),
        reply_timeout_s=reply_timeout_s,
    ).run(ready_timeout_s)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ncs-scheduler", description=__doc__.splitlines()[0])
    add_network_flags(p)
    p.add_argument(
        "--reply-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="lockstep: a missing reply is an error after this long",
    )
    args = p.parse_args(argv)

    def work(*, scenario: sc.Scenario, node: Node, loops: list[str]) -> int:
        return serve(
            scenario=scenario,
            run_id=args.run_id,
            node=node,
            ready_timeout_s=args.ready_timeout,
            reply_timeout_s=args.reply_timeout,
        )

    return node_main(args, role="scheduler", serve=work)


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
