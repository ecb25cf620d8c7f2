"""Starting a run's processes and watching them (``ncs run``).

``plan``      the processes of a run and their command lines
``launcher``  the hub session, starting, supervising and stopping the processes
``router``    a Zenoh router as a child process (scripts, benchmarks, tests)
"""
