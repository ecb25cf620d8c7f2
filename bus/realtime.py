"""What a real-time node asks of the kernel: timed waits that end on time, and optionally a
real-time scheduling priority.

A timed wait ends when its time is up plus the thread's timer slack, which Linux sets to
50 us so that it can batch wake-ups. A real-time node measures and sends on the tick, at the
end of such a wait: :func:`precise_timeouts` sets its slack to :data:`TIMER_SLACK_NS`.

``ncs run --rt-priority N`` runs the plants, controllers and scheduler under ``SCHED_FIFO``
at priority N (:func:`fifo`): such a thread runs as soon as it is woken, ahead of every
normal one (the recorder stays a normal process: it is off the control path). It needs
``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` (``ulimit -r``) of at least N; without either the
launcher says so before it starts anything (:func:`check_fifo`).
"""

from __future__ import annotations

import ctypes
import os
import sys

from schemas.errors import ConfigError

TIMER_SLACK_NS = 1000  # a real-time node's timed waits end within this of their time
_PR_SET_TIMERSLACK = 29  # linux/prctl.h


def precise_timeouts(slack_ns: int = TIMER_SLACK_NS) -> bool:
    """Set the calling thread's timer slack to ``slack_ns`` (``prctl(PR_SET_TIMERSLACK)``;
    the threads it starts later inherit it): True if set, False where it cannot be (not
    Linux), which only makes timed waits end a little later."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return False
    return prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0


def fifo_range() -> tuple[int, int]:
    """The priorities SCHED_FIFO takes here (1-99 on Linux)."""
    if not hasattr(os, "SCHED_FIFO"):
        raise ConfigError("--rt-priority: this system has no SCHED_FIFO")
    return os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)


def fifo(priority: int) -> None:
    """Run the calling thread, and the threads it starts from now on, under SCHED_FIFO at
    ``priority``; ConfigError naming what is missing if it may not."""
    lo, hi = fifo_range()
    if not lo <= priority <= hi:
        raise ConfigError(f"--rt-priority {priority}: SCHED_FIFO takes {lo}..{hi}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise ConfigError(
            f"--rt-priority {priority}: this process may not use SCHED_FIFO (it needs "
            f"CAP_SYS_NICE, or an RLIMIT_RTPRIO of at least {priority}: `ulimit -r` says "
            f"{_rtprio_limit()}); run without --rt-priority, or as a user who may"
        ) from None


def check_fifo(priority: int) -> None:
    """ConfigError now if :func:`fifo` would fail in a node: tried on the calling thread,
    whose policy is then put back."""
    old, param = os.sched_getscheduler(0), os.sched_getparam(0)
    fifo(priority)
    os.sched_setscheduler(0, old, param)


def _rtprio_limit() -> str:
    import resource

    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
