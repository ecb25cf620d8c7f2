"""What a message on a key must be in a given run: the receiver's check before it acts.

:mod:`schemas.messages` decodes bytes into a message of the key's type and checks the rules
a message has on its own (:mod:`schemas.rules`). That still admits bytes that were never
meant for this run: an empty payload decodes as a Measurement of loop 0 at tick 0 with no
state, two stray bytes as a reply. :class:`RunContext` knows the run (its loops, their
dimensions, the number of ticks) and says, for a message received on a key, whether it is
one this run can have produced; :func:`decode_for` does both steps and raises
:class:`~schemas.errors.ProtocolError` naming the key and the problem. A node counts and
logs such a message as a protocol error, keeps its bytes raw, and never acts on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from schemas import keys
from schemas import messages as m
from schemas.errors import ProtocolError
from schemas.scenario import Scenario


def run_nodes(scenario: Scenario) -> set[str]:
    """Every node a run needs: scheduler, recorder, a plant and a controller per loop."""
    loops = {f"{role}/{lp.name}" for lp in scenario.loops for role in ("plant", "controller")}
    return {"scheduler", "recorder"} | loops


@dataclass(frozen=True, slots=True)
class LoopShape:
    index: int
    n: int
    m: int


@dataclass(frozen=True)
class RunContext:
    """The facts about a run that a message received in it must agree with."""

    run_id: str
    ticks: int
    loops: dict[str, LoopShape]

    @classmethod
    def of(cls, scenario: Scenario, *, run_id: str) -> RunContext:
        return cls(
            run_id=run_id,
            ticks=scenario.run.ticks,
            loops={lp.name: LoopShape(lp.index, lp.n, lp.m) for lp in scenario.loops},
        )

    def problem(self, kind: str, name: str | None, msg: Any) -> str | None:
        """What is wrong with ``msg`` received on a key of ``kind`` (and loop or node
        ``name``), or None when it is a message this run can have."""
        check = _CHECKS.get(kind)
        return None if check is None else check(self, name, msg)

    # -- helpers

    def _loop(self, name: str | None, loop: int) -> tuple[LoopShape | None, str | None]:
        shape = self.loops.get(name or "")
        if shape is None:
            return None, f"loop {name!r} is not a loop of this run"
        if loop != shape.index:
            return None, f"loop index {loop} on the key of loop {name!r} (index {shape.index})"
        return shape, None

    def _tick(self, what: str, t: int, *, end: bool = False) -> str | None:
        hi = self.ticks if end else self.ticks - 1
        if not 0 <= t <= hi:
            return f"{what} {t} is outside the run's ticks 0..{hi}"
        return None

    def _sequence(self, shape: LoopShape, seq: m.ControlSequence) -> str | None:
        if seq.m != shape.m:
            return f"a sequence of input dimension {seq.m}, the loop has {shape.m}"
        if seq.steps < 1:
            return "a sequence without a step"
        return None


def _measurement(ctx: RunContext, name: str | None, msg: m.Measurement) -> str | None:
    shape, bad = ctx._loop(name, msg.loop)
    if shape is None:
        return bad
    if len(msg.x) != shape.n:
        return f"a state of {len(msg.x)} components, the loop has {shape.n}"
    return ctx._tick("tick", msg.t)


def _reply(ctx: RunContext, name: str | None, msg: m.ControllerReply) -> str | None:
    shape, bad = ctx._loop(name, msg.loop)
    if shape is None:
        return bad
    if (bad := ctx._tick("tick", msg.t)) is not None:
        return bad
    seq = msg.sequence
    if seq is not None:
        if seq.t_sent != msg.t:
            return f"a reply to t={msg.t} carries a sequence computed at t={seq.t_sent}"
        return ctx._sequence(shape, seq)
    return None


def _advance(ctx: RunContext, name: str | None, msg: m.Advance) -> str | None:
    shape, bad = ctx._loop(name, msg.loop)
    if shape is None:
        return bad
    if (bad := ctx._tick("tick", msg.t, end=True)) is not None:
        return bad
    if msg.granted and ctx.ticks is not None and msg.t >= ctx.ticks:
        return f"a grant at t={msg.t}, after the run's last tick"
    for d in msg.deliveries:
        if (bad := ctx._sequence(shape, d.sequence)) is not None:
            return bad
    return None


def _run_start(ctx: RunContext, _name: str | None, msg: m.RunStart) -> str | None:
    if msg.run_id != ctx.run_id:
        return f"a RunStart of run {msg.run_id!r}"
    return None


def _run_stop(ctx: RunContext, _name: str | None, msg: m.RunStop) -> str | None:
    return ctx._tick("ticks_done", msg.ticks_done, end=True)


def _node_status(ctx: RunContext, name: str | None, msg: m.NodeStatus) -> str | None:
    if msg.node != name:
        return f"the status of node {msg.node!r} on the key of node {name!r}"
    return None


def _named_node(ctx: RunContext, name: str | None, msg: Any) -> str | None:
    if msg.node != name:
        return f"a {type(msg).__name__} of node {msg.node!r} on the key of node {name!r}"
    return None


_CHECKS = {
    "measurement": _measurement,
    "reply": _reply,
    "advance": _advance,
    "run_start": _run_start,
    "run_stop": _run_stop,
    "node_status": _node_status,
    "record": _named_node,
    "ack": _named_node,
}


def decode_for(ctx: RunContext, key: str, data: bytes, schema: type | None = None) -> Any:
    """The message ``data`` on ``key`` in the run ``ctx``: decoded (as ``schema``, by default
    the key's type) and checked; ProtocolError naming the key and the problem otherwise."""
    try:
        run_id, kind, name = keys.parse(key)
    except ProtocolError as exc:
        raise ProtocolError(f"{key}: {exc}") from None
    if run_id != ctx.run_id:
        raise ProtocolError(f"{key} is not a key of run {ctx.run_id}")
    cls = schema or keys.KIND_SCHEMA.get(kind)
    if cls is None:
        raise ProtocolError(f"{key} carries no messages")
    msg = m.decode(cls, data)
    if (problem := ctx.problem(kind, name, msg)) is not None:
        raise ProtocolError(f"{key}: {cls.schema_name}: {problem}")
    return msg


# -- what the recorder takes from a node: its record batches, and the records in them

_ROLES_OF_RECORDS = ("plant", "controller", "scheduler")
# kinds any node may record (its own status and log lines on its own key, channel events)
_ANY_NODE = {"channel_event"}
# kinds only one role sends or logs
_ROLE_KINDS = {
    "plant": {"measurement", "state"},
    "controller": {"reply"},
    "scheduler": {"advance", "tick", "run_start", "run_stop"},
}


def node_loops(ctx: RunContext, node: str) -> set[str] | None:
    """The loops a node of the run may speak for (``plant/loop-a``: loop-a; a process hosting
    several, ``plant/group-<first>-<last>``: those between), set() for the scheduler, None if
    ``node`` is no node of this run."""
    if node == "scheduler":
        return set()
    role, _, host = node.partition("/")
    if role not in ("plant", "controller") or not host:
        return None
    if host in ctx.loops:
        return {host}
    first, sep, last = host.removeprefix("group-").partition("-")
    if host.startswith("group-") and sep and first.isdigit() and last.isdigit():
        lo, hi = int(first), int(last)
        inside = {name for name, shape in ctx.loops.items() if lo <= shape.index <= hi}
        if lo < hi and inside:
            return inside
    return None


def loop_hosts(ctx: RunContext, tokens: set[str] | frozenset[str], role: str) -> dict[str, str]:
    """loop -> the node of ``role`` that hosts it, as the run's liveliness ``tokens`` show:
    a ``<role>/group-<first>-<last>`` process for the loops between, else the loop's own node
    (``plant/loop-a``, the one name a process hosting one loop has; a process of another name
    hosting several loops is taken for one per loop)."""
    hosts = {name: f"{role}/{name}" for name in ctx.loops}
    for token in sorted(tokens):
        if token.partition("/")[0] == role and token.removeprefix(role + "/") not in ctx.loops:
            for name in node_loops(ctx, token) or ():
                hosts[name] = token
    return hosts


def may_record(ctx: RunContext, node: str, loops: set[str], key: str) -> str | None:
    """Why ``node`` (speaking for ``loops``) may not record a message on ``key``, or None if
    it may: its own status and log lines, channel events, the messages of its role for its
    loops, and the bytes of a message it rejected (``<key>/_invalid`` of a key of the run)."""
    target = key[: -len(keys.INVALID_SUFFIX)] if keys.is_invalid(key) else key
    try:
        run_id, kind, name = keys.parse(target)
    except ProtocolError:
        return f"{key!r} is not a key of this run"
    if run_id != ctx.run_id:
        return f"{key!r} is a key of run {run_id!r}"
    if keys.is_invalid(key) or kind in _ANY_NODE:
        return None
    if kind in ("node_status", "log"):
        return None if name == node else f"{node} recorded a {kind} of {name!r}"
    role = node.partition("/")[0]
    if kind not in _ROLE_KINDS.get(role, set()):
        return f"a {role} does not send or log {kind} messages ({key})"
    if role != "scheduler" and name not in loops:
        return f"{node} does not host loop {name!r} ({key})"
    return None


def record_batch(ctx: RunContext, key: str, data: bytes) -> tuple[str, Any]:
    """``(node, batch)`` of a RecordBatch received on ``key`` (the protobuf object: its
    records' payloads are checked where they are written); ProtocolError if the key is not a
    record key of this run, the node is not one of the run's, the bytes do not decode
    strictly, or the batch names another node."""
    try:
        run_id, kind, node = keys.parse(key)
    except ProtocolError as exc:
        raise ProtocolError(f"{key}: {exc}") from None
    if run_id != ctx.run_id or kind != "record":
        raise ProtocolError(f"{key} is not a record key of run {ctx.run_id}")
    if node_loops(ctx, node) is None:
        raise ProtocolError(f"{key}: {node!r} is not a node of this run")
    batch = m.decode_proto(m.RecordBatch, data)
    if m.has_unknown_fields(batch):
        raise ProtocolError(f"{key}: {len(data)} bytes hold fields unknown to a RecordBatch")
    if batch.node != node:
        raise ProtocolError(f"{key}: a record batch of {batch.node!r}")
    return node, batch
