"""The one progress indicator of the command line: a bar on a terminal, lines elsewhere.

``progress(total, desc, unit=...)`` returns an object with ``update(n)``, ``set(done)`` and
``close()``, or None when nothing is shown (``disabled``, or a run too short to need it).

* On a terminal (stderr a tty): a tqdm bar, created at the first progress, so that the
  start-up (processes starting, imports) shows no ``0/5000`` with an ETA of hours.
* Elsewhere (CI, ``| tee``, a log file): one line every :data:`LINE_EVERY_S` seconds,
  ``ncs run: 1200/5000 ticks (24 %), 850 ticks/s, ETA 4 s``, the rate measured from the
  first progress on.
"""

from __future__ import annotations

import sys
import time
from typing import Any

LINE_EVERY_S = 5.0


def progress(
    total: int, desc: str, *, unit: str = "tick", disabled: bool = False, min_total: int = 0
) -> Any | None:
    """A progress bar or progress lines on stderr, or None (see the module docstring)."""
    if disabled or total < min_total:
        return None
    if sys.stderr.isatty():
        return _Bar(total, desc, unit)
    return _Lines(total, desc, unit)


class _Bar:
    def __init__(self, total: int, desc: str, unit: str) -> None:
        self._args = (total, desc, unit)
        self._bar: Any = None

    def _get(self) -> Any:
        if self._bar is None:
            from tqdm import tqdm

            total, desc, unit = self._args
            self._bar = tqdm(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)
        return self._bar

    def update(self, n: int = 1) -> None:
        self._get().update(n)

    def set(self, done: int) -> None:
        """Show ``done`` of the total (for counters that jump, like ticks seen)."""
        if done <= 0 and self._bar is None:
            return
        bar = self._get()
        bar.n = done
        bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


class _Lines:
    def __init__(self, total: int, desc: str, unit: str, every_s: float = LINE_EVERY_S) -> None:
        self.total, self.desc, self.unit, self.every_s = total, desc, unit, every_s
        self.done = 0
        self._first: tuple[float, int] | None = None  # (when, done) of the first progress
        self._last_line = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.set(self.done + n)

    def set(self, done: int) -> None:
        now = time.monotonic()
        if done > 0 and self._first is None:
            self._first = (now, self.done)
        self.done = done
        if now - self._last_line >= self.every_s and done > 0:
            self._last_line = now
            print(self.line(now), file=sys.stderr, flush=True)

    def line(self, now: float) -> str:
        pct = 100.0 * self.done / self.total if self.total else 100.0
        text = f"{self.desc}: {self.done}/{self.total} {self.unit}s ({pct:.0f} %)"
        if self._first is not None and now > self._first[0] and self.done > self._first[1]:
            rate = (self.done - self._first[1]) / (now - self._first[0])
            left = (self.total - self.done) / rate if rate > 0 else float("inf")
            text += f", {rate:.0f} {self.unit}s/s, ETA {_duration(left)}"
        return text

    def close(self) -> None:
        pass


def _duration(s: float) -> str:
    if s == float("inf"):
        return "?"
    if s < 60:
        return f"{s:.0f} s"
    if s < 3600:
        return f"{s // 60:.0f} min {s % 60:.0f} s"
    return f"{s // 3600:.0f} h {s % 3600 // 60:.0f} min"
