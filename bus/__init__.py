"""The Zenoh runtime every process of a run shares (spec §5).

``net``   the one place that opens Zenoh sessions, and the network flags of every process
``node``  the node base: counted publishers, batching, the inbox, readiness, signals
``main``  the ``main`` of a node process: scenario, node, serve, exit code

Imports ``schemas`` and Zenoh only: the node packages (``plant_node``, ``controller_node``,
``scheduler``) and the tools (``ncs``) build on it.
"""
