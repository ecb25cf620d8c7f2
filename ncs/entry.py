"""The ``ncs`` console script: ``ncs.cli.main``, with ``ncs run``'s forkserver started first.

``ncs run`` forks its nodes from a server that imports the node modules
(:mod:`ncs.launch.forkserver`). Started before this process imports the command line, the
two imports run at once, on two cores, instead of one after the other.

Once ``ncs run`` has printed its report, the launcher leaves without the interpreter's
teardown (finalising NumPy, protobuf and Zenoh takes tens of milliseconds): by then the run
is over, the recorder has closed the MCAP, the launcher's session is closed and its output
is flushed here. Every other command ends the usual way.
"""

from __future__ import annotations

import sys


def subcommand(argv: list[str]) -> str | None:
    """The first argument that is not an option (``ncs -v run ...`` is ``run``)."""
    return next((a for a in argv if not a.startswith("-")), None)


def entry() -> None:
    run = subcommand(sys.argv[1:]) == "run"
    if run and not {"-h", "--help"} & set(sys.argv[1:]):
        from ncs.launch.forkserver import start_early

        start_early()
    from ncs.cli import main

    code = main()
    if run:
        from ncs.launch.forkserver import leave_now

        leave_now(code)
    sys.exit(code)
