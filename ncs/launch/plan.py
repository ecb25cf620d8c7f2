"""The processes of a run, in start order: what the launcher starts, and what a user starts by
hand on other hosts (``docker-compose.yml`` is checked against it)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus.net import NetConfig
from schemas import scenario as sc

# ``python -m <module>`` -> the module whose ``main(argv)`` that runs
MAIN_OF = {
    "scheduler": "scheduler.node",
    "plant_node": "plant_node.node",
    "controller_node": "controller_node.node",
    "ncs.recorder": "ncs.recorder",
    "bus.router": "bus.router",
}


@dataclass
class Child:
    name: str
    argv: list[str]
    proc: Any = None  # a NodeProcess of the launcher, or a subprocess.Popen
    err_path: Path | None = None
    started_ns: int = 0

    def module_argv(self) -> tuple[str, list[str]]:
        """``python -m MODULE ARGV...`` as ``(the module with main(argv), ARGV)``."""
        i = self.argv.index("-m")
        return MAIN_OF.get(self.argv[i + 1], self.argv[i + 1]), self.argv[i + 2 :]

    def tail(self, lines: int = 15) -> str:
        if self.err_path is None or not self.err_path.exists():
            return ""
        text = self.err_path.read_text(errors="replace").strip().splitlines()
        return "\n".join(text[-lines:])


def _node_argv(
    module: str,
    scenario_path: str,
    run_id: str,
    net: NetConfig,
    extra: list[str],
    zenoh_config: str | None,
) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        module,
        "--scenario",
        scenario_path,
        "--run-id",
        run_id,
        *net.argv(),
        *extra,
    ]
    if zenoh_config:
        argv += ["--zenoh-config", zenoh_config]
    return argv


def plan(
    scenario: sc.Scenario,
    *,
    run_id: str,
    net: NetConfig,
    out: Path,
    ticks: int,
    mode: str,
    tick_period: float | None,
    group: bool,
    zenoh_config: str | None = None,
    rerun: str | None = None,
    max_lead: int | None = None,
) -> list[Child]:
    """The processes of a run, in start order (recorder first, scheduler last)."""
    path = scenario.path
    names = [lp.name for lp in scenario.loops]
    common = dict(scenario_path=path, run_id=run_id, net=net, zenoh_config=zenoh_config)
    rec = ["--out", str(out), "--ticks", str(ticks), "--clock", mode]
    if rerun:
        rec += ["--rerun", rerun]
    kids = [Child("recorder", _node_argv("ncs.recorder", extra=rec, **common))]
    groups = [names] if group else [[n] for n in names]
    for role, module in (("plant", "plant_node"), ("controller", "controller_node")):
        for g in groups:
            label = f"{role}/{g[0]}" if len(g) == 1 else f"{role}/all"
            kids.append(Child(label, _node_argv(module, extra=["--loops", ",".join(g)], **common)))
    sched = ["--ticks", str(ticks), "--clock", mode]
    if tick_period:
        sched += ["--tick-period", str(tick_period)]
    if max_lead is not None:
        sched += ["--max-lead", str(max_lead)]
    kids.append(Child("scheduler", _node_argv("scheduler", extra=sched, **common)))
    return kids
