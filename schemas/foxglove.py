"""``foxglove.Log``: the one message of another contract that recordings carry.

Foxglove's Log panel (and Rerun's MCAP loader) show messages of the schema ``foxglove.Log``
(``schemas/proto/foxglove/Log.proto``, copied from the foxglove-sdk; MIT). Nodes record
their log lines as such messages on ``/log/<node>``, and the recorder writes every channel
event as one on ``/log/channel`` as well. The descriptor is built here, from the same
fields as the ``.proto`` file, so no generated code and no foxglove package is needed at
run time; tests/test_foxglove.py checks it against protoc's output for the ``.proto`` and
against the foxglove-sdk's own schema.

:class:`Log` mirrors the proto message like the ``ncs.v1`` dataclasses do, except that the
``google.protobuf.Timestamp`` field is one ``stamp_ns`` integer.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Any, ClassVar

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.unknown_fields import UnknownFieldSet

LOG_SCHEMA = "foxglove.Log"
PROTO_FILE_NAME = "foxglove/Log.proto"


class LogLevel(enum.IntEnum):
    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5

    @classmethod
    def of(cls, levelno: int) -> LogLevel:
        """The level of a :mod:`logging` level number."""
        if levelno <= logging.DEBUG:
            return cls.DEBUG
        if levelno <= logging.INFO:
            return cls.INFO
        if levelno <= logging.WARNING:
            return cls.WARNING
        if levelno <= logging.ERROR:
            return cls.ERROR
        return cls.FATAL


def _file_proto() -> descriptor_pb2.FileDescriptorProto:
    F = descriptor_pb2.FieldDescriptorProto
    f = descriptor_pb2.FileDescriptorProto(
        name=PROTO_FILE_NAME,
        package="foxglove",
        dependency=["google/protobuf/timestamp.proto"],
        syntax="proto3",
    )
    msg = f.message_type.add(name="Log")
    fields = [
        ("timestamp", 1, F.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
        ("level", 2, F.TYPE_ENUM, ".foxglove.Log.Level"),
        ("message", 3, F.TYPE_STRING, None),
        ("name", 4, F.TYPE_STRING, None),
        ("file", 5, F.TYPE_STRING, None),
        ("line", 6, F.TYPE_FIXED32, None),
    ]
    for name, number, type_, type_name in fields:
        fd = msg.field.add(
            name=name, number=number, label=F.LABEL_OPTIONAL, type=type_, json_name=name
        )
        if type_name:
            fd.type_name = type_name
    level = msg.enum_type.add(name="Level")
    for v in LogLevel:
        level.value.add(name=v.name, number=int(v))
    return f


def _timestamp_proto() -> descriptor_pb2.FileDescriptorProto:
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    return ts


_FILES = [_timestamp_proto(), _file_proto()]
_FDS_BYTES = descriptor_pb2.FileDescriptorSet(file=_FILES).SerializeToString()
_POOL = descriptor_pool.DescriptorPool()
for _f in _FILES:
    _POOL.Add(_f)
LogPb: type = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(LOG_SCHEMA))


def file_proto() -> descriptor_pb2.FileDescriptorProto:
    """A copy of the ``FileDescriptorProto`` of ``foxglove/Log.proto``."""
    return _file_proto()


def descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` (Log.proto and the Timestamp it uses): MCAP schema."""
    return _FDS_BYTES


@dataclass(frozen=True, slots=True, kw_only=True)
class Log:
    """A log line: when, how severe, the text, who (the node), where in the source."""

    stamp_ns: int = 0
    level: LogLevel = LogLevel.UNKNOWN
    message: str = ""
    name: str = ""
    file: str = ""
    line: int = 0

    schema_name: ClassVar[str] = LOG_SCHEMA


def to_proto(msg: Log) -> Any:
    sec, nsec = divmod(int(msg.stamp_ns), 1_000_000_000)
    pb = LogPb(
        level=int(msg.level),
        message=msg.message,
        name=msg.name,
        file=msg.file,
        line=msg.line & 0xFFFFFFFF,
    )
    # the Timestamp class of this module's own descriptor pool, not timestamp_pb2's
    pb.timestamp.seconds, pb.timestamp.nanos = sec, nsec
    return pb


def from_proto(pb: Any) -> Log:
    if pb.level not in LogLevel._value2member_map_:
        raise ValueError(f"level {pb.level} is not a foxglove.Log level")
    return Log(
        stamp_ns=pb.timestamp.seconds * 1_000_000_000 + pb.timestamp.nanos,
        level=LogLevel(pb.level),
        message=pb.message,
        name=pb.name,
        file=pb.file,
        line=pb.line,
    )


def has_unknown(pb: Any) -> bool:
    """Whether ``pb`` or its timestamp holds fields unknown to the schema."""
    return bool(len(UnknownFieldSet(pb))) or bool(len(UnknownFieldSet(pb.timestamp)))
