"""A node of a run: the parts every process shares, put together for the node's main loop.

* :mod:`bus.inbox`: what Zenoh's threads hand to the main thread, raw, in arrival order;
* :mod:`bus.records`: the record log, sent to the recorder between two messages;
* :mod:`bus.membership`: liveliness, the ready barrier, the nodes this one needs;
* :mod:`bus.lifecycle`: signals and the launcher's exit;
* this module: the session, counted publishing and batching, decoding on the main thread,
  the node's status and its end.

A node's work happens on its main thread: a sample is decoded and checked where
:meth:`Node.next` returns it, so a node's logic runs in one thread, in arrival order, and an
exception in it ends the node with a clear message instead of dying in a Zenoh thread.

**Recording.** Every message a node sends on the bus (:meth:`Node.publish`) and every
message it only logs (:meth:`Node.log`) goes into its record log. Every message is counted
per key; the final ``NodeStatus`` carries the counts, and :meth:`Node.finish` keeps the
session open until the recorder has acknowledged them (``RecordAck``), or until
:data:`ACK_TIMEOUT_S` passes, and then the node fails saying so.

**Bad input.** A sample that does not decode, or decodes to a message this run cannot have
(:mod:`schemas.validate`), is a protocol error: counted, logged (the first ten, then every
thousandth), kept raw (its first :data:`INVALID_KEEP_BYTES`) in the record log on
``<key>/_invalid``, and never acted upon.

**Stopping.** A stop request makes :meth:`Node.next` raise :class:`Stop` at once, whatever
the node waits for; after :meth:`Node.need`, it raises :class:`Lost` when the liveliness
token of a node it needs vanishes (killed, crashed, network gone).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from bus.batches import EntryFilter, batch_kind_of_expr
from bus.inbox import Alive, Inbox, Sample
from bus.lifecycle import Lifecycle, Stop
from bus.membership import LOST_GRACE_S, Lost, Membership, run_nodes
from bus.net import NetConfig, open_session
from bus.records import LocalRecords, RecordLog, Records
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ProtocolError
from schemas.foxglove import Log as FoxgloveLog
from schemas.foxglove import LogLevel
from schemas.messages import (
    Batch,
    ChannelEvent,
    ChannelEventKind,
    NodeState,
    NodeStatus,
    RecordAck,
    decode,
    decode_container,
    encode,
    proto_class,
)
from schemas.validate import RunContext, decode_for, loop_hosts

log = logging.getLogger(__name__)

IDLE_TIMEOUT_S = 120.0  # a plant or controller that hears nothing this long stops
POLL_S = 0.05  # waits that are not next() look at the stop flag at least this often
ACK_TIMEOUT_S = 10.0  # at the end: wait this long at most for the recorder's RecordAck
INVALID_KEEP_BYTES = 4096  # of a rejected message, the bytes kept for the recording
READY_PREFIX = keys.READY_PREFIX
_BatchPb = proto_class(Batch)  # built as protobuf at once: no dataclass per entry

__all__ = [
    "ACK_TIMEOUT_S",
    "IDLE_TIMEOUT_S",
    "LOST_GRACE_S",
    "POLL_S",
    "READY_PREFIX",
    "Lost",
    "Node",
    "Stop",
    "run_nodes",
]


class RecordedLog(logging.Handler):
    """The node's log lines (INFO and up) into its recording, as ``foxglove.Log`` messages on
    ``ncs/<run>/log/<node>``: Foxglove's Log panel shows them beside the run's data."""

    def __init__(self, node: Node, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.node = node
        self.key = keys.log(node.run_id, node.node)
        self._busy = threading.local()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "on", False):  # a log line while recording one: not again
            return
        self._busy.on = True
        try:
            self.node.log(
                self.key,
                FoxgloveLog(
                    stamp_ns=int(record.created * 1e9),
                    level=LogLevel.of(record.levelno),
                    message=record.getMessage(),
                    name=self.node.node,
                    file=record.pathname,
                    line=record.lineno,
                ),
            )
        except Exception:  # noqa: BLE001 - a log line must never break the node
            pass
        finally:
            self._busy.on = False


# batch kind -> the role that receives its messages, each process a loop or a group of them
_BATCH_TO = {"advance": "plant", "measurement": "controller"}
_UNKNOWN = object()  # not in the destination cache yet


@dataclass(frozen=True, slots=True)
class _Route:
    """How the samples of one subscription are decoded: one message of ``schema``, or a
    Batch whose entries ``entries`` selects (``schema`` None)."""

    schema: type | None
    entries: EntryFilter | None = None


class Node:
    """One node process's runtime: ``with Node(...) as node:`` opens and closes it."""

    def __init__(
        self,
        *,
        role: str,
        name: str,
        run_id: str,
        net: NetConfig,
        config_file: str | None = None,
        exit_with_parent: bool = False,
        ready_timeout_s: float = 60.0,
    ) -> None:
        self.role, self.name, self.run_id = role, name, run_id
        self.node = f"{role}/{name}" if name else role
        self.net, self.config_file = net, config_file
        self.ready_timeout_s = ready_timeout_s  # the longest join waits for the others
        self.inbox = Inbox()
        parent = int(os.environ.get("NCS_PARENT_PID") or os.getppid()) if exit_with_parent else None
        self.life = Lifecycle(self.inbox, self.node, parent)
        self.session: Any = None
        self.members: Membership | None = None
        self.records: Records | None = None
        self.context: RunContext | None = None  # set by the node's serve: validates input
        self.published: Counter[str] = Counter()
        self.protocol_errors = 0
        self.arrived_ns = 0  # arrival (monotonic ns) of the item next() returned last
        self._ready: deque[tuple[str, Any, int]] = deque()  # decoded, for next()
        self._count_lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._batch: list[tuple[str, str, bytes]] | None = None  # (batch kind, key, bytes)
        self._batch_since = 0  # when the oldest message held in _batch was published
        self._batch_kind: dict[str, str | None] = {}  # key -> its batch kind (cache)
        self._hosts: dict[str, dict[str, str]] = {}  # role -> loop -> the node hosting it
        self._hosts_from = 0  # how many tokens _hosts was learnt from
        # key -> the node it goes to ("" if not known; None: a node hosting only its loop)
        self._dest: dict[str, str | None] = {}
        self._batch_filters: dict[str, EntryFilter] = {}
        self._ack: RecordAck | None = None
        self._log_handler: RecordedLog | None = None
        self.finished = False  # finish() published the final status
        self._modules: set[str] | None = None  # real time: the modules loaded when it joined

    # -- life cycle

    def __enter__(self) -> Node:
        self.session = open_session(self.net, config_file=self.config_file)
        self.members = Membership(self.session, self.run_id, self.node, self.inbox)
        self.life.install()
        if self.role == "recorder":  # it writes its own messages itself
            self.records = LocalRecords()
        else:
            self.records = RecordLog(self.run_id, self.node, self.put)
            self.subscribe(keys.ack(self.run_id, self.node), RecordAck)
        self._log_handler = RecordedLog(self)
        logging.getLogger().addHandler(self._log_handler)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler = None
        for sub in reversed(self._subs):
            with contextlib.suppress(Exception):  # best effort at teardown
                sub.undeclare()
        self._subs.clear()
        if self.members is not None:
            self.members.close()
        self._pubs.clear()
        self.life.uninstall()
        if self.session is not None:
            self.session.close()
            self.session = None
        self.inbox.close()

    @property
    def stopping(self) -> bool:
        return self.life.stopping

    def stop_exception(self) -> Stop:
        return self.life.stop_exception()

    def check_stop(self) -> None:
        """Raise Stop if the node was asked to stop."""
        if self.life.stopping:
            raise self.life.stop_exception()

    def sleep_until(self, t_ns: int) -> None:
        """Sleep until ``time.monotonic_ns()`` reaches ``t_ns``; Stop if asked to stop.
        Messages that arrive meanwhile are decoded and wait for :meth:`next`."""
        while (left := t_ns - time.monotonic_ns()) > 0:
            self.check_stop()
            self._take(min(left / 1e9, POLL_S))
        self.check_stop()

    # -- publishing and logging

    def put(self, key: str, data: bytes) -> None:
        """Send ``data`` on ``key`` as it is: neither recorded nor counted."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._publisher(key)
        pub.put(data)

    def _publisher(self, key: str) -> Any:
        # BLOCK, not the default DROP: a full queue must slow us down, never lose a message
        pub = self._pubs[key] = self.session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK
        )
        return pub

    def will_publish(self, keys_: Iterable[str]) -> None:
        """Declare now the publishers of ``keys_`` and of this node's batch key of each of
        their kinds, not at their first message: in real time that comes out of a tick."""
        for key in keys_:
            if key not in self._pubs:
                self._publisher(key)
            kind = keys.batch_kind_of(key)
            batch_key = keys.batch(self.run_id, kind, self.node) if kind else None
            if batch_key is not None and batch_key not in self._pubs:
                self._publisher(batch_key)

    def publish(self, key: str, msg: Any) -> None:
        """Send ``msg`` on ``key`` (in a batch inside :meth:`batching`), record it, count it."""
        data = encode(msg)
        self._record(key, data, getattr(msg, "stamp_ns", 0))
        if self._batch is not None:
            kind = self._batch_kind.get(key, "?")
            if kind == "?":
                kind = self._batch_kind[key] = keys.batch_kind_of(key)
            if kind is not None:
                if not self._batch:
                    self._batch_since = time.monotonic_ns()
                self._batch.append((kind, key, data))
                return
        self.put(key, data)

    def log(self, key: str, msg: Any) -> None:
        """Record ``msg`` on ``key`` without sending it to anyone (states, events, ticks)."""
        self._record(key, encode(msg), getattr(msg, "stamp_ns", 0))

    def log_all(self, items: Iterable[tuple[str, Any]]) -> None:
        for key, msg in items:
            self.log(key, msg)

    def _record(self, key: str, data: bytes, stamp_ns: int) -> None:
        with self._count_lock:
            self.published[key] += 1
        if self.records is not None:
            self.records.add(key, data, stamp_ns)

    @contextlib.contextmanager
    def batching(self):
        """Within this block, messages that can travel in a Batch (advances, measurements,
        replies) are held, then sent as one put per kind and receiving process: a lone
        message on its own key, several in a ``Batch`` on ``ncs/<run>/batch/<kind>/<node>``.
        Counts and records stay per message key."""
        if self._batch is not None:  # nested: the outer block sends
            yield
            return
        self._batch = []
        self._batch_since = 0
        try:
            yield
        finally:
            self.send_held()
            self._batch = None

    def send_held(self, *, older_than_ns: int = 0) -> None:
        """Inside :meth:`batching`: send what is held now, if the oldest of it has waited
        ``older_than_ns`` (a node whose work per message is long sends as it goes, so that
        the loops it answers first need not wait for the others)."""
        held = self._batch
        if not held or time.monotonic_ns() - self._batch_since < older_than_ns:
            return
        self._batch = []
        self._learn_hosts()
        by_dest: dict[tuple[str, str | None], list[tuple[str, bytes]]] = {}
        for kind, key, data in held:
            dest = self._dest.get(key, _UNKNOWN)
            if dest is _UNKNOWN:
                dest = self._dest[key] = self._destination(kind, key)
            by_dest.setdefault((kind, dest), []).append((key, data))
        for (kind, dest), items in by_dest.items():
            if len(items) == 1 or dest is None:
                for item in items:
                    self.put(*item)
            else:
                batch = _BatchPb(entries=[{"key": k, "payload": d} for k, d in items])
                self.put(keys.batch(self.run_id, kind, self.node), batch.SerializeToString())

    def _destination(self, kind: str, key: str) -> str | None:
        """The node a message of batch ``kind`` on ``key`` goes to: a Batch holds the entries
        for one process only, so that no process wakes for a batch with nothing for it ("" if
        not known: one batch, as for replies, which all go to the scheduler). None for a
        process that hosts only this loop: every process of the kind would wake for a Batch,
        so its messages go on their own keys, even two of them (a loop's advance to the lead
        bound and the next, sent together)."""
        role = _BATCH_TO.get(kind)
        if role is None:
            return ""
        try:
            loop = keys.parse(key)[2]
        except ProtocolError:
            return ""
        dest = self._hosts.get(role, {}).get(loop or "", "")
        return None if dest and dest == f"{role}/{loop}" else dest

    def _learn_hosts(self) -> None:
        """Which process hosts which loop, from the tokens seen so far (:meth:`watch`; again
        when more came: a process's name token may arrive after the tokens of its loops)."""
        alive = self.members.alive
        if self.context is None or len(alive) == self._hosts_from:
            return
        self._hosts_from = len(alive)
        self._hosts = {r: loop_hosts(self.context, alive, r) for r in set(_BATCH_TO.values())}
        self._dest.clear()

    def status(self, state: NodeState, detail: str = "", *, tick: int = 0) -> None:
        """Publish this node's NodeStatus (also recorded) with its counts so far; READY and
        the final states are log lines too (and so in the recording, counted). What the node
        recorded before goes to the recorder first: a status never claims progress that a
        node killed right after it would lose."""
        if state != NodeState.RUNNING:
            level = logging.ERROR if state == NodeState.FAILED else logging.INFO
            log.log(level, "%s %s%s", self.node, state.name, f": {detail}" if detail else "")
        with self._count_lock:
            published = dict(self.published)
        if isinstance(self.records, RecordLog):
            self.records.flush()
        msg = NodeStatus(
            node=self.node,
            role=self.role,
            state=state,
            stamp_ns=time.time_ns(),
            published=published,
            protocol_errors=self.protocol_errors,
            detail=detail,
            pid=os.getpid(),
            tick=tick,
            cpu_ns=time.process_time_ns(),
        )
        self.publish(keys.node_status(self.run_id, self.node), msg)

    def finish(self, state: NodeState, detail: str = "") -> bool:
        """The end of a node: its final status, every record sent, and the recorder's
        acknowledgement awaited (up to ACK_TIMEOUT_S, less once the recorder is gone or a
        signal came); True when the recorder confirmed that it holds everything."""
        if self.records.error:  # said before the final status, which counts the line
            log.error("%s", self.records.error)
        if self._modules is not None and (late := sorted(set(sys.modules) - self._modules)):
            log.warning(
                "%s imported during the run, inside a tick (the first use of a module that "
                "is imported on first need; import it at start-up): %s",
                self.node,
                ", ".join(late),
            )
        self.status(state, detail)
        self.finished = True
        if isinstance(self.records, LocalRecords):
            return True
        try:
            self.records.flush()
        except Exception as exc:  # noqa: BLE001 - reported as unconfirmed below
            log.error("%s: the last records could not be sent: %s", self.node, exc)
            return False
        deadline = time.monotonic() + ACK_TIMEOUT_S
        while self._ack is None and time.monotonic() < deadline:
            if self.members is not None and not self.members.recorder_alive:
                while self._ack is None and len(self.inbox):  # its ack may be queued still
                    self._take(0.0)
                break
            if self.stopping:  # interrupted: a short grace for the ack, then go
                deadline = min(deadline, time.monotonic() + 0.5)
            self._take(min(POLL_S, max(0.0, deadline - time.monotonic())))
        ack = self._ack
        if ack is None:
            gone = self.members is not None and not self.members.recorder_alive
            why = "is gone" if gone else f"did not answer in {ACK_TIMEOUT_S:g} s"
            log.error("%s: the recorder %s: its recording may lack our messages", self.node, why)
            return False
        if not ack.complete:
            log.error("%s: the recorder misses messages of ours: %s", self.node, ack.detail)
        return ack.complete

    # -- joining

    def token(self, node: str | None = None) -> None:
        """Declare this node (or one of its loops) alive: ``ncs/<run>/alive/<node>``."""
        self.members.token(node)

    def join(
        self, scenario: sc.Scenario, names: list[str] | None = None, timeout_s: float | None = None
    ) -> None:
        """Declare ``names`` (default: this node) alive, wait until every node of the run is
        alive here, then declare them ready (:mod:`bus.membership`). Subscribe before."""
        timeout_s = self.ready_timeout_s if timeout_s is None else timeout_s
        names = names or [self.node]
        if self.node not in names:  # a process hosting several loops: its own name too
            self.members.token(self.node)
        if scenario.run.realtime:
            # Collect now, before this node says it is ready, then keep what the start-up made
            # out of every later collection: else the first collection of the middle
            # generation during the run walks it all, inside a tick (the same tick every run)
            gc.collect()
            gc.freeze()
        self.members.join(scenario, names, timeout_s, self.check_stop, self._take)
        if scenario.run.realtime:  # what is imported from now on is imported inside a tick
            self._modules = set(sys.modules)

    def watch(self, needed: Iterable[str] = ()) -> None:
        """Follow the run's liveliness tokens: :meth:`next` keeps :attr:`alive` and raises
        :class:`Lost` when one of ``needed`` vanishes (see :meth:`need`)."""
        self.members.watch(needed)

    def need(self, needed: Iterable[str]) -> None:
        self.members.need(needed)

    @property
    def alive(self) -> set[str]:
        return self.members.alive

    # -- receiving

    def subscribe(self, key: str, schema: type | None = None) -> None:
        """Queue every sample on ``key`` for :meth:`next`, which decodes and checks it as a
        ``schema`` (default: the key's); a bad one is a protocol error.

        Messages of a kind that travels in batches (see ``batching``) are also taken out of
        the batches of that kind whose entries' keys match ``key``."""
        kind = batch_kind_of_expr(key)
        if kind is not None:
            first = kind not in self._batch_filters
            entries = self._batch_filters.setdefault(kind, EntryFilter(kind))
            entries.add(key, schema)
            if first:
                self._listen(keys.every_batch(self.run_id, kind), _Route(None, entries))
        self._listen(key, _Route(schema))

    def subscribe_raw(self, key: str) -> None:
        """Queue every sample on ``key`` for :meth:`next` as it is: ``(key, bytes)``."""
        self._listen(key, None)

    def _listen(self, key: str, route: _Route | None) -> None:
        self._subs.append(self.session.declare_subscriber(key, self.inbox.on_sample(route)))

    def next(self, timeout: float | None, *, interruptible: bool = True) -> tuple[str, Any] | None:
        """The next message ``(key, msg)``, None on timeout; raises Stop when asked to stop,
        ahead of any backlog (unless not ``interruptible``: the recorder drains what has
        arrived), and Lost when a needed node vanished (see :meth:`need`). ``arrived_ns`` is
        then the message's arrival (monotonic). Before it waits, the records that are due
        go to the recorder.

        Protocol errors are logged, counted, kept raw and recorded as channel events here,
        once, and never reach the caller.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        ready, inbox = self._ready, self.inbox
        while True:
            if interruptible and self.life.stopping:
                raise self.life.stop_exception()
            self.members.lost_in()  # raises Lost once a needed node is gone
            if ready:
                key, msg, self.arrived_ns = ready.popleft()
                return key, msg
            item = inbox.get(0.0) if len(inbox) else None
            if item is None:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                item = inbox.get(self._wait_bound(deadline))
                if item is None:
                    self.life.poll()
                    continue
            self._handle(item)

    def _wait_bound(self, deadline: float | None) -> float:
        """How long the inbox may sleep: until the deadline, a lost node, a record flush or
        the next look at the stop flag, whichever comes first; due records go out first."""
        records = self.records
        records.flush_due()
        bounds = [POLL_S]
        if deadline is not None:
            bounds.append(max(0.0, deadline - time.monotonic()))
        if (lost := self.members.lost_in()) is not None:
            bounds.append(lost)
        if (due := records.due_in()) is not None:
            bounds.append(due)
        return min(bounds)

    def _handle(self, item: Any) -> None:
        """Decode and check an inbox item into the messages ready for :meth:`next`."""
        if isinstance(item, Alive):
            self.members.on_alive(item)
            return
        route = item.route
        if route is None:  # a raw subscription
            self._ready.append((item.key, item.data, item.arrived_ns))
            return
        try:
            if route.entries is not None:
                self._unbatch(item, route.entries)
                return
            msg = self._decode(item.key, item.data, route.schema)
        except ProtocolError as exc:
            self.protocol_error(item.key, str(exc), item.data)
            return
        if isinstance(msg, RecordAck):
            if msg.node == self.node:
                self._ack = msg
            return
        self._ready.append((item.key, msg, item.arrived_ns))

    def _unbatch(self, item: Sample, entries: EntryFilter) -> None:
        for e in decode_container(Batch, item.data).entries:
            cls = entries.schema_of(e.key)
            if cls is None:  # an entry for another subscriber
                continue
            try:
                msg = self._decode(e.key, e.payload, cls)
            except ProtocolError as exc:
                self.protocol_error(item.key, str(exc), e.payload)
                continue
            self._ready.append((e.key, msg, item.arrived_ns))

    def _decode(self, key: str, data: bytes, schema: type | None) -> Any:
        if self.context is not None:
            return decode_for(self.context, key, data, schema)
        return decode(schema or keys.schema_for(key), data)

    def _take(self, timeout: float) -> None:
        """Wait at most ``timeout`` for one inbox item and handle it (the messages it holds
        wait for :meth:`next`): the wait of a node that is not asking for a message."""
        item = self.inbox.get(timeout)
        if item is not None:
            self._handle(item)

    def protocol_error(self, key: str, detail: str, data: bytes = b"") -> None:
        """Count a rejected message and keep its bytes; log and record an event for the first
        ten and then for every thousandth, so that a flood of garbage cannot flood the log."""
        self.protocol_errors += 1
        data = data[:INVALID_KEEP_BYTES]
        invalid = keys.invalid(key)
        with self._count_lock:
            self.published[invalid] += 1
        if self.records is not None:
            self.records.add(invalid, data, 0)
        n = self.protocol_errors
        if n > 10 and n % 1000:
            return
        log.error("%s: protocol error #%d on %s: %s", self.node, n, key, detail)
        ev = ChannelEvent(
            t=-1,
            stamp_ns=time.time_ns(),
            loop=-1,
            kind=ChannelEventKind.PROTOCOL_ERROR,
            detail=f"{self.node} rejected message #{n} on {key}: {detail}"[:500],
        )
        self.log(keys.channel_event(self.run_id), ev)
