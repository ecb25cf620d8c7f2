"""What the recorder does with a run's records, without the bus: write each one on its
key's topic, count them per node and key, and check the counts (the proof, below).

**The proof.** A node numbers its batches; a gap is a lost batch. Its final ``NodeStatus``
counts, per key, everything it sent and logged; when it arrives (in the node's last batch),
the recorder compares the node's counts with what it holds of that node and answers with a
``RecordAck`` (complete, or what is missing, by how much), which the node waits for before
it closes its session. The run is over when the ``RunStop`` and the final status of every
node that took part have arrived (a node whose liveliness token vanished is not waited for),
or when no record has come for :data:`STALL_S`; the count check, the nodes short of messages
and those without a final status go into the file's ``recorder`` metadata record, and a
recording that is not complete fails the recorder (exit 1). The file is finalised (summary,
index) on every way out, SIGINT and SIGTERM included, after what had arrived is written.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections import Counter, defaultdict

from recorder.taps import Tap
from recording.simtime import LogClock
from schemas import keys, validate
from schemas import messages as m
from schemas import scenario as sc
from schemas.errors import ProtocolError
from schemas.foxglove import LOG_SCHEMA, Log, LogLevel
from schemas.messages import ChannelEvent, ChannelEventKind, NodeState, NodeStatus, RunStop
from schemas.validate import run_nodes

log = logging.getLogger(__name__)

_FINAL = (NodeState.DONE, NodeState.FAILED)
RAW_KEEP_BYTES = 4096  # of each rejected message, at most this much is kept raw
RAW_BUDGET_BYTES = 8 << 20  # and of all of them together (then they are only counted)


_LogPb = m.proto_class(Log)


class Recorder:
    """Writes record batches into the MCAP file and keeps the counts per node and key."""

    def __init__(self, writer, ctx: validate.RunContext, loops: tuple[str, ...], clock: LogClock):
        self.writer, self.ctx, self.loops, self.clock = writer, ctx, loops, clock
        run_id = self.run_id = ctx.run_id
        self.raw_bytes = 0  # rejected bytes written raw (RAW_BUDGET_BYTES)
        self._raw_seen: set[tuple[str, bytes]] = set()
        self.channel_log = keys.topic(keys.log(run_id, keys.CHANNEL_LOG))
        self.counts: Counter[str] = Counter()  # per topic, all nodes
        self.by_node: dict[str, Counter[str]] = defaultdict(Counter)
        self.next_seq: dict[str, int] = {}
        self.gaps: dict[str, list[str]] = defaultdict(list)  # node -> lost batch numbers
        self.invalid = 0
        self.warnings = 0  # the nodes' log lines of WARNING and above
        self.finals: dict[str, NodeStatus] = {}
        self.first: dict[str, NodeStatus] = {}  # node -> its first status (READY: its loops)
        self.stop: RunStop | None = None
        self.taps: list[Tap] = []  # live views fed with every record (recorder.taps)
        self.last_record = time.monotonic()
        self._schema: dict[str, tuple[str, str]] = {}  # key -> (schema name, "" = raw; topic)
        self._may: dict[tuple[str, str], str | None] = {}  # (node, key) -> why not, or None

    def _schema_of(self, key: str) -> tuple[str, str]:
        """The schema of the messages on ``key`` ("": kept raw) and the topic they go on."""
        got = self._schema.get(key)
        if got is None:
            name = ""
            if not keys.is_invalid(key):
                try:
                    run_id, kind, _ = keys.parse(key)
                except ProtocolError:
                    run_id, kind = "", ""
                cls = keys.KIND_SCHEMA.get(kind) if run_id == self.run_id else None
                if cls is not None and kind not in ("batch", "record", "ack"):
                    name = cls.schema_name
            raw = key if name or keys.is_invalid(key) else keys.invalid(key)
            got = (name, keys.topic(raw))
            if len(self._schema) < 100_000:  # garbage keys must not grow it without end
                self._schema[key] = got
        return got

    def may_record(self, node: str, loops: set[str], key: str) -> str | None:
        """:func:`schemas.validate.may_record`, once per node and key."""
        why = self._may.get((node, key), False)
        if why is False:
            why = validate.may_record(self.ctx, node, loops, key)
            if len(self._may) < 100_000:
                self._may[(node, key)] = why
        return why

    def write(self, key: str, data: bytes, log_ns: int, publish_ns: int, node: str) -> None:
        """One record of ``node``, on its key's topic, at its log time (``log_ns``: when the
        node recorded it; :mod:`recording.simtime` makes it simulated time in lockstep); a
        key that is not one of the run's is kept raw."""
        schema, topic = self._schema_of(key)
        log_ns = self.clock.of_bytes(node, schema, data, log_ns)
        self.writer.write(topic, schema, data, log_time_ns=log_ns, publish_time_ns=publish_ns)
        for tap in self.taps:
            tap.on_record(topic, schema, data, log_ns)
        self.counts[topic] += 1
        self.by_node[node][key] += 1
        if not schema:
            self.invalid += 1
        elif schema == "ncs.v1.ChannelEvent":
            self._channel_log(data, log_ns)
        elif schema in ("ncs.v1.NodeStatus", "ncs.v1.RunStop"):
            self._control(key, schema, data)
        elif schema == LOG_SCHEMA:
            try:
                level = _LogPb.FromString(data).level
            except Exception:  # noqa: BLE001 - checked where it was received: never here
                level = LogLevel.UNKNOWN
            if level >= LogLevel.WARNING:
                self.warnings += 1

    def _channel_log(self, data: bytes, log_ns: int) -> None:
        """A channel event again as a foxglove.Log line on ``/log/channel`` (Foxglove's Log
        panel): derived by the recorder, so in no node's counts."""
        try:
            ev = m.decode(ChannelEvent, data)
            line = m.encode(channel_log_line(ev, self.loops))
        except ProtocolError as exc:  # the event itself is recorded: only its copy is lost
            log.warning("no log line for a channel event: %s", exc)
            return
        self.writer.write(
            self.channel_log, LOG_SCHEMA, line, log_time_ns=log_ns,
            publish_time_ns=ev.stamp_ns or log_ns,
        )  # fmt: skip
        for tap in self.taps:
            tap.on_record(self.channel_log, LOG_SCHEMA, line, log_ns)
        self.counts[self.channel_log] += 1

    def _control(self, key: str, schema: str, data: bytes) -> None:
        try:
            msg = m.decode(schema, data)
        except ProtocolError as exc:
            log.error("record on %s does not decode: %s", key, exc)
            return
        if isinstance(msg, NodeStatus) and msg.node != "recorder":
            self.first.setdefault(msg.node, msg)
            if msg.state in _FINAL:
                self.finals[msg.node] = msg
        elif isinstance(msg, RunStop):
            self.stop = msg

    def on_batch(self, key: str, data: bytes) -> str | None:
        """One RecordBatch sample; the node whose final status it brought, if any.

        Checked as strictly as any message (:func:`schemas.validate.record_batch`): a batch
        of a node that is not the run's, or on another node's key, is a protocol error, and
        so is each record of a key its node may not record (:func:`may_record`)."""
        try:
            node, batch = validate.record_batch(self.ctx, key, data)
        except ProtocolError as exc:
            self.protocol_error(key, str(exc), data)
            return None
        self.last_record = time.monotonic()
        loops = validate.node_loops(self.ctx, node) or set()
        expected = self.next_seq.get(node, 0)
        if batch.seq != expected:
            self.gaps[node].append(f"{expected}..{batch.seq - 1}" if batch.seq > expected else "?")
        self.next_seq[node] = batch.seq + 1
        had_final = node in self.finals
        for r in batch.records:
            why = self.may_record(node, loops, r.key)
            if why is not None:
                self.protocol_error(r.key, f"from {node}: {why}", r.payload)
                continue
            if keys.is_invalid(r.key) and not self.keep_raw(r.key, r.payload):
                self.by_node[node][r.key] += 1  # the same bytes are in the file already
                continue
            self.write(r.key, r.payload, r.log_time_ns, r.publish_time_ns, node)
        return node if node in self.finals and not had_final else None

    def keep_raw(self, key: str, data: bytes) -> bool:
        """Whether to write these rejected bytes: once for each distinct payload on a key
        (several receivers reject the same message), and only while the raw bytes written
        stay under :data:`RAW_BUDGET_BYTES`."""
        digest = (key, hashlib.blake2b(data, digest_size=16).digest())
        if digest in self._raw_seen or self.raw_bytes + len(data) > RAW_BUDGET_BYTES:
            return False
        self._raw_seen.add(digest)
        self.raw_bytes += len(data)
        return True

    def protocol_error(self, key: str, detail: str, data: bytes) -> None:
        """Bytes that are no data of the run: counted, logged (the first ten, then every
        thousandth), kept raw once within the budget, never written as data."""
        self.invalid += 1
        if self.invalid <= 10 or self.invalid % 1000 == 0:
            log.error("protocol error #%d on %s: %s", self.invalid, key, detail)
        raw = keys.invalid(key)
        data = data[:RAW_KEEP_BYTES]
        if self.keep_raw(raw, data):
            self.writer.write(keys.topic(raw), "", data, log_time_ns=time.time_ns())
            self.counts[keys.topic(raw)] += 1

    def missing(self, node: str) -> list[str]:
        """Where the recording and what ``node``'s final status counts disagree: messages
        it sent that are not in the file, and messages in the file it does not count."""
        final = self.finals.get(node)
        if final is None:
            return []
        got = self.by_node.get(node, Counter())
        sent = Counter(final.published)
        sent[keys.node_status(self.run_id, node)] += 1  # the final status counts all but itself
        out = [
            f"{node}: {key}: published {n}, recorded {got.get(key, 0)}"
            for key, n in sorted(sent.items())
            if got.get(key, 0) < n
        ]
        out += [
            f"{node}: {key}: recorded {n}, published {sent.get(key, 0)}"
            for key, n in sorted(got.items())
            if n > sent.get(key, 0)
        ]
        if self.gaps.get(node):
            out.append(f"{node}: record batches lost: {', '.join(self.gaps[node])}")
        return out


_EVENT_LEVEL = {
    ChannelEventKind.IDLE_SLOT: LogLevel.DEBUG,
    ChannelEventKind.DELAY: LogLevel.INFO,
    ChannelEventKind.PROTOCOL_ERROR: LogLevel.ERROR,
    ChannelEventKind.DIVERGED: LogLevel.ERROR,
}


def channel_log_line(ev: ChannelEvent, loops: tuple[str, ...]) -> Log:
    """A channel event as a log line: ``t=12 deadline_miss: ...``, named after its loop."""
    who = "channel"
    if ev.loop is not None and 0 <= ev.loop < len(loops):
        who = f"channel/{loops[ev.loop]}"
    return Log(
        stamp_ns=ev.stamp_ns,
        level=_EVENT_LEVEL.get(ev.kind, LogLevel.WARNING),
        message=f"t={ev.t} {ev.kind.name.lower()}: {ev.detail}",
        name=who,
    )


def tokens_of(status: NodeStatus) -> set[str]:
    """The liveliness tokens of the process that sent ``status``: one per hosted loop for
    plants and controllers (their READY detail says ``loops=a,b``), else its node name."""
    if status.role in ("plant", "controller"):
        for part in status.detail.split():
            if part.startswith("loops="):
                return {f"{status.role}/{lp}" for lp in part.removeprefix("loops=").split(",")}
    return {status.node}


def without_final(rec: Recorder, scenario: sc.Scenario) -> set[str]:
    """The run's nodes (a plant or controller per loop, the scheduler) of which no process
    sent a final status."""
    have: set[str] = set()
    for who, final in rec.finals.items():
        have |= tokens_of(rec.first.get(who, final)) | {who}
    return run_nodes(scenario) - {"recorder"} - have
