"""The ``main`` every node process shares: load the scenario, open the node, serve, report."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

from bus.net import net_config
from bus.node import Node, Stop
from bus.realtime import fifo, precise_timeouts
from schemas import keys
from schemas import scenario as sc
from schemas.errors import EXIT_INTERRUPTED, NcsError, exit_code
from schemas.messages import NodeState


@contextlib.contextmanager
def profiled(node: str):
    """With ``NCS_PROFILE=DIR`` in the environment, a cProfile of the node's work into
    ``DIR/<node>.prof`` (bench/README.md, "Profiling a run"); otherwise nothing."""
    where = os.environ.get("NCS_PROFILE")
    if not where:
        yield
        return
    import cProfile

    os.makedirs(where, exist_ok=True)  # before the work, not after it: no profile lost
    prof = cProfile.Profile()
    prof.enable()
    try:
        yield
    finally:
        prof.disable()
        prof.dump_stats(os.path.join(where, node.replace("/", "_") + ".prof"))


def host_name(loops: list) -> str:
    """The name of a process hosting ``loops`` (LoopSpecs): the loop's own for one, else
    ``group-<first index>-<last index>`` (unique: a run's groups never overlap), whatever the
    number of loops (the name rule allows 64 characters)."""
    if len(loops) == 1:
        return loops[0].name
    return f"group-{loops[0].index}-{loops[-1].index}"


def node_main(
    args: Any,
    *,
    role: str,
    serve: Callable[..., int],
    hosts_loops: bool = False,
) -> int:
    """The ``main`` of every node process: load the scenario, open the node, serve, report.

    ``serve(scenario=, loops=, node=)`` does the work; ``hosts_loops``: the node is named
    after the loops of ``--loops`` it hosts (plants, controllers). Bad input exits 2, a
    failed run 1, a stop before the run 130; a failure is also published as the node's
    final status, so the recorder and the scheduler learn why.
    """
    logging.basicConfig(level=logging.INFO, format=f"%(levelname)s {role}: %(message)s")
    try:
        scenario = sc.load(args.scenario)
        if scenario.run.realtime:  # it measures and sends at the end of timed waits
            precise_timeouts()
        if getattr(args, "rt_priority", None):  # before the session: its threads inherit it
            fifo(args.rt_priority)
        names = sc.parse_loop_list(getattr(args, "loops", None))
        loops = [lp.name for lp in scenario.select(names)]
        name = host_name([scenario.loop(n) for n in loops]) if hosts_loops else ""
        with Node(
            role=role,
            name=name,
            run_id=keys.check_run_id(args.run_id),
            net=net_config(args),
            config_file=args.zenoh_config,
            exit_with_parent=args.exit_with_parent,
            ready_timeout_s=getattr(args, "ready_timeout", 60.0),
        ) as node:
            try:
                with profiled(node.node):
                    return serve(scenario=scenario, loops=loops, node=node)
            except Stop:
                if not node.finished:
                    node.status(NodeState.FAILED, "interrupted before the run started")
                return EXIT_INTERRUPTED
            except Exception as exc:
                if not node.finished:  # a node that finished said so, and how, already
                    node.status(NodeState.FAILED, f"{type(exc).__name__}: {exc}")
                raise
    except NcsError as exc:
        print(f"ncs-{role}: {exc}", file=sys.stderr)
        return exit_code(exc)
