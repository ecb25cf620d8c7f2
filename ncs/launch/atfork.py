"""Imported by the forkserver only (``forkserver.PRELOAD``). Two things.

It leaves without the interpreter's teardown (finalising CasADi, NumPy, protobuf and Zenoh
takes tens of milliseconds), which ``ncs run`` would wait for: it waits for the server to
end so that the server's CPU time counts among its children. The server writes nothing and
owns no file, so there is nothing to lose; the nodes it forks leave through ``os._exit``
anyway (``multiprocessing``).

And every child it forks holds the stop signals (SIGINT, SIGTERM, SIGHUP) from the instant
of the fork until the node has installed its own handlers
(:meth:`bus.lifecycle.Lifecycle.install` unblocks them).

Why: the forkserver ignores SIGINT and a child gets its handlers back only a little after the
fork, so a signal sent right after the launcher learnt the child's pid was lost, and the node
waited in its start-up for a stop that never came (a SIGHUP to ``ncs run`` during start-up
took 10-60 s and killed nodes, in about half of the tries). Held, a signal stays pending
until the node can act on it; ``os.register_at_fork`` runs before ``multiprocessing``
touches the child's handlers.
"""

from __future__ import annotations

import atexit
import os
import signal

from bus.lifecycle import STOP_SIGNALS
from ncs.launch.forkserver import leave_now


def _hold_stop_signals() -> None:
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


os.register_at_fork(after_in_child=_hold_stop_signals)

# the last registered runs first: the server's teardown is skipped
atexit.register(leave_now, 0)
