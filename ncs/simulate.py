"""In-process closed loop: every loop of a scenario, the channel, no bus.

This is the reference a co-simulation must match exactly. Each tick runs the
same pure parts the processes run, in the order messages would cross the bus:

1. the channel grants the slot's loops (``Tick``),
2. each granted plant sends its measurement, its controller replies
   (a sequence or "grant unused"), the channel drops, delays or queues it,
3. the channel delivers what is due (``Apply``),
4. every plant applies ``u(t)`` from its buffer or fallback (``PlantState``)
   and steps to ``x(t+1)``.

Every message is handed to ``emit(key, msg)``; ``--out`` records them to
MCAP in the layout of a bus run.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from controller_node.core import ControllerLoop
from plant_node.core import PlantLoop
from scheduler.core import ChannelCore
from schemas import keys
from schemas.messages import InputSource, PlantState, SolveStatus
from schemas.scenario import Scenario

Emit = Callable[[str, object], None]


@dataclass
class LoopResult:
    name: str
    states: list[PlantState] = field(default_factory=list)
    solves: int = 0
    infeasible: int = 0
    underruns: int = 0


@dataclass
class SimResult:
    scenario: Scenario
    ticks: int
    loops: dict[str, LoopResult]
    wall_ns: int


def simulate(
    scenario: Scenario,
    *,
    ticks: int | None = None,
    emit: Emit | None = None,
    run_id: str = "sim",
    solver: str = "sqp",
    progress: Callable[[int], None] | None = None,
    clock_ns: Callable[[], int] = time.time_ns,
) -> SimResult:
    """Run every loop of ``scenario`` for ``ticks`` ticks in this process."""
    T = scenario.run.ticks if ticks is None else ticks
    seed = scenario.run.seed
    loops = scenario.loops
    plants = [PlantLoop(lp, seed=seed) for lp in loops]
    ctrls = [ControllerLoop(lp, solver=solver) for lp in loops]
    channel = ChannelCore(scenario.channel, seed=seed)
    results = {lp.name: LoopResult(lp.name) for lp in loops}
    out = emit or (lambda key, msg: None)
    k_tick, k_apply, k_event = keys.tick(run_id), keys.apply(run_id), keys.channel_event(run_id)
    k_meas = [keys.measurement(run_id, lp.name) for lp in loops]
    k_reply = [keys.reply(run_id, lp.name) for lp in loops]
    k_state = [keys.state(run_id, lp.name) for lp in loops]

    def events(evs: Iterable) -> None:
        for ev in evs:
            out(k_event, ev)

    start = time.perf_counter_ns()
    for t in range(T):
        tick, evs = channel.begin(t, clock_ns())
        out(k_tick, tick)
        events(evs)
        for i in tick.granted:
            meas = plants[i].measurement(t, clock_ns())
            out(k_meas[i], meas)
            reply = ctrls[i].on_measurement(meas, clock_ns())
            out(k_reply[i], reply)
            r = results[loops[i].name]
            if reply.stats is not None:
                r.solves += 1
                r.infeasible += reply.stats.status != SolveStatus.OPTIMAL
            events(channel.submit(reply, t, clock_ns()))
        apply = channel.apply(t, clock_ns())
        out(k_apply, apply)
        by_loop: dict[int, list] = {}
        for seq in apply.deliveries:
            by_loop.setdefault(seq.loop, []).append(seq)
        for i, plant in enumerate(plants):
            state, evs = plant.apply(t, by_loop.get(i, ()), clock_ns())
            out(k_state[i], state)
            events(evs)
            r = results[loops[i].name]
            r.states.append(state)
            r.underruns += state.source in (InputSource.FALLBACK_ZERO, InputSource.FALLBACK_HOLD)
        if progress is not None:
            progress(t)
    return SimResult(
        scenario=scenario, ticks=T, loops=results, wall_ns=time.perf_counter_ns() - start
    )


def row_status(state: PlantState) -> str:
    """The ``status`` column: the solve behind a fresh input, else buffer or underrun."""
    if state.source == InputSource.NEW_SEQUENCE:
        return SolveStatus(state.seq_status).name.lower()
    if state.source == InputSource.BUFFER:
        return "buffer"
    return "underrun"


def csv_header(n: int, m: int) -> list[str]:
    return ["loop", "t", *(f"x{i}" for i in range(n)), *(f"u{j}" for j in range(m)), "V", "status"]


def csv_rows(names: dict[int, str], states: Iterable[PlantState]) -> Iterable[list]:
    """One row per loop and tick, ``x`` the state at ``t`` and ``u`` the input applied at ``t``."""
    for s in states:
        yield [
            names[s.loop],
            s.t,
            *(repr(float(v)) for v in s.x),
            *(repr(float(v)) for v in s.u),
            repr(float(s.v)),
            row_status(s),
        ]
