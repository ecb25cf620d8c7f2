"""Benchmarks, run as ``python -m bench [SECTION] [options]`` (``make bench``).

A section is a module ``bench/<name>.py`` next to this file (names starting with
``_`` are helpers, not sections) that defines

* ``run(args: argparse.Namespace) -> dict``: measure, return JSON-able results;
* optionally ``add_arguments(parser)``: the section's own options;
* optionally ``report(result: dict) -> str``: the compact table to print.

``python -m bench`` finds sections by name, runs the one asked for (default
:data:`DEFAULT_SECTION`), prints its report and writes the result to
``bench/results/<name>.json`` (git-ignored). Adding a section is adding a module.
"""

from __future__ import annotations

import pkgutil
from pathlib import Path

DEFAULT_SECTION = "solvers"
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def sections() -> list[str]:
    """Names of the section modules in this package, sorted."""
    return sorted(
        m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_") and not m.ispkg
    )
