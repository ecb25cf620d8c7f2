"""What several commands share: loading a scenario with its warnings logged."""

from __future__ import annotations

import logging
from pathlib import Path

from schemas import scenario as sc
from schemas.errors import ConfigError

log = logging.getLogger("ncs")


def load_scenario(
    path: Path | str, loops: str | None = None, *, models: bool = True
) -> sc.Scenario:
    """The scenario at ``path`` (its warnings logged); ``loops`` names must exist in it.

    With ``models``, every model is compiled (a ``kind = "python"`` function imported and
    called) before anything runs, so that a missing module or a wrong function is an error
    with its file and key, with all the others, and no process is started for nothing."""
    scenario = sc.load(path)
    for w in scenario.warnings:
        log.warning("%s", w)
    scenario.select(sc.parse_loop_list(loops))  # raises naming an unknown loop
    if models:
        check_models(scenario)
    return scenario


def check_models(scenario: sc.Scenario) -> None:
    """Compile every model the loops use; ConfigError listing every one that fails."""
    from dynamics.models import compile_model  # CasADi: only when a command runs

    used = {lp.model.name: lp.model for lp in scenario.loops}
    used |= {lp.plant.name: lp.plant for lp in scenario.loops}
    problems = []
    for spec in used.values():
        try:
            compile_model(spec)
        except ConfigError as exc:
            problems += exc.problems
    if problems:
        raise ConfigError(problems, source=scenario.path)
