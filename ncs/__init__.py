"""The tools on top: the ``ncs`` command line and everything it runs.

``cli``        the parser and ``main``; ``commands/`` one module per sub-command
``simulate``   the in-process closed loop, the reference a bus run must equal
``launch/``    the processes of a run (``ncs run``): plan, start, supervise, a router child
``recorder``   the recorder process: a bus run into MCAP
``recording/`` MCAP writing and reading, the file layout of a run
``analysis/``  the one reader of a recording, the counts, the inspect report, the CSV
``viz/``       Rerun (offline and live) and paper figures
``sweep/``     period sweeps and access-sequence searches
``progress``   the one progress bar

Imports everything below it (node packages, ``bus``, ``dynamics``, ``schemas``); nothing
below imports it.
"""
