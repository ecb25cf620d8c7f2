"""The channel scheduler: owns the shared channel and the clock of a run (spec §5).

``channel``  the channel without a bus: the periodic slot table's grants, seeded drops and
             delays, the delivery queue (the slot table itself is built and validated in
             ``schemas.scenario``)
``clock``    pacing: lockstep or real time
``node``     the process shell on the bus (``python -m scheduler``)

Builds on ``bus``; imports no CasADi.
"""
