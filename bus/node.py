"""What every process of a run shares: session, counted publishers, inbox, status, signals.

A node's work happens on its main thread: Zenoh callbacks only decode and
queue (``Node.inbox``), so a node's logic runs in one thread, in arrival
order, and an exception in it ends the node with a clear message instead of
dying silently in a Zenoh thread. Every message a node publishes is counted
per key; the final ``NodeStatus`` carries the counts so that the recorder can
prove nothing was lost.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import threading
import time
from collections import Counter
from typing import Any

import zenoh

from bus.net import NetConfig, open_session
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ProtocolError, RunError
from schemas.messages import (
    Batch,
    BatchEntry,
    ChannelEvent,
    ChannelEventKind,
    NodeState,
    NodeStatus,
    decode,
    encode,
)

log = logging.getLogger(__name__)


LINGER_TIMEOUT_S = 5.0  # a node waits this long at most for the recorder's final status
IDLE_TIMEOUT_S = 120.0  # a plant or controller that hears nothing this long stops
READY_PREFIX = "ready/"  # alive/ready/<node>: the node has seen every other node of the run


def run_nodes(scenario: sc.Scenario) -> set[str]:
    """Every node a run needs: scheduler, recorder, a plant and a controller per loop."""
    loops = {f"{role}/{lp.name}" for lp in scenario.loops for role in ("plant", "controller")}
    return {"scheduler", "recorder"} | loops


class Stop(Exception):
    """Raised in a node's main loop when it was asked to stop (SIGINT/SIGTERM)."""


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
    ) -> None:
        self.role, self.name, self.run_id = role, name, run_id
        self.node = f"{role}/{name}" if name else role
        self.net, self.config_file = net, config_file
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.published: Counter[str] = Counter()
        self.protocol_errors = 0
        self.session = None
        self._pubs: dict[str, Any] = {}
        self._keep: list[Any] = []
        self._stop = threading.Event()
        self.arrived_ns = 0  # arrival (monotonic ns) of the item next() returned last
        self._recorder_seen = threading.Event()
        self._recorder_done = threading.Event()
        self._lock = threading.Lock()
        self._parent = os.getppid() if exit_with_parent else None
        self._batch: list[tuple[str, str, bytes]] | None = None  # (batch kind, key, bytes)
        self._batch_kind: dict[str, str | None] = {}  # key -> its batch kind (cache)
        self._batch_filters: dict[str, list[tuple[Any, type | None]]] = {}

    # -- life cycle

    def _watch_parent(self) -> None:
        """Stop like on SIGINT when the process that started us is gone (a killed launcher
        must not leave its nodes running a million-tick run on their own)."""
        while not self._stop.wait(0.5):
            if os.getppid() != self._parent:
                log.warning("%s: the launcher (pid %d) is gone, stopping", self.node, self._parent)
                self._stop.set()
                self.inbox.put(("__stop__", None))

    def __enter__(self) -> Node:
        self.session = open_session(self.net, config_file=self.config_file)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        if self._parent is not None:
            threading.Thread(target=self._watch_parent, name="parent-watch", daemon=True).start()
        if self.role != "recorder":
            self._keep.append(
                self.session.declare_subscriber(
                    keys.node_status(self.run_id, "recorder"), self._on_recorder_status
                )
            )
        return self

    def _on_recorder_status(self, sample: Any) -> None:
        try:
            st = decode(NodeStatus, sample.payload.to_bytes())
        except ProtocolError:
            return
        if st.state == NodeState.READY:
            self._recorder_seen.set()
        elif st.state in (NodeState.DONE, NodeState.FAILED):
            self._recorder_done.set()

    def _linger(self) -> None:
        """Keep the session open until the recorder has everything (or a timeout).

        Closing a session drops what is still queued for a slow subscriber: seen as a few
        Apply messages missing in the recorder's count check under load. So a node that saw
        a recorder waits for the recorder's final status before it closes.
        """
        if self._recorder_seen.is_set() and not self._recorder_done.wait(LINGER_TIMEOUT_S):
            log.warning(
                "%s: the recorder did not confirm the end of the run within %.0f s",
                self.node,
                LINGER_TIMEOUT_S,
            )

    def __exit__(self, *exc: object) -> None:
        if self.session is not None and self.role != "recorder":
            self._linger()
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

    def _on_signal(self, signum: int, _frame: object) -> None:
        log.info("%s: signal %d, stopping", self.node, signum)
        self._stop.set()
        self.inbox.put(("__stop__", None))

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # -- publishing

    def publish(self, key: str, msg: Any) -> None:
        data = encode(msg)
        if self._batch is not None:
            kind = self._batch_kind.get(key, "?")
            if kind == "?":
                kind = self._batch_kind[key] = keys.batch_kind_of(key)
            if kind is not None:
                self._batch.append((kind, key, data))
                return
        self._put(key, data)
        with self._lock:
            self.published[key] += 1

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
        """Within this block, messages that can travel in a Batch (measurements, replies,
        states, channel events) are held, then sent as one put per kind: a lone message on
        its own key, several in a ``Batch`` on ``ncs/<run>/batch/<kind>/<node>``. Counts stay
        per message key, and the recorder records each entry on its own key."""
        if self._batch is not None:  # nested: the outer block sends
            yield
            return
        self._batch = []
        try:
            yield
        finally:
            held, self._batch = self._batch, None
            by_kind: dict[str, list[tuple[str, bytes]]] = {}
            for kind, key, data in held:
                by_kind.setdefault(kind, []).append((key, data))
            for kind, items in by_kind.items():
                if len(items) == 1:
                    self._put(*items[0])
                else:
                    batch = Batch(entries=tuple(BatchEntry(key=k, payload=d) for k, d in items))
                    self._put(keys.batch(self.run_id, kind, self.node), encode(batch))
                with self._lock:
                    for key, _ in items:
                        self.published[key] += 1

    def status(self, state: NodeState, detail: str = "") -> None:
        msg = NodeStatus(
            node=self.node,
            role=self.role,
            state=state,
            stamp_ns=time.time_ns(),
            published=dict(self.published),
            protocol_errors=self.protocol_errors,
            detail=detail,
            pid=os.getpid(),
        )
        self.session.put(
            keys.node_status(self.run_id, self.node),
            encode(msg),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def token(self, node: str | None = None) -> None:
        """Declare this node (or one of its loops) alive: ``ncs/<run>/alive/<node>``."""
        tok = self.session.liveliness().declare_token(
            keys.liveliness(self.run_id, node or self.node)
        )
        self._keep.append(tok)

    def join(
        self, scenario: sc.Scenario, names: list[str] | None = None, timeout_s: float = 60.0
    ) -> None:
        """Declare ``names`` (default: this node) alive, wait until every node of the run is
        alive here, then declare them ready (``alive/ready/<name>``).

        A node that sees another's token has also seen the subscriptions declared before
        it, so once every node is ready, every message of the run has a route to every
        subscriber: before that barrier, messages sent right after a peer joined were lost.
        The scheduler starts tick 0 only when all are ready. Subscribe before joining.
        """
        names = names or [self.node]
        for n in names:
            self.token(n)
        need = run_nodes(scenario)
        seen: set[str] = set()
        ready = threading.Event()
        prefix = keys.liveliness(self.run_id, "x")[:-1]

        def on_token(sample: Any) -> None:
            who = str(sample.key_expr)[len(prefix) :]
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(who)
            if need <= seen:
                ready.set()

        sub = self.session.liveliness().declare_subscriber(
            keys.every_liveliness(self.run_id), on_token, history=True
        )
        try:
            deadline = time.monotonic() + timeout_s
            while not ready.wait(0.05):
                if self._stop.is_set():
                    raise Stop()
                if time.monotonic() > deadline:
                    missing = ", ".join(sorted(need - seen))
                    raise RunError(
                        f"{self.node}: timed out after {timeout_s:.0f} s waiting for: {missing}"
                    )
        finally:
            sub.undeclare()
        for n in names:
            self.token(READY_PREFIX + n)

    # -- receiving

    def subscribe(self, key: str, schema: type | None = None) -> None:
        """Decode every sample on ``key`` and queue ``(key, msg)``; bad bytes are counted.

        Messages of a kind that travels in batches (see ``batching``) are also taken out of
        the batches of that kind whose entries' keys match ``key``."""
        kind = _batch_kind_of_expr(key)
        if kind is not None:
            first = kind not in self._batch_filters
            self._batch_filters.setdefault(kind, []).append((zenoh.KeyExpr(key), schema))
            if first:
                self._subscribe_batches(kind)

        def on_sample(sample: Any) -> None:
            k = str(sample.key_expr)
            try:
                cls = schema or keys.schema_for(k)
                msg = decode(cls, sample.payload.to_bytes())
            except ProtocolError as exc:
                self.inbox.put(("__protocol_error__", (k, str(exc))))
                return
            self.inbox.put((k, msg, time.monotonic_ns()))

        self._keep.append(self.session.declare_subscriber(key, on_sample))

    def _subscribe_batches(self, kind: str) -> None:
        filters = self._batch_filters[kind]
        want = keys.BATCH_KINDS[kind]
        matches: dict[str, type | None | bool] = {}  # entry key -> schema, False: not ours

        def on_batch(sample: Any) -> None:
            k = str(sample.key_expr)
            arrived = time.monotonic_ns()
            try:
                batch = decode(Batch, sample.payload.to_bytes())
            except ProtocolError as exc:
                self.inbox.put(("__protocol_error__", (k, str(exc))))
                return
            for e in batch.entries:
                cls = matches.get(e.key)
                if cls is None and e.key not in matches:
                    cls = _match(e.key, want, filters)
                    if len(matches) < 10_000:  # garbage keys must not grow it without end
                        matches[e.key] = cls
                if cls is False:
                    continue
                try:
                    if cls is True:
                        raise ProtocolError(f"batch entry key {e.key!r} is not a {kind} key")
                    msg = decode(cls or keys.schema_for(e.key), e.payload)
                except ProtocolError as exc:
                    self.inbox.put(("__protocol_error__", (k, str(exc))))
                    continue
                self.inbox.put((e.key, msg, arrived))

        self._keep.append(
            self.session.declare_subscriber(keys.every_batch(self.run_id, kind), on_batch)
        )

    def watch_liveliness(self, key: str) -> None:
        """Queue ``("__alive__", (key, True|False))`` for tokens appearing and vanishing."""
        import zenoh

        def on_token(sample: Any) -> None:
            self.inbox.put(
                ("__alive__", (str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
            )

        self._keep.append(self.session.liveliness().declare_subscriber(key, on_token, history=True))

    def next(self, timeout: float | None) -> tuple[str, Any] | None:
        """The next inbox item ``(key, msg)``, None on timeout; raises Stop when asked to
        stop, ahead of any backlog. ``arrived_ns`` is then the item's arrival (monotonic).

        Protocol errors are logged, counted and published as channel events here,
        once, and never reach the caller.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._stop.is_set():
                raise Stop()
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self.inbox.get(timeout=left)
            except queue.Empty:
                return None
            if item[0] == "__stop__":
                raise Stop()
            if item[0] == "__protocol_error__":
                self.protocol_error(*item[1])
                continue
            if len(item) == 3:
                self.arrived_ns = item[2]
                return item[:2]
            self.arrived_ns = time.monotonic_ns()
            return item

    def protocol_error(self, key: str, detail: str) -> None:
        """Count a rejected message; log and publish an event for the first ten and then for
        every thousandth, so that a flood of garbage cannot flood the log or the bus."""
        self.protocol_errors += 1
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
        self.publish(keys.channel_event(self.run_id), ev)


def _batch_kind_of_expr(key_expr: str) -> str | None:
    """The batch kind of the messages a subscription key expression (maybe with ``*``)
    receives: by the last chunk, as every batchable kind has its own last chunk."""
    last = key_expr.rsplit("/", 1)[-1]
    return last if last in keys.BATCH_KINDS else None


def _match(entry_key: str, want: str, filters: list[tuple[Any, type | None]]):
    """For a batch entry: its schema if a subscription wants it, False if none does, True if
    its key is not one of the batch's kind (a protocol error)."""
    try:
        kind = keys.parse(entry_key)[1]
    except ProtocolError:
        return True
    if kind != want:
        return True
    ke = zenoh.KeyExpr(entry_key)
    for expr, schema in filters:
        if expr.intersects(ke):
            return schema or keys.KIND_SCHEMA[kind]
    return False
