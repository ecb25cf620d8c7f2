"""A node's record log: what it sent and logged, on its way to the recorder.

Every message a node sends on the bus and every message it only logs goes into the log with
the time it was sent; a flusher thread of its own hands the log to the recorder in
``RecordBatch`` messages on ``ncs/<run>/record/<node>``, numbered, every
:data:`FLUSH_PERIOD_S` or every :data:`FLUSH_RECORDS` records. So the recorder receives a few
messages per second per node instead of every message of the run, and a slow recorder blocks
the flusher thread, never the node. A log that grows past :data:`RECORD_BUDGET_BYTES` (a
recorder that stopped taking it) sets :attr:`RecordLog.error`: the node then fails the run
rather than lose what it recorded.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from schemas import keys
from schemas import messages as m

FLUSH_PERIOD_S = 0.02  # records wait at most this long for the recorder
FLUSH_RECORDS = 512  # ... or until this many are waiting
RECORD_BUDGET_BYTES = 256 << 20  # unflushed records a node may hold before it fails the run
_RecordPb = m.proto_class(m.Record)
_RecordBatchPb = m.proto_class(m.RecordBatch)


class RecordLog:
    """The messages a node sent or logged, waiting to go to the recorder; flushed by a
    thread of its own, so that a slow recorder blocks that thread, never the node."""

    def __init__(self, run_id: str, node: str, put: Callable[[str, bytes], None]) -> None:
        self.node = node
        self.put = put
        self.key = keys.record(run_id, node)
        self.lock = threading.Lock()
        self.records: list[Any] = []
        self.bytes = 0
        self.seq = 0
        self.wake = threading.Event()
        self.closed = False
        self.error: str | None = None
        self.sent_batches = 0
        self._send_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="record-flush", daemon=True)
        self._thread.start()

    def add(self, key: str, data: bytes, publish_ns: int) -> None:
        now = time.time_ns()
        rec = _RecordPb(key=key, payload=data, log_time_ns=now, publish_time_ns=publish_ns or now)
        with self.lock:
            self.records.append(rec)
            self.bytes += len(data) + len(key) + 24
            n, size = len(self.records), self.bytes
        if n >= FLUSH_RECORDS:
            self.wake.set()
        if size > RECORD_BUDGET_BYTES and self.error is None:
            self.error = (
                f"{self.node}: {size >> 20} MiB of records wait for the recorder "
                f"(budget {RECORD_BUDGET_BYTES >> 20} MiB): the recorder does not keep up"
            )

    def _take(self) -> list[Any]:
        with self.lock:
            out, self.records, self.bytes = self.records, [], 0
        return out

    def _send(self, records: list[Any]) -> None:
        with self._send_lock:  # batches leave in the order of their numbers
            batch = _RecordBatchPb(node=self.node, seq=self.seq, records=records)
            self.seq += 1
            self.put(self.key, batch.SerializeToString())
            self.sent_batches += 1

    def _run(self) -> None:
        while not self.closed:
            self.wake.wait(FLUSH_PERIOD_S)
            self.wake.clear()
            if self.closed:
                return
            records = self._take()
            if records:
                try:
                    self._send(records)
                except Exception as exc:  # noqa: BLE001 - the session is closing
                    if not self.closed:
                        self.error = f"{self.node}: cannot send records: {exc}"
                    return

    def flush(self) -> None:
        """Send what waits now, from the calling thread (the end of a node)."""
        records = self._take()
        if records:
            self._send(records)

    def close(self) -> None:
        self.closed = True
        self.wake.set()
        self._thread.join(timeout=2.0)
