"""Argument types for the command line: one place for "an integer >= n" and friends."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer ``>= lo``, with a message that says so."""
    want = "a positive integer" if lo == 1 else f"an integer >= {lo}"

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected {want}, got {v}")
        return v

    parse.__name__ = f"int>={lo}"
    return parse


positive_int = int_at_least(1)


def tick_count(text: str) -> int:
    """An argparse type: a number of ticks, 1 .. schemas.scenario.MAX_TICKS."""
    from schemas.scenario import MAX_TICKS

    v = positive_int(text)
    if v > MAX_TICKS:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_TICKS} ticks, got {v}")
    return v


nonneg_int = int_at_least(0)


def ratio(text: str) -> float:
    """An argparse type: a number strictly between 0 and 1."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"expected a ratio in (0, 1), got {v}")
    return v


def tick_window(text: str) -> tuple[int | None, int | None]:
    """``"A:B"``, ``"A:"`` or ``":B"`` -> ticks ``(A, B)`` of the half-open window ``[A, B)``."""
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        start = int(a) if a.strip() else None
        end = int(b) if b.strip() else None
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a tick window A:B (A: or :B for open ends), got {text!r}"
        ) from None
    if start is not None and end is not None and end <= start:
        raise argparse.ArgumentTypeError(f"window {text!r} is empty: B must be greater than A")
    if (start is not None and start < 0) or (end is not None and end < 0):
        raise argparse.ArgumentTypeError(f"window {text!r}: ticks are not negative")
    return start, end
