"""What several commands share: loading a scenario with its warnings logged."""

from __future__ import annotations

import logging
from pathlib import Path

from schemas import scenario as sc

log = logging.getLogger("ncs")


def load_scenario(path: Path | str, loops: str | None = None) -> sc.Scenario:
    """The scenario at ``path`` (its warnings logged); ``loops`` names must exist in it."""
    scenario = sc.load(path)
    for w in scenario.warnings:
        log.warning("%s", w)
    scenario.select(sc.parse_loop_list(loops))  # raises naming an unknown loop
    return scenario
