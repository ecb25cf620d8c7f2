"""The processes of a run, in start order: what the launcher starts, and what a user starts by
hand on other hosts (``docker-compose.yml`` is checked against it)."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.net import NetConfig
from schemas import scenario as sc
from schemas.errors import ConfigError

# ``python -m <module>`` -> the module whose ``main(argv)`` that runs
MAIN_OF = {
    "scheduler": "scheduler.node",
    "plant_node": "plant_node.node",
    "controller_node": "controller_node.node",
    "recorder": "recorder.node",
    "bus.routerd": "bus.routerd",
}


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: Any = None  # a NodeProcess of the launcher, or a subprocess.Popen
    err_path: Path | None = None
    started_ns: int = 0
    external: bool = False  # started by the user (another host, a device), not the launcher

    def module_argv(self) -> tuple[str, list[str]]:
        """``python -m MODULE ARGV...`` as ``(the module with main(argv), ARGV)``."""
        i = self.argv.index("-m")
        return MAIN_OF.get(self.argv[i + 1], self.argv[i + 1]), self.argv[i + 2 :]

    def tail(self, lines: int = 15) -> str:
        if self.err_path is None or not self.err_path.exists():
            return ""
        text = self.err_path.read_text(errors="replace").strip().splitlines()
        return "\n".join(text[-lines:])


@dataclass(frozen=True, kw_only=True)
class LaunchOptions:
    """How a run is launched: everything of ``ncs run`` that is not a setting of the run
    (those are in the resolved scenario, which every process reads)."""

    group: bool = False  # all plants in one process, all controllers in another
    external: tuple[str, ...] = ()  # nodes someone else starts: plant:LOOP, scheduler, ...
    connect: str | None = None  # a Zenoh router: every process is its client
    port: int | None = None  # the hub's port on 127.0.0.1 (default: a free one)
    hub_mode: str = "peer"  # the launcher's session: "peer", or "router" (nodes are clients)
    zenoh_config: str | None = None  # a Zenoh configuration file for every process
    ready_timeout_s: float | None = None  # how long nodes wait for each other to join
    rerun: str | None = None  # the recorder also streams to Rerun (URL, file or "spawn")
    foxglove: str | None = None  # ... and serves Foxglove: the tap's HOST:PORT[,wait=S]
    timeout_s: float = 600.0  # a run that has not ended after this long is stopped
    show_progress: bool = False
    keep_logs: bool = False  # keep the node logs of a run that succeeded
    env: Mapping[str, str] = field(default_factory=dict)  # for the node processes
    sealed: bool = True  # peer mode: the run's own credentials for every session (--open: no)
    warm: bool = True  # real time: an idle-priority spinner per CPU (ncs.launch.warm)
    rt_priority: int | None = None  # plants, controllers, scheduler under SCHED_FIFO at this


def _node_argv(module: str, scenario_path: str, run_id: str, net: NetConfig,
               options: LaunchOptions, extra: list[str]) -> list[str]:  # fmt: skip
    argv = [sys.executable, "-m", module, "--scenario", scenario_path, "--run-id", run_id]
    argv += [*net.argv(), *extra]
    if options.ready_timeout_s:
        argv += ["--ready-timeout", f"{options.ready_timeout_s:g}"]
    if options.zenoh_config:
        argv += ["--zenoh-config", options.zenoh_config]
    return argv


def plan(
    scenario: sc.Scenario, *, run_id: str, net: NetConfig, out: Path, options: LaunchOptions
) -> list[Child]:
    """The processes of a run, in start order (recorder first, scheduler last), each reading
    the resolved scenario at ``scenario.path``.

    ``options.external`` names nodes that someone else starts: ``plant:<loop>``,
    ``controller:<loop>``, ``scheduler`` or ``recorder``; they are in the plan, marked
    ``external``, each with the command line it is to be started with (a node of another
    implementation takes the same flags, docs/protocol.md)."""
    names = [lp.name for lp in scenario.loops]
    ext = parse_external(options.external, names)

    def argv(module: str, extra: list[str]) -> list[str]:
        if options.rt_priority and module != "recorder":  # the recorder is off the path
            extra = [*extra, "--rt-priority", str(options.rt_priority)]
        return _node_argv(module, scenario.path, run_id, net, options, extra)

    rec = ["--out", str(out)]
    if options.rerun:
        rec += ["--tap", f"rerun={options.rerun}"]
    if options.foxglove:
        rec += ["--tap", f"foxglove={options.foxglove}"]
    kids = [Child("recorder", argv("recorder", rec))]
    for role, module in (("plant", "plant_node"), ("controller", "controller_node")):
        own = [n for n in names if f"{role}/{n}" not in ext]
        groups = ([own] if own else []) if options.group else [[n] for n in own]
        groups += [[n] for n in names if f"{role}/{n}" in ext]
        for g in groups:
            label = f"{role}/{g[0]}" if len(g) == 1 else f"{role}/all"
            kids.append(Child(label, argv(module, ["--loops", ",".join(g)])))
    kids.append(Child("scheduler", argv("scheduler", [])))
    for k in kids:
        k.external = k.name in ext
    return sorted(kids, key=lambda k: k.external)  # the launcher's own first


PROCESSES_PER_CORE = 16  # lockstep hops wake every process: past this, a run thrashes
MIB_PER_PROCESS = 100  # a node's resident memory is ~60 MiB (CasADi, NumPy, Zenoh)


def process_limit() -> tuple[int, str]:
    """The most node processes this machine sensibly holds, and the rule that says so: 16 per
    core, and 100 MiB of the available memory each."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    limit, rule = PROCESSES_PER_CORE * (cores or 1), f"{PROCESSES_PER_CORE} per core, {cores} cores"
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            avail = next(int(line.split()[1]) for line in f if line.startswith("MemAvailable"))
        by_memory = avail // 1024 // MIB_PER_PROCESS
        if by_memory < limit:
            limit, rule = by_memory, f"{MIB_PER_PROCESS} MiB each of {avail >> 20} GiB available"
    except (OSError, StopIteration, ValueError):
        pass
    return max(4, limit), rule


def check_size(kids: list[Child], options: LaunchOptions) -> None:
    """ConfigError before anything starts if the run's own processes would not fit the
    machine (:func:`process_limit`), suggesting ``--group``."""
    own = sum(not k.external for k in kids)
    limit, rule = process_limit()
    if own > limit:
        hint = (
            ""
            if options.group
            else "; use --group (one process for all plants, one for all controllers: 4 in all)"
        )
        raise ConfigError(
            f"this run would start {own} processes, more than this machine holds sensibly "
            f"({limit}: {rule}){hint}"
        )


def parse_external(external: Sequence[str], loops: Sequence[str]) -> set[str]:
    """``plant:loop-a`` and the like -> node names (``plant/loop-a``); ConfigError naming
    what is not a node of the run."""
    out, bad = set(), []
    for spec in external:
        role, _, loop = spec.partition(":")
        if role in ("scheduler", "recorder") and not loop:
            out.add(role)
        elif role in ("plant", "controller") and loop in loops:
            out.add(f"{role}/{loop}")
        else:
            bad.append(spec)
    if bad:
        raise ConfigError(
            f"--external {', '.join(bad)}: expected plant:LOOP, controller:LOOP, scheduler or "
            f"recorder, with LOOP one of {', '.join(loops)}"
        )
    return out
