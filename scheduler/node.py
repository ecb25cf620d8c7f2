"""The scheduler process: owns the channel and the clock of a run (spec §5).

Per tick: publish ``Tick`` (the slot's grants), collect the controllers'
replies to the grants, pass them through the channel (drops, delays), publish
``Apply`` with the sequences due, then wait for every loop's ``PlantState``.

Clock modes (one ``Clock`` object):

* lockstep: the next phase starts as soon as the previous one is complete;
  deterministic, as fast as the nodes are. A missing reply is an error after
  ``--reply-timeout`` seconds.
* realtime: tick ``t`` starts at ``t * tick_period``; replies must arrive
  within ``deadline_fraction`` of the period. A late reply is a deadline miss
  (counted, logged as a channel event with its lateness) and is delivered with
  the next ``Apply``; the plant keeps applying its buffer meanwhile.

Liveliness: before tick 0 every loop's plant and controller and the recorder
must be alive; a token that vanishes mid-run ends the run with an error that
names the node.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass

from ncs.net import add_network_flags, net_config
from ncs.node import Node, Stop
from scheduler.core import ChannelCore, event
from schemas import keys
from schemas import scenario as sc
from schemas.errors import NcsError, RunError
from schemas.messages import (
    ChannelEventKind,
    ControllerReply,
    NodeState,
    PlantState,
    RunStart,
    RunStop,
)

log = logging.getLogger(__name__)


@dataclass
class Clock:
    """Pacing of ticks: lockstep (period 0) or real time with a period in ns."""

    period_ns: int = 0
    deadline_fraction: float = 0.5
    t0_ns: int = 0

    @property
    def realtime(self) -> bool:
        return self.period_ns > 0

    def start(self) -> None:
        self.t0_ns = time.monotonic_ns()

    def tick_start_ns(self, t: int) -> int:
        return self.t0_ns + t * self.period_ns

    def wait_until(self, t_ns: int) -> None:
        while (left := t_ns - time.monotonic_ns()) > 0:
            time.sleep(min(left / 1e9, 0.05))

    def reply_deadline_ns(self, t: int) -> int:
        return self.tick_start_ns(t) + int(self.period_ns * self.deadline_fraction)

    def state_deadline_ns(self, t: int) -> int:
        return self.tick_start_ns(t + 1)


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("ncs-cosim", "eclipse-zenoh", "casadi", "numpy", "mcap", "protobuf",
                "rerun-sdk"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def required_nodes(scenario: sc.Scenario, *, recorder: bool = True) -> set[str]:
    need = {f"{role}/{lp.name}" for lp in scenario.loops for role in ("plant", "controller")}
    return need | ({"recorder"} if recorder else set())


def serve(*, scenario: sc.Scenario, run_id: str, node: Node, ticks: int, clock: Clock,
          ready_timeout_s: float = 60.0, reply_timeout_s: float = 30.0,
          recorder: bool = True) -> int:
    seed = scenario.run.seed
    channel = ChannelCore(scenario.channel, seed=seed)
    L = len(scenario.loops)
    names = [lp.name for lp in scenario.loops]
    k_tick, k_apply, k_event = keys.tick(run_id), keys.apply(run_id), keys.channel_event(run_id)
    node.subscribe(keys.every_loop(run_id, "reply"), ControllerReply)
    node.subscribe(keys.every_loop(run_id, "state"), PlantState)
    node.watch_liveliness(keys.every_liveliness(run_id))
    node.token()
    alive: set[str] = set()
    prefix = keys.liveliness(run_id, "x")[:-1]
    need = required_nodes(scenario, recorder=recorder)

    def handle_alive(payload) -> None:
        key, up = payload
        who = key[len(prefix):]
        if up:
            alive.add(who)
        elif who in alive:
            alive.discard(who)
            if started and who in need:
                raise RunError(f"node {who} disappeared at t={t} (its process died or lost "
                               "the network); the run cannot go on")

    started = False
    t = -1
    deadline = time.monotonic() + ready_timeout_s
    while not need <= alive:
        item = node.next(max(0.0, deadline - time.monotonic()))
        if item is None:
            missing = ", ".join(sorted(need - alive))
            raise RunError(f"timed out after {ready_timeout_s:.0f} s waiting for: {missing}")
        if item[0] == "__alive__":
            handle_alive(item[1])
    node.status(NodeState.RUNNING, f"{L} loops, {ticks} ticks")
    node.publish(keys.run_start(run_id), RunStart(
        run_id=run_id, scenario_path=scenario.path, scenario_toml=scenario.text, seed=seed,
        mode="realtime" if clock.realtime else "lockstep", ticks=ticks,
        tick_period_ns=clock.period_ns, loops=tuple(names), versions=versions(),
        stamp_ns=time.time_ns()))
    started = True
    misses = 0
    late: list[ControllerReply] = []
    reason, detail = "completed", ""
    clock.start()
    try:
        for t in range(ticks):
            if clock.realtime:
                clock.wait_until(clock.tick_start_ns(t))
            tick, evs = channel.begin(t, time.time_ns())
            node.publish(k_tick, tick)
            for ev in evs:
                node.publish(k_event, ev)
            for r in late:  # replies that missed an earlier deadline go out now
                for ev in channel.submit(r, t, time.time_ns()):
                    node.publish(k_event, ev)
            late = []
            waiting = set(tick.granted)
            replies: dict[int, ControllerReply] = {}
            limit = (clock.reply_deadline_ns(t) if clock.realtime
                     else time.monotonic_ns() + int(reply_timeout_s * 1e9))
            while waiting:
                item = node.next(max(0, limit - time.monotonic_ns()) / 1e9)
                if item is None:
                    if not clock.realtime:
                        raise RunError(f"no reply from controller/{names[min(waiting)]} to the "
                                       f"grant at t={t} within {reply_timeout_s:.0f} s")
                    break
                key, msg = item
                if key == "__alive__":
                    handle_alive(msg)
                elif isinstance(msg, ControllerReply):
                    if msg.t == t and msg.loop in waiting:
                        waiting.discard(msg.loop)
                        replies[msg.loop] = msg
                    else:
                        misses += 1
                        late_ns = time.monotonic_ns() - clock.reply_deadline_ns(msg.t)
                        node.publish(k_event, event(
                            t, time.time_ns(), msg.loop, ChannelEventKind.DEADLINE_MISS,
                            f"reply of loop {msg.loop} to the grant at t={msg.t} arrived late",
                            lateness_ns=max(0, late_ns)))
                        late.append(msg)
            for i in sorted(replies):
                for ev in channel.submit(replies[i], t, time.time_ns()):
                    node.publish(k_event, ev)
            for i in sorted(waiting):  # real time only: replies that are not there yet
                node.publish(k_event, event(t, time.time_ns(), i, ChannelEventKind.DEADLINE_MISS,
                                            f"no reply of loop {i} by the deadline of t={t}"))
            node.publish(k_apply, channel.apply(t, time.time_ns()))
            states = set()
            limit = (clock.state_deadline_ns(t) if clock.realtime
                     else time.monotonic_ns() + int(reply_timeout_s * 1e9))
            while len(states) < L:
                item = node.next(max(0, limit - time.monotonic_ns()) / 1e9)
                if item is None:
                    missing = [names[i] for i in range(L) if i not in states]
                    if not clock.realtime:
                        raise RunError(f"no state from plant/{missing[0]} for t={t} within "
                                       f"{reply_timeout_s:.0f} s")
                    misses += len(missing)
                    for i in range(L):
                        if i not in states:
                            node.publish(k_event, event(
                                t, time.time_ns(), i, ChannelEventKind.DEADLINE_MISS,
                                f"plant of loop {i} did not report t={t} within the tick"))
                    break
                key, msg = item
                if key == "__alive__":
                    handle_alive(msg)
                elif isinstance(msg, PlantState) and msg.t == t:
                    states.add(msg.loop)
                elif isinstance(msg, ControllerReply):
                    late.append(msg)  # a reply after Apply: handled as late next tick
                    misses += 1
                    node.publish(k_event, event(
                        t, time.time_ns(), msg.loop, ChannelEventKind.DEADLINE_MISS,
                        f"reply of loop {msg.loop} to the grant at t={msg.t} arrived after "
                        "the apply", lateness_ns=max(0, time.monotonic_ns()
                                                     - clock.reply_deadline_ns(msg.t))))
    except Stop:
        reason, detail = "interrupted", f"stopped by signal at t={t}"
    except RunError as exc:
        reason, detail = "failed", str(exc)
    node.publish(keys.run_stop(run_id), RunStop(stamp_ns=time.time_ns(),
                                                ticks_done=t + 1 if reason == "completed" else t,
                                                reason=reason, detail=detail))
    node.status(NodeState.DONE if reason == "completed" else NodeState.FAILED,
                f"{reason} at t={t}; deadline misses {misses}. {detail}".strip())
    if reason == "failed":
        raise RunError(detail)
    return 0 if reason == "completed" else 130


def main(argv: list[str] | None = None) -> int:
    import sys

    p = argparse.ArgumentParser(prog="ncs-scheduler", description=__doc__.splitlines()[0])
    add_network_flags(p)
    p.add_argument("--ticks", type=int, help="number of ticks (default: [run] ticks)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), help="default: [run] mode")
    p.add_argument("--tick-period", type=float, metavar="S",
                   help="real time tick period in seconds (default: [run] tick_period_s)")
    p.add_argument("--deadline-fraction", type=float, default=0.5,
                   help="real time: replies are due this fraction of a period after the tick")
    p.add_argument("--ready-timeout", type=float, default=60.0, metavar="S")
    p.add_argument("--reply-timeout", type=float, default=30.0, metavar="S",
                   help="lockstep: a missing reply or state is an error after this long")
    p.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s scheduler: %(message)s")
    try:
        scenario = sc.load(args.scenario)
        mode = args.clock or scenario.run.mode
        period = args.tick_period or scenario.run.tick_period_s
        clock = Clock(period_ns=int(period * 1e9) if mode == "realtime" else 0,
                      deadline_fraction=args.deadline_fraction)
        with Node(role="scheduler", name="", run_id=keys.check_run_id(args.run_id),
                  net=net_config(args), config_file=args.zenoh_config) as node:
            try:
                return serve(scenario=scenario, run_id=args.run_id, node=node,
                             ticks=args.ticks or scenario.run.ticks, clock=clock,
                             ready_timeout_s=args.ready_timeout,
                             reply_timeout_s=args.reply_timeout,
                             recorder=not args.no_recorder)
            except Stop:
                node.status(NodeState.FAILED, "interrupted before the run started")
                return 130
    except NcsError as exc:
        print(f"ncs-scheduler: {exc}", file=sys.stderr)
        return 2 if exc.__class__.__name__ == "ConfigError" else 1


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
