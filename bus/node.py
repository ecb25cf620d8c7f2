"""What every process of a run shares: session, counted publishing, the record log, the
inbox, readiness, liveliness, signals and the end of a node.

A node's work happens on its main thread: Zenoh callbacks only decode, check and queue
(``Node.inbox``), so a node's logic runs in one thread, in arrival order, and an exception
in it ends the node with a clear message instead of dying silently in a Zenoh thread.

**Recording.** Every message a node sends on the bus (:meth:`Node.publish`) and every
message it only logs (:meth:`Node.log`: plant states, channel events, tick records) goes
into its record log (:mod:`bus.records`), which goes to the recorder a few times a second,
so that the recorder is never on the path of a control message. Every message is counted
per key; the final ``NodeStatus`` carries the counts, and :meth:`Node.finish` keeps the
session open until the recorder has acknowledged them (``RecordAck``), or until
:data:`ACK_TIMEOUT_S` passes, and then the node fails saying so.

**Bad input.** A sample that does not decode, or decodes to a message this run cannot
have (:mod:`schemas.validate`), is a protocol error: counted, logged (the first ten, then
every thousandth), kept raw in the record log on ``<key>/_invalid``, and never acted upon.

**Signals and lost nodes.** SIGINT and SIGTERM make :meth:`Node.next` raise :class:`Stop`
at once, whatever the node waits for; every other wait polls the stop flag at least every
:data:`POLL_S`. After :meth:`Node.watch` a node also raises :class:`Lost` when the
liveliness token of a node it needs vanishes (killed, crashed, network gone).

This module is long because the parts of a node share one state: what it has sent and
counted, what it waits for, and how it ends.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import select
import signal
import threading
import time
from collections import Counter
from collections.abc import Iterable
from typing import Any

import zenoh

from bus.batches import EntryFilter, batch_kind_of_expr
from bus.net import NetConfig, open_session
from bus.records import RecordLog
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ProtocolError, RunError
from schemas.foxglove import Log as FoxgloveLog
from schemas.foxglove import LogLevel
from schemas.messages import (
    Batch,
    BatchEntry,
    ChannelEvent,
    ChannelEventKind,
    NodeState,
    NodeStatus,
    RecordAck,
    decode,
    encode,
)
from schemas.validate import RunContext, decode_for

log = logging.getLogger(__name__)

IDLE_TIMEOUT_S = 120.0  # a plant or controller that hears nothing this long stops
READY_PREFIX = "ready/"  # alive/ready/<node>: the node has seen every other node of the run
POLL_S = 0.05  # the longest a wait goes without looking at the stop flag
ACK_TIMEOUT_S = 10.0  # at the end: wait this long at most for the recorder's RecordAck
# a needed node's token vanished: wait this long for the message that says it left in order
# (a RunStop, which may take another route than the token's end), then it is lost
LOST_GRACE_S = 0.5


def run_nodes(scenario: sc.Scenario) -> set[str]:
    """Every node a run needs: scheduler, recorder, a plant and a controller per loop."""
    loops = {f"{role}/{lp.name}" for lp in scenario.loops for role in ("plant", "controller")}
    return {"scheduler", "recorder"} | loops


class Stop(Exception):
    """Raised in a node's main loop when it was asked to stop (SIGINT/SIGTERM)."""


class Lost(RunError):
    """A node this one needs has vanished (its liveliness token is gone)."""

    def __init__(self, who: str) -> None:
        super().__init__(f"node {who} vanished (its process died or lost the network)")
        self.who = who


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


class Node:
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
        self.ready_timeout_s = ready_timeout_s  # the longest join waits for the others
        self.node = f"{role}/{name}" if name else role
        self.net, self.config_file = net, config_file
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.published: Counter[str] = Counter()
        self.protocol_errors = 0
        self.session = None
        self.context: RunContext | None = None  # set by the node's serve: validates input
        self.recording = role != "recorder"  # the recorder writes its own messages itself
        self._signal: int | None = None  # the signal that asked us to stop
        self._signal_logged = False
        self.records: RecordLog | None = None
        self._log_handler: RecordedLog | None = None
        # where the records of a node that keeps no record log go: (key, bytes, publish ns)
        self.sink: Any = None
        self._pubs: dict[str, Any] = {}
        self._keep: list[Any] = []
        self._stop = threading.Event()
        self.arrived_ns = 0  # arrival (monotonic ns) of the item next() returned last
        self._ack = threading.Event()
        self._ack_msg: RecordAck | None = None
        self._recorder_alive = True
        self._lock = threading.Lock()
        self._parent = (
            int(os.environ.get("NCS_PARENT_PID") or os.getppid()) if exit_with_parent else None
        )
        self._batch: list[tuple[str, str, bytes]] | None = None  # (batch kind, key, bytes)
        self._batch_since = 0  # when the oldest message held in _batch was published
        self._batch_kind: dict[str, str | None] = {}  # key -> its batch kind (cache)
        self._batch_filters: dict[str, EntryFilter] = {}
        self._needed: set[str] = set()
        self._lost: tuple[str, float] | None = None  # (node, when it counts as lost)
        self.alive: set[str] = set()  # liveliness tokens seen (after watch), kept by next()
        self._prefix = keys.liveliness(run_id, "x")[:-1]

    # -- life cycle

    def _watch_parent(self) -> None:
        """Stop like on SIGINT when the process that started us is gone (a killed launcher
        must not leave its nodes running a million-tick run on their own). The launcher is
        ``NCS_PARENT_PID`` (a node forked by its forkserver has the server as its parent),
        else the parent process; a pidfd tells when it exits, whatever reuses its pid."""
        pid = self._parent
        try:
            fd = os.pidfd_open(pid)
        except (AttributeError, OSError):
            fd = None
        try:
            while not self._stop.is_set():
                if fd is not None:
                    gone = bool(select.select([fd], [], [], 0.5)[0])
                else:
                    self._stop.wait(0.5)
                    gone = os.getppid() != pid
                if gone:
                    log.warning("%s: the launcher (pid %d) is gone, stopping", self.node, pid)
                    self._request_stop()
                    return
        finally:
            if fd is not None:
                os.close(fd)

    def __enter__(self) -> Node:
        self.session = open_session(self.net, config_file=self.config_file)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        if self._parent is not None:
            threading.Thread(target=self._watch_parent, name="parent-watch", daemon=True).start()
        if self.recording:
            self.records = RecordLog(self.run_id, self.node, self._put)
            self._keep.append(
                self.session.declare_subscriber(keys.ack(self.run_id, self.node), self._on_ack)
            )
        self._log_handler = RecordedLog(self)  # into the records, or the recorder's sink
        logging.getLogger().addHandler(self._log_handler)
        return self

    def _on_ack(self, sample: Any) -> None:
        try:
            ack = decode(RecordAck, sample.payload.to_bytes())
        except ProtocolError:
            return
        if ack.node == self.node:
            self._ack_msg = ack
            self._ack.set()

    def __exit__(self, *exc: object) -> None:
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            self._log_handler = None
        if self.records is not None:
            self.records.close()
        for obj in reversed(self._keep):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - best effort at teardown
                pass
        self._keep.clear()
        self._pubs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def _request_stop(self) -> None:
        self._stop.set()
        self.inbox.put(("__stop__", None))

    def _on_signal(self, signum: int, _frame: object) -> None:
        # No logging in here: a log line goes into the record log (or the recorder's own
        # writer), whose lock the interrupted code may hold, and the handler runs on the
        # same thread: it waited for itself forever (the recorder hung after SIGINT in 2 of
        # ~85 fault-test runs). The line is logged where the stop is taken (stop_exception).
        if self._stop.is_set():  # a second signal: no more waiting for anyone
            os.write(2, f"{self.node}: second signal {signum}, exiting now\n".encode())
            os._exit(130)
        self._signal = signum
        self._request_stop()

    def stop_exception(self) -> Stop:
        """The Stop to raise, and the log line of the signal that asked for it (once)."""
        if self._signal is not None and not self._signal_logged:
            self._signal_logged = True
            log.info("%s: signal %d, stopping", self.node, self._signal)
        return Stop()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def stopping_event(self) -> threading.Event:
        """Set when the node was asked to stop: for waits that are not :meth:`next`."""
        return self._stop

    # -- publishing and logging

    def publish(self, key: str, msg: Any) -> None:
        """Send ``msg`` on ``key`` (in a batch inside :meth:`batching`), record it, count it."""
        data = encode(msg)
        self._record(key, data, msg)
        if self._batch is not None:
            kind = self._batch_kind.get(key, "?")
            if kind == "?":
                kind = self._batch_kind[key] = keys.batch_kind_of(key)
            if kind is not None:
                if not self._batch:
                    self._batch_since = time.monotonic_ns()
                self._batch.append((kind, key, data))
                return
        self._put(key, data)

    def log(self, key: str, msg: Any) -> None:
        """Record ``msg`` on ``key`` without sending it to anyone (states, events, ticks)."""
        self._record(key, encode(msg), msg)

    def log_all(self, items: Iterable[tuple[str, Any]]) -> None:
        for key, msg in items:
            self.log(key, msg)

    def _record(self, key: str, data: bytes, msg: Any) -> None:
        with self._lock:
            self.published[key] += 1
        stamp = getattr(msg, "stamp_ns", 0)
        if self.records is not None:
            self.records.add(key, data, stamp)
        elif self.sink is not None:
            self.sink(key, data, stamp)

    def _raw(self, key: str, data: bytes) -> None:
        """Keep the bytes of an invalid message for the recording, on ``<key>/_invalid``."""
        invalid = key + "/_invalid"
        with self._lock:
            self.published[invalid] += 1
        if self.records is not None:
            self.records.add(invalid, data, 0)
        elif self.sink is not None:
            self.sink(invalid, data, 0)

    def _put(self, key: str, data: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            # BLOCK, not the default DROP: a full queue must slow us down, never lose a message
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(data)

    @contextlib.contextmanager
    def batching(self):
        """Within this block, messages that can travel in a Batch (advances, measurements,
        replies) are held, then sent as one put per kind: a lone message on its own key,
        several in a ``Batch`` on ``ncs/<run>/batch/<kind>/<node>``. Counts and records stay
        per message key."""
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
        by_kind: dict[str, list[tuple[str, bytes]]] = {}
        for kind, key, data in held:
            by_kind.setdefault(kind, []).append((key, data))
        for kind, items in by_kind.items():
            if len(items) == 1:
                self._put(*items[0])
            else:
                batch = Batch(entries=tuple(BatchEntry(key=k, payload=d) for k, d in items))
                self._put(keys.batch(self.run_id, kind, self.node), encode(batch))

    def status(self, state: NodeState, detail: str = "", *, tick: int = 0) -> None:
        """Publish this node's NodeStatus (also recorded) with its counts so far; READY and
        the final states are log lines too (and so in the recording, counted)."""
        if state != NodeState.RUNNING:
            level = logging.ERROR if state == NodeState.FAILED else logging.INFO
            log.log(level, "%s %s%s", self.node, state.name, f": {detail}" if detail else "")
        with self._lock:
            published = dict(self.published)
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
        self.status(state, detail)
        if self.records is None:
            return True
        if self.records.error:
            log.error("%s", self.records.error)
        try:
            self.records.flush()
        except Exception as exc:  # noqa: BLE001 - reported as unconfirmed below
            log.error("%s: the last records could not be sent: %s", self.node, exc)
            return False
        deadline = time.monotonic() + ACK_TIMEOUT_S
        while not self._ack.wait(POLL_S):
            if time.monotonic() > deadline or not self._recorder_alive:
                break
            if self._stop.is_set():  # interrupted: a short grace for the ack, then go
                deadline = min(deadline, time.monotonic() + 0.5)
        ack = self._ack_msg
        if ack is None:
            why = (
                "is gone" if not self._recorder_alive else f"did not answer in {ACK_TIMEOUT_S:g} s"
            )
            log.error("%s: the recorder %s: its recording may lack our messages", self.node, why)
            return False
        if not ack.complete:
            log.error("%s: the recorder misses messages of ours: %s", self.node, ack.detail)
        return ack.complete

    # -- joining

    def token(self, node: str | None = None) -> None:
        """Declare this node (or one of its loops) alive: ``ncs/<run>/alive/<node>``."""
        tok = self.session.liveliness().declare_token(
            keys.liveliness(self.run_id, node or self.node)
        )
        self._keep.append(tok)

    def join(
        self,
        scenario: sc.Scenario,
        names: list[str] | None = None,
        timeout_s: float | None = None,
    ) -> None:
        """Declare ``names`` (default: this node) alive, wait until every node of the run is
        alive here, then declare them ready (``alive/ready/<name>``).

        A node that sees another's token has also seen the subscriptions declared before
        it, so once every node is ready, every message of the run has a route to every
        subscriber: before that barrier, messages sent right after a peer joined were lost.
        The scheduler starts tick 0 only when all are ready. Subscribe before joining.
        """
        names = names or [self.node]
        timeout_s = self.ready_timeout_s if timeout_s is None else timeout_s
        for n in names:
            self.token(n)
        need = run_nodes(scenario)
        seen: set[str] = set()
        ready = threading.Event()

        def on_token(sample: Any) -> None:
            who = str(sample.key_expr)[len(self._prefix) :]
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(who)
            if need <= seen:
                ready.set()

        sub = self.session.liveliness().declare_subscriber(
            keys.every_liveliness(self.run_id), on_token, history=True
        )
        try:
            deadline = time.monotonic() + timeout_s
            while not ready.wait(POLL_S):
                if self._stop.is_set():
                    raise self.stop_exception()
                if time.monotonic() > deadline:
                    missing = ", ".join(sorted(need - seen))
                    raise RunError(
                        f"{self.node}: timed out after {timeout_s:.0f} s waiting for: {missing}"
                    )
        finally:
            sub.undeclare()
        for n in names:
            self.token(READY_PREFIX + n)

    def need(self, needed: Iterable[str]) -> None:
        """From now on :meth:`next` raises :class:`Lost` when one of ``needed`` vanishes
        (LOST_GRACE_S after its token did, unless ``need`` was called again meanwhile)."""
        self._needed = set(needed)
        if self._lost is not None and self._lost[0] not in self._needed:
            self._lost = None

    def watch(self, needed: Iterable[str] = ()) -> None:
        """Follow the run's liveliness tokens: :meth:`next` keeps :attr:`alive` and raises
        :class:`Lost` when one of ``needed`` vanishes, and the end of a node stops waiting
        for a vanished recorder."""
        self._needed = set(needed)

        def on_token(sample: Any) -> None:
            who = str(sample.key_expr)[len(self._prefix) :]
            up = sample.kind == zenoh.SampleKind.PUT
            if who == "recorder" and not up:
                self._recorder_alive = False
            self.inbox.put(("__alive__", (who, up)))

        self._keep.append(
            self.session.liveliness().declare_subscriber(
                keys.every_liveliness(self.run_id), on_token, history=True
            )
        )

    # -- receiving

    def subscribe(self, key: str, schema: type | None = None) -> None:
        """Decode and check every sample on ``key`` and queue ``(key, msg)``; a bad one is a
        protocol error.

        Messages of a kind that travels in batches (see ``batching``) are also taken out of
        the batches of that kind whose entries' keys match ``key``."""
        kind = batch_kind_of_expr(key)
        if kind is not None:
            first = kind not in self._batch_filters
            self._batch_filters.setdefault(kind, EntryFilter(kind)).add(key, schema)
            if first:
                self._subscribe_batches(kind)

        def on_sample(sample: Any) -> None:
            k = str(sample.key_expr)
            data = sample.payload.to_bytes()
            try:
                msg = self._decode(k, data, schema)
            except ProtocolError as exc:
                self.inbox.put(("__protocol_error__", (k, str(exc), data)))
                return
            self.inbox.put((k, msg, time.monotonic_ns()))

        self._keep.append(self.session.declare_subscriber(key, on_sample))

    def _decode(self, key: str, data: bytes, schema: type | None) -> Any:
        if self.context is not None:
            return decode_for(self.context, key, data, schema)
        return decode(schema or keys.schema_for(key), data)

    def _subscribe_batches(self, kind: str) -> None:
        entries = self._batch_filters[kind]

        def on_batch(sample: Any) -> None:
            k = str(sample.key_expr)
            arrived = time.monotonic_ns()
            data = sample.payload.to_bytes()
            try:
                batch = decode(Batch, data)
            except ProtocolError as exc:
                self.inbox.put(("__protocol_error__", (k, str(exc), data)))
                return
            for e in batch.entries:
                try:
                    cls = entries.schema_of(e.key)
                    if cls is None:  # an entry for another subscriber
                        continue
                    msg = self._decode(e.key, e.payload, cls)
                except ProtocolError as exc:
                    self.inbox.put(("__protocol_error__", (k, str(exc), e.payload)))
                    continue
                self.inbox.put((e.key, msg, arrived))

        self._keep.append(
            self.session.declare_subscriber(keys.every_batch(self.run_id, kind), on_batch)
        )

    def next(self, timeout: float | None, *, interruptible: bool = True) -> tuple[str, Any] | None:
        """The next inbox item ``(key, msg)``, None on timeout; raises Stop when asked to
        stop, ahead of any backlog (unless not ``interruptible``: the recorder drains what
        has arrived), and Lost when a needed node vanished (see :meth:`need`).
        ``arrived_ns`` is then the item's arrival (monotonic).

        Protocol errors are logged, counted, kept raw and published as channel events here,
        once, and never reach the caller.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if interruptible and self._stop.is_set():
                raise self.stop_exception()
            now = time.monotonic()
            left = None if deadline is None else max(0.0, deadline - now)
            if self._lost is not None:
                if now >= self._lost[1]:
                    raise Lost(self._lost[0])
                left = self._lost[1] - now if left is None else min(left, self._lost[1] - now)
            try:
                item = self.inbox.get(timeout=left)
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                continue
            head = item[0]
            if head == "__stop__":
                if interruptible:
                    raise self.stop_exception()
                continue
            if head == "__protocol_error__":
                self.protocol_error(*item[1])
                continue
            if head == "__alive__":
                who, up = item[1]
                if up:
                    self.alive.add(who)
                else:
                    self.alive.discard(who)
                    if who in self._needed and self._lost is None:
                        self._lost = (who, time.monotonic() + LOST_GRACE_S)
                continue
            if len(item) == 3:
                self.arrived_ns = item[2]
                return item[:2]
            self.arrived_ns = time.monotonic_ns()
            return item

    def protocol_error(self, key: str, detail: str, data: bytes = b"") -> None:
        """Count a rejected message and keep its bytes; log and record an event for the first
        ten and then for every thousandth, so that a flood of garbage cannot flood the log."""
        self.protocol_errors += 1
        self._raw(key, data)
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
