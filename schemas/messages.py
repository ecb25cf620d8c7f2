"""The wire contract in Python: every message type of ``ncs.v1``, and the one codec.

The contract is ``schemas/proto/ncs/v1/messages.proto``; the types here are generated from
it (:mod:`schemas.messages_types`, by :mod:`schemas.codegen`), so the bytes on the Zenoh bus
are what an MCAP recording stores, and a recording carries the schema (a serialized
``FileDescriptorSet``) that Rerun, Foxglove or plain ``google.protobuf`` decode it with.

Python code uses the frozen, slotted, keyword-only dataclasses, which mirror the proto
messages field for field (same names, same order; ``repeated`` fields are tuples, ``map``
fields dicts, enums :class:`enum.IntEnum` with the proto's value prefix dropped:
``SolveStatus.OPTIMAL`` is ``SOLVE_STATUS_OPTIMAL``, the same number).

* :func:`encode` turns a dataclass into bytes, :func:`decode` bytes back into a dataclass.
  Decoding bytes that are not a valid message of the schema asked for raises
  :class:`~schemas.errors.ProtocolError` naming the schema, never another exception.
  "Not valid" covers wire corruption, fields unknown to the schema (which is how the bytes of
  another message type usually show), enum numbers outside the enum and the rules of
  :mod:`schemas.rules` (a required enum left ``UNSPECIFIED``, a ``SEQUENCE`` reply without a
  sequence).
* :func:`decode_proto` is the fast path for bulk readers: it returns the raw protobuf object
  and only checks the wire format.
* :func:`file_descriptor_set` is the MCAP schema data; :data:`MESSAGE_TYPES` maps full schema
  names (``"ncs.v1.Tick"``) to dataclasses. :data:`FOREIGN_TYPES` holds the messages of
  other contracts that recordings carry (``foxglove.Log``, :mod:`schemas.foxglove`): the
  same functions encode and decode them.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage

from schemas import foxglove as _fox
from schemas import messages_pb2 as _pb
from schemas import messages_types as _t
from schemas.errors import ProtocolError
from schemas.messages_types import (
    ENUMS,
    MESSAGE_TYPES,
    PACKAGE,
    PROTO_FILE_NAME,
    Advance,
    Batch,
    BatchEntry,
    ChannelEvent,
    ChannelEventKind,
    ControllerReply,
    ControlSequence,
    Delivery,
    InputSource,
    Measurement,
    NodeState,
    NodeStatus,
    PlantState,
    Record,
    RecordAck,
    RecordBatch,
    ReplyKind,
    RunStart,
    RunStop,
    SolverStats,
    SolveStatus,
    Tick,
)
from schemas.rules import MODES, ROLES, STOP_REASONS

_FILE_PROTO = descriptor_pb2.FileDescriptorProto()
_pb.DESCRIPTOR.CopyToProto(_FILE_PROTO)
_FDS_BYTES = descriptor_pb2.FileDescriptorSet(file=[_FILE_PROTO]).SerializeToString()

# messages of other contracts that recordings carry (schemas.foxglove), by full name
FOREIGN_TYPES: dict[str, type] = {_fox.LOG_SCHEMA: _fox.Log}
_ALL_TYPES = {**MESSAGE_TYPES, **FOREIGN_TYPES}
_BY_NAME: dict[str | type, type] = {**_ALL_TYPES, **{c: c for c in _ALL_TYPES.values()}}
_PB_CLASSES = {**_t.PB_CLASSES, _fox.Log: _fox.LogPb}
_TO_PB = {**_t.TO_PB, _fox.Log: _fox.to_proto}
_FROM_PB = {**_t.FROM_PB, _fox.Log: _fox.from_proto}
_UNKNOWN = {**_t.UNKNOWN, _fox.Log: _fox.has_unknown}
_DESCRIPTOR_SETS = {_fox.LOG_SCHEMA: _fox.descriptor_set()}


def file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    """A copy of the ``FileDescriptorProto`` of ``ncs/v1/messages.proto``."""
    copy = descriptor_pb2.FileDescriptorProto()
    copy.CopyFrom(_FILE_PROTO)
    return copy


def file_descriptor_set(schema: str | None = None) -> bytes:
    """Serialized ``FileDescriptorSet`` of the file that defines ``schema``: the MCAP schema
    data (default: ``ncs/v1/messages.proto``, every ``ncs.v1`` message)."""
    if schema is None or schema in MESSAGE_TYPES:
        return _FDS_BYTES
    data = _DESCRIPTOR_SETS.get(schema)
    if data is None:
        raise ProtocolError(f"unknown schema {schema!r}")
    return data


def _type(schema: str | type) -> type:
    cls = _BY_NAME.get(schema)
    if cls is None:
        raise ProtocolError(f"unknown schema {schema!r}")
    return cls


def proto_class(schema: str | type) -> type[ProtoMessage]:
    """The protobuf message class for a full schema name (``"ncs.v1.Tick"``) or dataclass."""
    return _PB_CLASSES[_type(schema)]


def to_proto(msg: Any) -> ProtoMessage:
    """The protobuf object for a message dataclass."""
    conv = _TO_PB.get(type(msg))
    if conv is None:
        raise TypeError(f"{type(msg).__name__} is not an ncs message type")
    try:
        return conv(msg)
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"cannot encode {msg.schema_name}: {e}") from None


def encode(msg: Any) -> bytes:
    """Serialize a message dataclass to protobuf bytes."""
    return to_proto(msg).SerializeToString()


def _parse(cls: type, data: bytes) -> Any:
    try:
        return _PB_CLASSES[cls].FromString(data)
    except DecodeError as e:
        raise ProtocolError(f"{cls.schema_name}: {len(data)} bytes are not valid: {e}") from None
    except TypeError as e:
        raise ProtocolError(
            f"{cls.schema_name}: cannot decode a {type(data).__name__}: {e}"
        ) from None


def from_proto(pb: Any) -> Any:
    """The dataclass for a protobuf object; inconsistent content raises ProtocolError."""
    cls = _ALL_TYPES.get(pb.DESCRIPTOR.full_name)
    if cls is None or type(pb) is not _PB_CLASSES[cls]:
        raise ProtocolError(f"unknown schema {pb.DESCRIPTOR.full_name!r}")
    try:
        return _FROM_PB[cls](pb)
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"{cls.schema_name}: invalid message: {e}") from None


def decode(schema: str | type, data: bytes) -> Any:
    """Parse ``data`` as the message named ``schema`` (full name or dataclass).

    Raises ProtocolError, naming the schema, for an unknown schema, corrupt bytes, fields the
    schema does not know (typically another message type's bytes) and invalid content.
    """
    cls = _type(schema)
    pb = _checked(cls, data)
    try:
        return _FROM_PB[cls](pb)
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"{cls.schema_name}: invalid message: {e}") from None


def _checked(cls: type, data: bytes) -> Any:
    pb = _parse(cls, data)
    if _UNKNOWN[cls](pb):
        raise ProtocolError(
            f"{cls.schema_name}: {len(data)} bytes hold fields unknown to the schema "
            "(another message type?)"
        )
    return pb


def decode_container(schema: str | type, data: bytes) -> Any:
    """:func:`decode`'s checks of the bytes (wire format, unknown fields) without the
    dataclass: the protobuf object, for a message without rules whose parts are decoded
    one by one (a ``Batch``'s entries, a ``RecordBatch``'s records)."""
    return _checked(_type(schema), data)


def has_unknown_fields(pb: Any) -> bool:
    """Whether the protobuf object ``pb`` (or a message inside it) holds unknown fields."""
    return _UNKNOWN[_ALL_TYPES[pb.DESCRIPTOR.full_name]](pb)


def decode_proto(schema: str | type, data: bytes) -> Any:
    """Fast path for bulk readers: the raw protobuf object, wire format checked only.

    Field access is attribute access (``pb.x``, ``pb.t``); enums are plain ints. No check
    for unknown fields or content: use :func:`decode` for bytes from an untrusted source.
    """
    return _parse(_type(schema), data)


__all__ = [
    "has_unknown_fields",
    "ENUMS",
    "FOREIGN_TYPES",
    "MESSAGE_TYPES",
    "MODES",
    "PACKAGE",
    "PROTO_FILE_NAME",
    "ROLES",
    "STOP_REASONS",
    "Advance",
    "Batch",
    "BatchEntry",
    "ChannelEvent",
    "ChannelEventKind",
    "ControlSequence",
    "ControllerReply",
    "Delivery",
    "InputSource",
    "Measurement",
    "NodeState",
    "NodeStatus",
    "PlantState",
    "Record",
    "RecordAck",
    "RecordBatch",
    "ReplyKind",
    "RunStart",
    "RunStop",
    "SolveStatus",
    "SolverStats",
    "Tick",
    "decode",
    "decode_container",
    "decode_proto",
    "encode",
    "file_descriptor_proto",
    "file_descriptor_set",
    "from_proto",
    "proto_class",
    "to_proto",
]
