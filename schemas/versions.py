"""The versions of the software a run records (``RunStart.versions``, MCAP metadata)."""

from __future__ import annotations

PACKAGES = ("ncs-cosim", "eclipse-zenoh", "casadi", "numpy", "mcap", "protobuf", "rerun-sdk")


def versions() -> dict[str, str]:
    """Package -> installed version (``"not installed"`` if absent)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in PACKAGES:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out
