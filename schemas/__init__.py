"""The contract of a run: what every process, every recording and every other language agrees on.

``proto/ncs/v1/messages.proto``  the wire contract, the one definition of every message
``messages``     the Python message types (generated from the proto) and the one codec
``rules``        what a message must satisfy beyond its proto type
``keys``         every Zenoh key expression (= MCAP topic) of a run, built and parsed
``scenario``     the scenario file (TOML) validated into frozen dataclasses; slot tables
``expr``         the expression language of scenario files (no CasADi: a tree and a walk)
``errors``       the exception root and the exit codes
``versions``     the software versions a run records
``codegen``      regenerates ``messages_pb2.py`` and ``messages_types.py`` (``make proto``)

The bottom layer: imports nothing of the project and no Zenoh, CasADi, MCAP or Rerun.
"""
