"""The plant side of a loop (spec §1, §5).

``buffer``  the buffer of time-stamped control sequences and its underrun fallbacks
``core``    one loop's plant without a bus: true (maybe perturbed) model, buffer, events
``node``    the process shell on the bus (``python -m plant_node``)

Builds on ``dynamics`` (the models) and ``bus`` (the Zenoh runtime); never imports the
controller or the tools.
"""
