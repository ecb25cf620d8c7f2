"""What a message must satisfy beyond its proto type, and helper methods of message types.

The generated dataclass ``X`` of :mod:`schemas.messages_types` derives from ``XRules`` here
when it exists and calls ``self._check()`` once its fields are coerced; a failed rule is a
``ValueError``, which decoding turns into :class:`~schemas.errors.ProtocolError`. These are
the rules of one message on its own; what a message must satisfy in a run (a loop index the
run has, a tick inside it) is checked where messages are received (:mod:`schemas.validate`).
"""

from __future__ import annotations

from typing import Any

MODES = ("lockstep", "realtime")
ROLES = ("scheduler", "plant", "controller", "recorder", "launcher")
STOP_REASONS = ("completed", "interrupted", "failed")


def _required(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value == 0:
            raise ValueError(f"{name} must not be {type(value).__name__}.UNSPECIFIED")


def _choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} {value!r} is not one of {', '.join(choices)}")


def _loop(loop: int, *, allow_none: bool = False) -> None:
    if loop < (-1 if allow_none else 0):
        raise ValueError(f"loop index {loop} is negative")


class RunStartRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _choice("mode", self.mode, MODES)


class MeasurementRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _loop(self.loop)


class ControlSequenceRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _loop(self.loop)
        _required(self, "status")
        if self.m < 1:
            raise ValueError(f"input dimension m={self.m} must be at least 1")
        if len(self.u) % self.m:
            raise ValueError(f"len(u)={len(self.u)} is not a multiple of m={self.m}")

    @property
    def steps(self: Any) -> int:
        """Number of input rows in the plan."""
        return len(self.u) // self.m

    def row(self: Any, k: int) -> tuple[float, ...]:
        """The input for tick ``t0 + k``."""
        if not 0 <= k < self.steps:
            raise IndexError(f"step {k} outside a {self.steps}-step sequence")
        return self.u[k * self.m : (k + 1) * self.m]


class SolverStatsRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _required(self, "status")


class ControllerReplyRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _loop(self.loop)
        _required(self, "kind")
        if self.kind == 1:  # SEQUENCE
            if self.sequence is None:
                raise ValueError("a SEQUENCE reply carries no sequence")
            if self.sequence.loop != self.loop:
                raise ValueError(
                    f"reply for loop {self.loop} carries a sequence for loop {self.sequence.loop}"
                )
        elif self.sequence is not None:
            raise ValueError("an UNUSED_GRANT reply carries a sequence")


class PlantStateRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _loop(self.loop)
        _required(self, "source")


class ChannelEventRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _loop(self.loop, allow_none=True)
        _required(self, "kind")


class NodeStatusRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _choice("role", self.role, ROLES)
        _required(self, "state")


class RunStopRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _choice("reason", self.reason, STOP_REASONS)


class DeliveryRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        if self.sequence is None:
            raise ValueError("a delivery carries no sequence")


class AdvanceRules:
    __slots__ = ()

    def _check(self: Any) -> None:
        _loop(self.loop)
        if not 0 <= self.t_apply <= self.t:
            raise ValueError(f"ticks t_apply={self.t_apply}, t={self.t} are not 0 <= t_apply <= t")
        if self.t == self.t_apply and not self.granted:
            raise ValueError(f"an advance that neither applies a tick nor grants t={self.t}")
        last = self.t_apply
        for d in self.deliveries:
            if not last <= d.t < self.t:
                raise ValueError(
                    f"a delivery at t={d.t} is outside [{self.t_apply}, {self.t}) or out of order"
                )
            last = d.t
            if d.sequence.loop != self.loop:
                raise ValueError(
                    f"an advance of loop {self.loop} delivers to loop {d.sequence.loop}"
                )
