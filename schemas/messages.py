"""The wire contract: every message on the bus and in a recording, as protobuf ``ncs.v1``.

One protobuf file (``ncs/v1/messages.proto``, package ``ncs.v1``) is built in code as a
``FileDescriptorProto`` (no ``protoc``), so the very bytes that go on the Zenoh bus are what
the MCAP recording stores, and the recording carries the schema (a serialized
``FileDescriptorSet``) that Rerun, Foxglove or plain ``google.protobuf`` decode it with.

Python code never touches the protobuf objects: it uses the frozen, slotted, keyword-only
dataclasses below, which mirror the proto messages field for field (same names, same order;
``repeated`` fields become tuples, ``map`` fields dicts, enums :class:`enum.IntEnum`).

* :func:`encode` turns a dataclass into bytes, :func:`decode` bytes back into a dataclass.
  Decoding bytes that are not a valid message of the schema asked for raises
  :class:`~schemas.errors.ProtocolError` naming the schema, never another exception.
  "Not valid" covers wire corruption, fields unknown to the schema (which is how the bytes of
  another message type usually show), enum numbers outside the enum, a required enum left
  ``UNSPECIFIED`` and inconsistent data (a ``SEQUENCE`` reply without a sequence).
* :func:`decode_proto` is the fast path for bulk readers: it returns the raw protobuf object
  and only checks the wire format.
* :func:`file_descriptor_set` is the MCAP schema data; :data:`MESSAGE_TYPES` maps full schema
  names (``"ncs.v1.Tick"``) to dataclasses.

Units are in the field names: ticks are integers (``t``, ``t0``, ``ticks``), wall-clock time
is integer nanoseconds (``stamp_ns``, ``solve_time_ns``).

Enum value names in the proto are prefixed with the enum's name (``SOLVE_STATUS_OPTIMAL``)
because proto enum values share their package's scope (``UNUSED_GRANT`` exists in two enums);
the Python enums use the short names (``SolveStatus.OPTIMAL``) and the same numbers.
"""

from __future__ import annotations

import enum
import logging
import re
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, NamedTuple

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from google.protobuf.unknown_fields import UnknownFieldSet

from schemas.errors import ProtocolError

log = logging.getLogger(__name__)

PACKAGE = "ncs.v1"
PROTO_FILE_NAME = "ncs/v1/messages.proto"

MODES = ("lockstep", "realtime")
ROLES = ("scheduler", "plant", "controller", "recorder", "launcher")
STOP_REASONS = ("completed", "interrupted", "failed")


# --------------------------------------------------------------------------- enums


class SolveStatus(enum.IntEnum):
    """Outcome of one OCP solve, as carried by a control sequence."""

    UNSPECIFIED = 0
    OPTIMAL = 1
    INFEASIBLE_TAIL = 2  # infeasible: fell back to the tail of the last accepted plan
    INFEASIBLE_SOFT = 3  # infeasible: soft contraction constraint
    SOLVER_FAILED = 4


class ReplyKind(enum.IntEnum):
    """What a controller answers when the channel grants it a slot."""

    UNSPECIFIED = 0
    SEQUENCE = 1
    UNUSED_GRANT = 2


class InputSource(enum.IntEnum):
    """Where the input a plant applied at tick ``t`` came from."""

    UNSPECIFIED = 0
    NEW_SEQUENCE = 1  # from a sequence delivered this tick
    BUFFER = 2
    FALLBACK_ZERO = 3
    FALLBACK_HOLD = 4


class ChannelEventKind(enum.IntEnum):
    """Something noteworthy the channel scheduler did or saw."""

    UNSPECIFIED = 0
    DROP = 1
    DELAY = 2
    IDLE_SLOT = 3
    UNUSED_GRANT = 4  # no longer emitted (the reply's kind says it); kept for old files
    BUFFER_UNDERRUN = 5
    DEADLINE_MISS = 6
    PROTOCOL_ERROR = 7
    STALE_SEQUENCE = 8  # older than the buffer, discarded
    SKIPPED_MEASUREMENT = 9  # a controller behind real time answered a newer one instead
    DIVERGED = 10  # the plant's state overflowed to inf or became nan (once per loop)


class NodeState(enum.IntEnum):
    """Life cycle of a node process."""

    UNSPECIFIED = 0
    READY = 1
    RUNNING = 2
    DONE = 3
    FAILED = 4


ENUMS: tuple[type[enum.IntEnum], ...] = (
    SolveStatus,
    ReplyKind,
    InputSource,
    ChannelEventKind,
    NodeState,
)


# --------------------------------------------------------------------------- helpers


class _EnumByNumber(dict[int, enum.IntEnum]):
    """number -> member; a dict lookup is several times cheaper than calling the enum."""

    def __init__(self, enum_type: type[enum.IntEnum]) -> None:
        super().__init__((m.value, m) for m in enum_type)
        self.enum_type = enum_type

    def __missing__(self, number: int) -> enum.IntEnum:
        raise ValueError(f"{number} is not a valid {self.enum_type.__name__}")


_SOLVE_STATUS = _EnumByNumber(SolveStatus)
_REPLY_KIND = _EnumByNumber(ReplyKind)
_INPUT_SOURCE = _EnumByNumber(InputSource)
_CHANNEL_EVENT_KIND = _EnumByNumber(ChannelEventKind)
_NODE_STATE = _EnumByNumber(NodeState)


def _coerce_enum(obj: Any, name: str, enum_type: type[enum.IntEnum], required: bool) -> None:
    value = getattr(obj, name)
    if type(value) is not enum_type:
        value = enum_type(value)  # ValueError for a number outside the enum
        object.__setattr__(obj, name, value)
    if required and value == 0:
        raise ValueError(f"{name} must not be {enum_type.__name__}.UNSPECIFIED")


def _coerce_tuple(obj: Any, name: str) -> None:
    value = getattr(obj, name)
    if type(value) is not tuple:
        object.__setattr__(obj, name, tuple(value))


def _coerce_dict(obj: Any, name: str) -> None:
    value = getattr(obj, name)
    if type(value) is not dict:
        object.__setattr__(obj, name, dict(value))


def _check_loop(loop: int, *, allow_none: bool = False) -> None:
    if loop < (-1 if allow_none else 0):
        raise ValueError(f"loop index {loop} is negative")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} {value!r} is not one of {', '.join(choices)}")


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True, slots=True, kw_only=True)
class RunStart:
    """First message of a run: the scenario, seed, mode and which loops exist."""

    schema_name: ClassVar[str] = "ncs.v1.RunStart"

    run_id: str
    scenario_path: str
    scenario_toml: str  # the whole scenario file text
    seed: int
    mode: str  # "lockstep" | "realtime"
    ticks: int
    tick_period_ns: int
    loops: tuple[str, ...]  # loop names, in loop-index order
    versions: dict[str, str] = field(default_factory=dict)
    stamp_ns: int

    def __post_init__(self) -> None:
        _check_choice("mode", self.mode, MODES)
        _coerce_tuple(self, "loops")
        _coerce_dict(self, "versions")


@dataclass(frozen=True, slots=True, kw_only=True)
class Tick:
    """The clock: tick ``t`` starts; ``granted`` loops may use the channel in this slot."""

    schema_name: ClassVar[str] = "ncs.v1.Tick"

    t: int
    stamp_ns: int
    granted: tuple[int, ...] = ()  # loop indices granted in this slot
    slot: int = 0  # index in the periodic slot table

    def __post_init__(self) -> None:
        _coerce_tuple(self, "granted")


@dataclass(frozen=True, slots=True, kw_only=True)
class Measurement:
    """A plant's state at tick ``t``, sent to its controller."""

    schema_name: ClassVar[str] = "ncs.v1.Measurement"

    loop: int
    t: int
    stamp_ns: int
    x: tuple[float, ...]

    def __post_init__(self) -> None:
        _check_loop(self.loop)
        _coerce_tuple(self, "x")


@dataclass(frozen=True, slots=True, kw_only=True)
class ControlSequence:
    """A plan of inputs: ``steps = len(u) // m`` rows of ``m`` inputs, from tick ``t0`` on."""

    schema_name: ClassVar[str] = "ncs.v1.ControlSequence"

    loop: int
    t_sent: int  # tick of the measurement it was computed from
    t0: int  # first tick it applies to
    m: int  # input dimension
    u: tuple[float, ...]  # row-major, len(u) == steps * m
    status: SolveStatus

    def __post_init__(self) -> None:
        _check_loop(self.loop)
        _coerce_tuple(self, "u")
        _coerce_enum(self, "status", SolveStatus, True)
        if self.m < 1:
            raise ValueError(f"input dimension m={self.m} must be at least 1")
        if len(self.u) % self.m:
            raise ValueError(f"len(u)={len(self.u)} is not a multiple of m={self.m}")

    @property
    def steps(self) -> int:
        """Number of input rows in the plan."""
        return len(self.u) // self.m

    def row(self, k: int) -> tuple[float, ...]:
        """The input for tick ``t0 + k``."""
        if not 0 <= k < self.steps:
            raise IndexError(f"step {k} outside a {self.steps}-step sequence")
        return self.u[k * self.m : (k + 1) * self.m]


@dataclass(frozen=True, slots=True, kw_only=True)
class SolverStats:
    """How one OCP solve went."""

    schema_name: ClassVar[str] = "ncs.v1.SolverStats"

    status: SolveStatus
    iterations: int
    solve_time_ns: int
    objective: float
    slack: float  # alpha * Vref - V(x_h); negative means the contraction is violated
    problem: str  # "OCP-1", "OCP-2_3", "OCP-3", ...
    horizon: int

    def __post_init__(self) -> None:
        _coerce_enum(self, "status", SolveStatus, True)


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerReply:
    """A controller's answer for one granted slot: a sequence, or "grant not used"."""

    schema_name: ClassVar[str] = "ncs.v1.ControllerReply"

    loop: int
    t: int
    stamp_ns: int
    kind: ReplyKind
    sequence: ControlSequence | None = None
    stats: SolverStats | None = None

    def __post_init__(self) -> None:
        _check_loop(self.loop)
        _coerce_enum(self, "kind", ReplyKind, True)
        if self.kind is ReplyKind.SEQUENCE:
            if self.sequence is None:
                raise ValueError("a SEQUENCE reply carries no sequence")
            if self.sequence.loop != self.loop:
                raise ValueError(
                    f"reply for loop {self.loop} carries a sequence for loop {self.sequence.loop}"
                )
        elif self.sequence is not None:
            raise ValueError("an UNUSED_GRANT reply carries a sequence")


@dataclass(frozen=True, slots=True, kw_only=True)
class Apply:
    """The channel delivers these sequences to their plants at tick ``t``."""

    schema_name: ClassVar[str] = "ncs.v1.Apply"

    t: int
    stamp_ns: int
    deliveries: tuple[ControlSequence, ...] = ()

    def __post_init__(self) -> None:
        _coerce_tuple(self, "deliveries")


@dataclass(frozen=True, slots=True, kw_only=True)
class PlantState:
    """What a plant did at tick ``t``: state, applied input, Lyapunov value, input source."""

    schema_name: ClassVar[str] = "ncs.v1.PlantState"

    loop: int
    t: int
    stamp_ns: int
    x: tuple[float, ...]  # state at t
    u: tuple[float, ...]  # input applied at t
    v: float  # V(x(t))
    source: InputSource
    seq_t0: int = -1  # t0 of the sequence the input came from; -1 if none
    seq_status: SolveStatus = SolveStatus.UNSPECIFIED

    def __post_init__(self) -> None:
        _check_loop(self.loop)
        _coerce_tuple(self, "x")
        _coerce_tuple(self, "u")
        _coerce_enum(self, "source", InputSource, True)
        _coerce_enum(self, "seq_status", SolveStatus, False)


@dataclass(frozen=True, slots=True, kw_only=True)
class ChannelEvent:
    """A drop, delay, idle slot, unused grant, underrun, deadline miss, error, stale sequence."""

    schema_name: ClassVar[str] = "ncs.v1.ChannelEvent"

    t: int
    stamp_ns: int
    loop: int = -1  # -1 if the event concerns no loop
    kind: ChannelEventKind
    delay_ticks: int = 0
    lateness_ns: int = 0
    detail: str = ""

    def __post_init__(self) -> None:
        _check_loop(self.loop, allow_none=True)
        _coerce_enum(self, "kind", ChannelEventKind, True)


@dataclass(frozen=True, slots=True, kw_only=True)
class NodeStatus:
    """A node's heartbeat: its state and how many messages it published per key."""

    schema_name: ClassVar[str] = "ncs.v1.NodeStatus"

    node: str  # e.g. "plant/alg1-nominal"
    role: str  # one of ROLES
    state: NodeState
    stamp_ns: int
    published: dict[str, int] = field(default_factory=dict)  # key expression -> count
    protocol_errors: int = 0
    detail: str = ""
    pid: int = 0

    def __post_init__(self) -> None:
        _check_choice("role", self.role, ROLES)
        _coerce_enum(self, "state", NodeState, True)
        _coerce_dict(self, "published")


@dataclass(frozen=True, slots=True, kw_only=True)
class RunStop:
    """Last message of a run."""

    schema_name: ClassVar[str] = "ncs.v1.RunStop"

    stamp_ns: int
    ticks_done: int
    reason: str  # one of STOP_REASONS
    detail: str = ""

    def __post_init__(self) -> None:
        _check_choice("reason", self.reason, STOP_REASONS)


@dataclass(frozen=True, slots=True, kw_only=True)
class BatchEntry:
    """One message inside a :class:`Batch`: its key expression and its encoded bytes."""

    schema_name: ClassVar[str] = "ncs.v1.BatchEntry"

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True, kw_only=True)
class Batch:
    """Several messages of one kind that one node publishes at once (a group process's
    loops at a tick), in one Zenoh put on ``ncs/<run>/batch/<kind>/<node>``: each Zenoh
    message costs ~80 us of CPU on the sender and on every receiver, whatever its size.
    Receivers and the recorder unpack the entries, which are recorded on their own keys:
    the recording is the same as with one put per message."""

    schema_name: ClassVar[str] = "ncs.v1.Batch"

    entries: tuple[BatchEntry, ...] = ()


# --------------------------------------------------------------------------- proto schema

# Field specs in proto field-number order (number = position + 1). A type is a scalar
# ("int64", "double", ...), "repeated <scalar or message>", "map<string,<scalar>>", an enum
# name or a message name. Each list must match its dataclass (checked at import time below).
_SPEC: dict[str, tuple[tuple[str, str], ...]] = {
    "RunStart": (
        ("run_id", "string"),
        ("scenario_path", "string"),
        ("scenario_toml", "string"),
        ("seed", "int64"),
        ("mode", "string"),
        ("ticks", "int64"),
        ("tick_period_ns", "int64"),
        ("loops", "repeated string"),
        ("versions", "map<string,string>"),
        ("stamp_ns", "int64"),
    ),
    "Tick": (
        ("t", "int64"),
        ("stamp_ns", "int64"),
        ("granted", "repeated int32"),
        ("slot", "int32"),
    ),
    "Measurement": (
        ("loop", "int32"),
        ("t", "int64"),
        ("stamp_ns", "int64"),
        ("x", "repeated double"),
    ),
    "ControlSequence": (
        ("loop", "int32"),
        ("t_sent", "int64"),
        ("t0", "int64"),
        ("m", "int32"),
        ("u", "repeated double"),
        ("status", "SolveStatus"),
    ),
    "SolverStats": (
        ("status", "SolveStatus"),
        ("iterations", "int32"),
        ("solve_time_ns", "int64"),
        ("objective", "double"),
        ("slack", "double"),
        ("problem", "string"),
        ("horizon", "int32"),
    ),
    "ControllerReply": (
        ("loop", "int32"),
        ("t", "int64"),
        ("stamp_ns", "int64"),
        ("kind", "ReplyKind"),
        ("sequence", "ControlSequence"),
        ("stats", "SolverStats"),
    ),
    "Apply": (
        ("t", "int64"),
        ("stamp_ns", "int64"),
        ("deliveries", "repeated ControlSequence"),
    ),
    "PlantState": (
        ("loop", "int32"),
        ("t", "int64"),
        ("stamp_ns", "int64"),
        ("x", "repeated double"),
        ("u", "repeated double"),
        ("v", "double"),
        ("source", "InputSource"),
        ("seq_t0", "int64"),
        ("seq_status", "SolveStatus"),
    ),
    "ChannelEvent": (
        ("t", "int64"),
        ("stamp_ns", "int64"),
        ("loop", "int32"),
        ("kind", "ChannelEventKind"),
        ("delay_ticks", "int32"),
        ("lateness_ns", "int64"),
        ("detail", "string"),
    ),
    "NodeStatus": (
        ("node", "string"),
        ("role", "string"),
        ("state", "NodeState"),
        ("stamp_ns", "int64"),
        ("published", "map<string,uint64>"),
        ("protocol_errors", "uint64"),
        ("detail", "string"),
        ("pid", "int32"),
    ),
    "RunStop": (
        ("stamp_ns", "int64"),
        ("ticks_done", "int64"),
        ("reason", "string"),
        ("detail", "string"),
    ),
    "BatchEntry": (
        ("key", "string"),
        ("payload", "bytes"),
    ),
    "Batch": (("entries", "repeated BatchEntry"),),
}

_FD = descriptor_pb2.FieldDescriptorProto
_SCALAR_TYPES = {
    "int32": _FD.TYPE_INT32,
    "int64": _FD.TYPE_INT64,
    "uint64": _FD.TYPE_UINT64,
    "double": _FD.TYPE_DOUBLE,
    "string": _FD.TYPE_STRING,
    "bytes": _FD.TYPE_BYTES,
}
_MAP_RE = re.compile(r"map<string,(\w+)>")


def _upper_snake(camel: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", camel).upper()


def _set_type(f: descriptor_pb2.FieldDescriptorProto, type_name: str) -> None:
    if type_name in _SCALAR_TYPES:
        f.type = _SCALAR_TYPES[type_name]
    elif type_name in {e.__name__ for e in ENUMS}:
        f.type = _FD.TYPE_ENUM
        f.type_name = f".{PACKAGE}.{type_name}"
    elif type_name in _SPEC:
        f.type = _FD.TYPE_MESSAGE
        f.type_name = f".{PACKAGE}.{type_name}"
    else:  # pragma: no cover - a typo in _SPEC
        raise AssertionError(f"unknown field type {type_name!r}")


def _build_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE_NAME, package=PACKAGE, syntax="proto3")
    for e in ENUMS:
        prefix = _upper_snake(e.__name__)
        ep = fdp.enum_type.add(name=e.__name__)
        for member in e:
            ep.value.add(name=f"{prefix}_{member.name}", number=member.value)
    for msg_name, spec in _SPEC.items():
        mp = fdp.message_type.add(name=msg_name)
        for number, (field_name, type_name) in enumerate(spec, start=1):
            f = mp.field.add(name=field_name, number=number)
            f.label = _FD.LABEL_OPTIONAL
            if (m := _MAP_RE.fullmatch(type_name)) is not None:
                entry_name = "".join(p.capitalize() for p in field_name.split("_")) + "Entry"
                entry = mp.nested_type.add(name=entry_name)
                entry.options.map_entry = True
                key = entry.field.add(name="key", number=1, label=_FD.LABEL_OPTIONAL)
                _set_type(key, "string")
                val = entry.field.add(name="value", number=2, label=_FD.LABEL_OPTIONAL)
                _set_type(val, m.group(1))
                f.label = _FD.LABEL_REPEATED
                f.type = _FD.TYPE_MESSAGE
                f.type_name = f".{PACKAGE}.{msg_name}.{entry_name}"
            elif type_name.startswith("repeated "):
                f.label = _FD.LABEL_REPEATED
                _set_type(f, type_name.removeprefix("repeated "))
            else:
                _set_type(f, type_name)
    return fdp


_FILE_PROTO = _build_file()
_POOL = descriptor_pool.DescriptorPool()
_FILE_DESCRIPTOR = _POOL.Add(_FILE_PROTO)
_FDS_BYTES = descriptor_pb2.FileDescriptorSet(file=[_FILE_PROTO]).SerializeToString()

_PB: dict[str, type[ProtoMessage]] = {
    name: message_factory.GetMessageClass(_FILE_DESCRIPTOR.message_types_by_name[name])
    for name in _SPEC
}
_PbRunStart = _PB["RunStart"]
_PbTick = _PB["Tick"]
_PbMeasurement = _PB["Measurement"]
_PbControlSequence = _PB["ControlSequence"]
_PbSolverStats = _PB["SolverStats"]
_PbControllerReply = _PB["ControllerReply"]
_PbApply = _PB["Apply"]
_PbPlantState = _PB["PlantState"]
_PbChannelEvent = _PB["ChannelEvent"]
_PbNodeStatus = _PB["NodeStatus"]
_PbRunStop = _PB["RunStop"]
_PbBatchEntry = _PB["BatchEntry"]
_PbBatch = _PB["Batch"]


def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """A copy of the ``FileDescriptorProto`` of ``ncs/v1/messages.proto``."""
    copy = descriptor_pb2.FileDescriptorProto()
    copy.CopyFrom(_FILE_PROTO)
    return copy


def file_descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` holding the one file: the MCAP schema data."""
    return _FDS_BYTES


# --------------------------------------------------------------------------- conversions
# Written out per type: one keyword constructor call each way, no per-field reflection.


def _cs_to_pb(m: ControlSequence) -> ProtoMessage:
    return _PbControlSequence(loop=m.loop, t_sent=m.t_sent, t0=m.t0, m=m.m, u=m.u, status=m.status)


def _cs_from_pb(p: Any) -> ControlSequence:
    return ControlSequence(
        loop=p.loop,
        t_sent=p.t_sent,
        t0=p.t0,
        m=p.m,
        u=tuple(p.u),
        status=_SOLVE_STATUS[p.status],
    )


def _stats_to_pb(m: SolverStats) -> ProtoMessage:
    return _PbSolverStats(
        status=m.status,
        iterations=m.iterations,
        solve_time_ns=m.solve_time_ns,
        objective=m.objective,
        slack=m.slack,
        problem=m.problem,
        horizon=m.horizon,
    )


def _stats_from_pb(p: Any) -> SolverStats:
    return SolverStats(
        status=_SOLVE_STATUS[p.status],
        iterations=p.iterations,
        solve_time_ns=p.solve_time_ns,
        objective=p.objective,
        slack=p.slack,
        problem=p.problem,
        horizon=p.horizon,
    )


def _run_start_to_pb(m: RunStart) -> ProtoMessage:
    return _PbRunStart(
        run_id=m.run_id,
        scenario_path=m.scenario_path,
        scenario_toml=m.scenario_toml,
        seed=m.seed,
        mode=m.mode,
        ticks=m.ticks,
        tick_period_ns=m.tick_period_ns,
        loops=m.loops,
        versions=m.versions,
        stamp_ns=m.stamp_ns,
    )


def _run_start_from_pb(p: Any) -> RunStart:
    return RunStart(
        run_id=p.run_id,
        scenario_path=p.scenario_path,
        scenario_toml=p.scenario_toml,
        seed=p.seed,
        mode=p.mode,
        ticks=p.ticks,
        tick_period_ns=p.tick_period_ns,
        loops=tuple(p.loops),
        versions=dict(p.versions),
        stamp_ns=p.stamp_ns,
    )


def _tick_to_pb(m: Tick) -> ProtoMessage:
    return _PbTick(t=m.t, stamp_ns=m.stamp_ns, granted=m.granted, slot=m.slot)


def _tick_from_pb(p: Any) -> Tick:
    return Tick(t=p.t, stamp_ns=p.stamp_ns, granted=tuple(p.granted), slot=p.slot)


def _meas_to_pb(m: Measurement) -> ProtoMessage:
    return _PbMeasurement(loop=m.loop, t=m.t, stamp_ns=m.stamp_ns, x=m.x)


def _meas_from_pb(p: Any) -> Measurement:
    return Measurement(loop=p.loop, t=p.t, stamp_ns=p.stamp_ns, x=tuple(p.x))


def _reply_to_pb(m: ControllerReply) -> ProtoMessage:
    return _PbControllerReply(
        loop=m.loop,
        t=m.t,
        stamp_ns=m.stamp_ns,
        kind=m.kind,
        sequence=None if m.sequence is None else _cs_to_pb(m.sequence),
        stats=None if m.stats is None else _stats_to_pb(m.stats),
    )


def _reply_from_pb(p: Any) -> ControllerReply:
    return ControllerReply(
        loop=p.loop,
        t=p.t,
        stamp_ns=p.stamp_ns,
        kind=_REPLY_KIND[p.kind],
        sequence=_cs_from_pb(p.sequence) if p.HasField("sequence") else None,
        stats=_stats_from_pb(p.stats) if p.HasField("stats") else None,
    )


def _apply_to_pb(m: Apply) -> ProtoMessage:
    return _PbApply(t=m.t, stamp_ns=m.stamp_ns, deliveries=[_cs_to_pb(d) for d in m.deliveries])


def _apply_from_pb(p: Any) -> Apply:
    return Apply(t=p.t, stamp_ns=p.stamp_ns, deliveries=tuple(_cs_from_pb(d) for d in p.deliveries))


def _state_to_pb(m: PlantState) -> ProtoMessage:
    return _PbPlantState(
        loop=m.loop,
        t=m.t,
        stamp_ns=m.stamp_ns,
        x=m.x,
        u=m.u,
        v=m.v,
        source=m.source,
        seq_t0=m.seq_t0,
        seq_status=m.seq_status,
    )


def _state_from_pb(p: Any) -> PlantState:
    return PlantState(
        loop=p.loop,
        t=p.t,
        stamp_ns=p.stamp_ns,
        x=tuple(p.x),
        u=tuple(p.u),
        v=p.v,
        source=_INPUT_SOURCE[p.source],
        seq_t0=p.seq_t0,
        seq_status=_SOLVE_STATUS[p.seq_status],
    )


def _event_to_pb(m: ChannelEvent) -> ProtoMessage:
    return _PbChannelEvent(
        t=m.t,
        stamp_ns=m.stamp_ns,
        loop=m.loop,
        kind=m.kind,
        delay_ticks=m.delay_ticks,
        lateness_ns=m.lateness_ns,
        detail=m.detail,
    )


def _event_from_pb(p: Any) -> ChannelEvent:
    return ChannelEvent(
        t=p.t,
        stamp_ns=p.stamp_ns,
        loop=p.loop,
        kind=_CHANNEL_EVENT_KIND[p.kind],
        delay_ticks=p.delay_ticks,
        lateness_ns=p.lateness_ns,
        detail=p.detail,
    )


def _status_to_pb(m: NodeStatus) -> ProtoMessage:
    return _PbNodeStatus(
        node=m.node,
        role=m.role,
        state=m.state,
        stamp_ns=m.stamp_ns,
        published=m.published,
        protocol_errors=m.protocol_errors,
        detail=m.detail,
        pid=m.pid,
    )


def _status_from_pb(p: Any) -> NodeStatus:
    return NodeStatus(
        node=p.node,
        role=p.role,
        state=_NODE_STATE[p.state],
        stamp_ns=p.stamp_ns,
        published=dict(p.published),
        protocol_errors=p.protocol_errors,
        detail=p.detail,
        pid=p.pid,
    )


def _stop_to_pb(m: RunStop) -> ProtoMessage:
    return _PbRunStop(
        stamp_ns=m.stamp_ns, ticks_done=m.ticks_done, reason=m.reason, detail=m.detail
    )


def _stop_from_pb(p: Any) -> RunStop:
    return RunStop(stamp_ns=p.stamp_ns, ticks_done=p.ticks_done, reason=p.reason, detail=p.detail)


def _entry_to_pb(m: BatchEntry) -> ProtoMessage:
    return _PbBatchEntry(key=m.key, payload=m.payload)


def _entry_from_pb(p: Any) -> BatchEntry:
    return BatchEntry(key=p.key, payload=p.payload)


def _batch_to_pb(m: Batch) -> ProtoMessage:
    return _PbBatch(entries=[_PbBatchEntry(key=e.key, payload=e.payload) for e in m.entries])


def _batch_from_pb(p: Any) -> Batch:
    return Batch(entries=tuple(BatchEntry(key=e.key, payload=e.payload) for e in p.entries))


def _batch_nested(p: Any) -> tuple[Any, ...]:
    return tuple(p.entries)


def _reply_nested(p: Any) -> tuple[Any, ...]:
    return tuple(getattr(p, n) for n in ("sequence", "stats") if p.HasField(n))


def _apply_nested(p: Any) -> tuple[Any, ...]:
    return tuple(p.deliveries)


class _Codec(NamedTuple):
    schema_name: str
    cls: type
    pb: type[ProtoMessage]
    to_pb: Callable[[Any], ProtoMessage]
    from_pb: Callable[[Any], Any]
    nested: Callable[[Any], tuple[Any, ...]] | None  # sub-messages to check for unknown fields


def _codec(
    cls: type,
    to_pb: Callable[[Any], ProtoMessage],
    from_pb: Callable[[Any], Any],
    nested: Callable[[Any], tuple[Any, ...]] | None = None,
) -> _Codec:
    name: str = cls.schema_name  # type: ignore[attr-defined]
    return _Codec(name, cls, _PB[name.removeprefix(PACKAGE + ".")], to_pb, from_pb, nested)


_CODEC_LIST = (
    _codec(RunStart, _run_start_to_pb, _run_start_from_pb),
    _codec(Tick, _tick_to_pb, _tick_from_pb),
    _codec(Measurement, _meas_to_pb, _meas_from_pb),
    _codec(ControlSequence, _cs_to_pb, _cs_from_pb),
    _codec(SolverStats, _stats_to_pb, _stats_from_pb),
    _codec(ControllerReply, _reply_to_pb, _reply_from_pb, _reply_nested),
    _codec(Apply, _apply_to_pb, _apply_from_pb, _apply_nested),
    _codec(PlantState, _state_to_pb, _state_from_pb),
    _codec(ChannelEvent, _event_to_pb, _event_from_pb),
    _codec(NodeStatus, _status_to_pb, _status_from_pb),
    _codec(RunStop, _stop_to_pb, _stop_from_pb),
    _codec(BatchEntry, _entry_to_pb, _entry_from_pb),
    _codec(Batch, _batch_to_pb, _batch_from_pb, _batch_nested),
)

_BY_TYPE: dict[type, _Codec] = {c.cls: c for c in _CODEC_LIST}
_BY_NAME: dict[str | type, _Codec] = {c.schema_name: c for c in _CODEC_LIST} | _BY_TYPE

MESSAGE_TYPES: dict[str, type] = {c.schema_name: c.cls for c in _CODEC_LIST}
"""Full schema name (``"ncs.v1.Tick"``) -> dataclass."""


def _check_contract() -> None:
    """The dataclasses and the proto messages must agree field for field, in order."""
    for codec in _CODEC_LIST:
        py_fields = [f.name for f in fields(codec.cls)]
        pb_fields = [f.name for f in codec.pb.DESCRIPTOR.fields]
        if codec.pb.DESCRIPTOR.full_name != codec.schema_name or py_fields != pb_fields:
            raise AssertionError(f"{codec.schema_name}: {py_fields} != {pb_fields}")
    if set(_SPEC) != {c.schema_name.removeprefix(PACKAGE + ".") for c in _CODEC_LIST}:
        raise AssertionError("a message in _SPEC has no dataclass")


_check_contract()


# --------------------------------------------------------------------------- public codec


def proto_class(schema: str | type) -> type[ProtoMessage]:
    """The protobuf message class for a full schema name (``"ncs.v1.Tick"``) or dataclass."""
    return _codec_for(schema).pb


def to_proto(msg: Any) -> ProtoMessage:
    """The protobuf object for a message dataclass."""
    codec = _BY_TYPE.get(type(msg))
    if codec is None:
        raise TypeError(f"{type(msg).__name__} is not an ncs message type")
    try:
        return codec.to_pb(msg)
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"cannot encode {codec.schema_name}: {e}") from None


def encode(msg: Any) -> bytes:
    """Serialize a message dataclass to protobuf bytes."""
    return to_proto(msg).SerializeToString()


def _codec_for(schema: str | type) -> _Codec:
    codec = _BY_NAME.get(schema)
    if codec is None:
        raise ProtocolError(f"unknown schema {schema!r}")
    return codec


def _parse(codec: _Codec, data: bytes) -> Any:
    try:
        return codec.pb.FromString(data)
    except DecodeError as e:
        raise ProtocolError(f"{codec.schema_name}: {len(data)} bytes are not valid: {e}") from None
    except TypeError as e:
        raise ProtocolError(
            f"{codec.schema_name}: cannot decode a {type(data).__name__}: {e}"
        ) from None


def from_proto(pb: Any) -> Any:
    """The dataclass for a protobuf object; inconsistent content raises ProtocolError."""
    codec = _BY_NAME.get(pb.DESCRIPTOR.full_name)
    if codec is None or type(pb) is not codec.pb:
        raise ProtocolError(f"unknown schema {pb.DESCRIPTOR.full_name!r}")
    try:
        return codec.from_pb(pb)
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"{codec.schema_name}: invalid message: {e}") from None


def decode(schema: str | type, data: bytes) -> Any:
    """Parse ``data`` as the message named ``schema`` (full name or dataclass).

    Raises ProtocolError, naming the schema, for an unknown schema, corrupt bytes, fields the
    schema does not know (typically another message type's bytes) and invalid content.
    """
    codec = _codec_for(schema)
    pb = _parse(codec, data)
    if len(UnknownFieldSet(pb)) or (
        codec.nested is not None and any(len(UnknownFieldSet(s)) for s in codec.nested(pb))
    ):
        raise ProtocolError(
            f"{codec.schema_name}: {len(data)} bytes hold fields unknown to the schema "
            "(another message type?)"
        )
    try:
        return codec.from_pb(pb)
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"{codec.schema_name}: invalid message: {e}") from None


def decode_proto(schema: str | type, data: bytes) -> Any:
    """Fast path for bulk readers: the raw protobuf object, wire format checked only.

    Field access is attribute access (``pb.x``, ``pb.t``); enums are plain ints. No check
    for unknown fields or content: use :func:`decode` for bytes from an untrusted source.
    """
    return _parse(_codec_for(schema), data)


__all__ = [
    "ENUMS",
    "MESSAGE_TYPES",
    "MODES",
    "PACKAGE",
    "PROTO_FILE_NAME",
    "ROLES",
    "STOP_REASONS",
    "Apply",
    "Batch",
    "BatchEntry",
    "ChannelEvent",
    "ChannelEventKind",
    "ControlSequence",
    "ControllerReply",
    "InputSource",
    "Measurement",
    "NodeState",
    "NodeStatus",
    "PlantState",
    "ReplyKind",
    "RunStart",
    "RunStop",
    "SolveStatus",
    "SolverStats",
    "Tick",
    "decode",
    "decode_proto",
    "encode",
    "file_descriptor_proto",
    "file_descriptor_set",
    "from_proto",
    "proto_class",
    "to_proto",
]
