"""The CasADi layer that plant and controller share (spec §1-§2).

``models``       plant models compiled to CasADi: ``x(t+1) = g(x, u, t) + d(t) + w``
``expr_casadi``  the scenario expression language (``schemas.expr``) compiled to CasADi
``lyapunov``     the fs-CLF ``V(x)`` of a loop as a CasADi function
``numeric``      calling a CasADi function on NumPy buffers without per-call conversion

Imports ``schemas`` and CasADi, never Zenoh, MCAP or Rerun, and nothing of the node
packages above it: ``plant_node`` and ``controller_node`` both build on it and never on
each other.
"""
