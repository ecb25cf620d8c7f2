"""The ``ncs`` console script: ``ncs.cli.main``, with ``ncs run``'s forkserver started first.

``ncs run`` forks its nodes from a server that imports the node modules
(:mod:`ncs.launch.forkserver`). Started before this process imports the command line, the
two imports run at once, on two cores, instead of one after the other.
"""

from __future__ import annotations

import sys


def subcommand(argv: list[str]) -> str | None:
    """The first argument that is not an option (``ncs -v run ...`` is ``run``)."""
    return next((a for a in argv if not a.startswith("-")), None)


def entry() -> None:
    if subcommand(sys.argv[1:]) == "run":
        from ncs.launch.forkserver import start_early

        start_early()
    from ncs.cli import main

    sys.exit(main())
