"""foxglove.Log in recordings: one schema, three sources that agree, and a real run's logs.

The descriptor that schemas/foxglove.py builds is compared with protoc's compilation of the
vendored ``schemas/proto/foxglove/Log.proto`` and with the foxglove-sdk's own schema; the
bytes it encodes with the sdk's encoder. A real bus run's recording is then read with the
``mcap`` library and ``mcap-protobuf-support`` alone (no code of ours): every node's log
lines are on ``/log/<node>`` and every channel event is a line on ``/log/channel``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2

from schemas import foxglove as fox
from schemas import messages as m

ROOT = Path(__file__).resolve().parents[1]


def _log_message(fds_bytes: bytes) -> descriptor_pb2.DescriptorProto:
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    (f,) = [f for f in fds.file if f.name == "foxglove/Log.proto"]
    assert f.package == "foxglove" and list(f.dependency) == ["google/protobuf/timestamp.proto"]
    (msg,) = f.message_type
    assert {d.name for d in fds.file} >= {"google/protobuf/timestamp.proto"}
    return msg


def _fields(msg: descriptor_pb2.DescriptorProto) -> list[tuple]:
    return [(f.name, f.number, f.type, f.type_name, f.label) for f in msg.field]


def test_the_descriptor_is_the_vendored_proto(tmp_path) -> None:
    out = tmp_path / "log.fds"
    r = subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", f"-I{ROOT / 'schemas/proto'}",
         f"-I{_grpc_include()}", "--include_imports", f"--descriptor_set_out={out}",
         "foxglove/Log.proto"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    ours, protoc = _log_message(fox.descriptor_set()), _log_message(out.read_bytes())
    assert _fields(ours) == _fields(protoc)
    assert [(v.name, v.number) for v in ours.enum_type[0].value] == [
        (v.name, v.number) for v in protoc.enum_type[0].value
    ]


def _grpc_include() -> str:
    import grpc_tools

    return str(Path(grpc_tools.__file__).parent / "_proto")


def test_the_descriptor_and_the_bytes_are_the_foxglove_sdks() -> None:
    fm = pytest.importorskip("foxglove.messages")
    sdk = fm.Log.get_schema()
    assert sdk.name == fox.LOG_SCHEMA and sdk.encoding == "protobuf"
    assert _fields(_log_message(sdk.data)) == _fields(_log_message(fox.descriptor_set()))
    ours = fox.Log(
        stamp_ns=1_700_000_000_123_456_789,
        level=fox.LogLevel.WARNING,
        message="t=3 deadline_miss: reply late",
        name="controller/loop-a",
        file="controller_node/node.py",
        line=42,
    )
    theirs = fm.Log(
        timestamp=fm.Timestamp(sec=1_700_000_000, nsec=123_456_789),
        level=fm.LogLevel.Warning,
        message=ours.message,
        name=ours.name,
        file=ours.file,
        line=42,
    )
    assert m.encode(ours) == theirs.encode()
    assert m.decode(fox.LOG_SCHEMA, theirs.encode()) == ours


def test_foreign_bytes_are_a_protocol_error_not_a_log() -> None:
    from schemas.errors import ProtocolError

    tick = m.encode(m.Tick(t=3, stamp_ns=5, granted=(0,), slot=1))
    with pytest.raises(ProtocolError):
        m.decode(fox.LOG_SCHEMA, tick + b"\xff")


@pytest.mark.integration
def test_a_run_records_its_log_lines_and_channel_events_as_foxglove_logs(tmp_path) -> None:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = tmp_path / "rr.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "ncs.cli", "run", str(ROOT / "scenarios" / "round-robin.toml"),
         "--ticks", "30", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, cwd=ROOT, timeout=180,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    logs: dict[str, list] = {}
    events = 0
    with out.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _msg, decoded in reader.iter_decoded_messages():
            if channel.topic.startswith("/log/"):
                assert schema.name == "foxglove.Log"
                logs.setdefault(channel.topic, []).append(decoded)
            elif channel.topic == "/channel/event":
                events += 1
    nodes = ["scheduler", "recorder"] + [
        f"{role}/loop-{x}" for role in ("plant", "controller") for x in "abc"
    ]
    for node in nodes:  # each node's READY and its final status, at least
        lines = logs.get(f"/log/{node}", [])
        assert lines and all(line.name == node for line in lines), (node, lines)
        assert any("DONE" in line.message for line in lines), (node, [x.message for x in lines])
    channel = logs["/log/channel"]
    assert events > 0 and len(channel) == events
    assert all(line.name.startswith("channel/loop-") for line in channel)
    assert all(line.message.startswith("t=") for line in channel)
    # and the Rerun view shows each node's lines as a text log (the channel's copy not again:
    # its events are in the view already)
    from rerun.chunk import RrdReader

    rrd = tmp_path / "rr.rrd"
    v = subprocess.run(
        [sys.executable, "-m", "ncs.cli", "view", str(out), "--save", str(rrd)],
        capture_output=True, text=True, cwd=ROOT, timeout=180,
    )  # fmt: skip
    assert v.returncode == 0, v.stderr
    rows: dict[str, int] = {}
    for chunk in RrdReader(str(rrd)).stream():
        if not chunk.is_static:
            path = chunk.entity_path.lstrip("/")
            rows[path] = rows.get(path, 0) + chunk.num_rows
    for node in nodes:
        assert rows.get(f"log/{node}") == len(logs[f"/log/{node}"]), (node, rows)
    assert "log/channel" not in rows
