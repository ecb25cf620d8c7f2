"""The one progress indicator of the command line: a tqdm bar on a terminal, nothing else.

``progress(total, desc, unit=...)`` returns an object with ``update(n)``, ``set(done)`` and
``close()``, or None when no bar is shown (``disabled``, no terminal on stderr, or a run too
short to need one).
"""

from __future__ import annotations

import sys
from typing import Any


def progress(
    total: int, desc: str, *, unit: str = "tick", disabled: bool = False, min_total: int = 0
) -> Any | None:
    """A progress bar on stderr, or None (see the module docstring)."""
    if disabled or total < min_total or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)
    return _Bar(bar)


class _Bar:
    def __init__(self, bar: Any) -> None:
        self._bar = bar

    def update(self, n: int = 1) -> None:
        self._bar.update(n)

    def set(self, done: int) -> None:
        """Show ``done`` of the total (for counters that jump, like ticks seen)."""
        self._bar.n = done
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()
