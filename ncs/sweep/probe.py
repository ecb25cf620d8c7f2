"""What a Dask worker has: the check ``ncs sweep --dask`` runs on every worker before any point.

Only the standard library is imported here, and :mod:`ncs.sweep.cluster` sends
:func:`describe` to the workers by value (``cloudpickle.register_pickle_by_value``), so it
runs on a worker that lacks this project and says what is missing there, where a task
would only fail to unpickle. The same function runs on the machine of ``ncs sweep``; the
two descriptions are compared (:func:`differences`): what makes a point's numbers differ
(the Python version, the numeric libraries, the project's own source) must be the same.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import os
import socket
import sys
from collections.abc import Iterable, Sequence
from typing import Any

PROJECT_PACKAGES = (
    "schemas",
    "dynamics",
    "bus",
    "plant_node",
    "controller_node",
    "scheduler",
    "ncs",
)
"""The project's import packages: a worker runs their code, it is not sent."""

RUNTIME_MODULES = (
    "casadi",
    "numpy",
    "zenoh",
    "mcap",
    "google.protobuf",
    "zstandard",
    "lz4",
)
"""What a worker imports to run, record and measure a point (a ``--bus`` point included)."""

NUMERIC_DISTRIBUTIONS = ("casadi", "numpy")
"""Distributions whose version must match: another version can change the numbers."""


def source_digest(packages: Iterable[str]) -> str:
    """SHA-256 over the ``.py`` files of the import ``packages`` found here (paths and bytes)."""
    h = hashlib.sha256()
    for name in packages:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is None or not spec.submodule_search_locations:
            h.update(f"{name}: absent\n".encode())
            continue
        for root in spec.submodule_search_locations:
            files = []
            for d, dirs, names in os.walk(root):
                dirs[:] = sorted(x for x in dirs if x != "__pycache__")
                files += [os.path.join(d, n) for n in names if n.endswith(".py")]
            for path in sorted(files):
                rel = os.path.relpath(path, root).replace(os.sep, "/")
                h.update(f"{name}/{rel}\n".encode())
                with open(path, "rb") as fh:
                    h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


def describe(
    modules: Sequence[str], distributions: Sequence[str], packages: Sequence[str]
) -> dict[str, Any]:
    """This process's Python, which of ``modules`` it cannot find, versions, source digest.

    Modules are looked up (``importlib.util.find_spec``), not imported: the check is quick
    and imports nothing into a worker.
    """
    missing = []
    for name in modules:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):  # a parent package is missing or broken
            found = False
        if not found:
            missing.append(name)
    versions: dict[str, str | None] = {}
    for dist in distributions:
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "python": ".".join(map(str, sys.version_info[:3])),
        "missing": missing,
        "versions": versions,
        "source": source_digest(packages),
    }


def differences(here: dict[str, Any], there: dict[str, Any]) -> list[str]:
    """What in the description ``there`` (a worker) keeps it from running points as ``here``."""
    out = []
    if there["missing"]:
        out.append("cannot import " + ", ".join(there["missing"]))
    if there["python"].split(".")[:2] != here["python"].split(".")[:2]:
        out.append(f"runs Python {there['python']}, this machine {here['python']}")
    for dist, v in here["versions"].items():
        w = there["versions"].get(dist)
        if w != v and w is not None:  # None: missing, reported above
            out.append(f"has {dist} {w}, this machine {v}")
    if not there["missing"] and there["source"] != here["source"]:
        out.append(
            "runs other source code of the project's packages than this machine "
            "(install the same version of ncs-cosim there)"
        )
    return out
