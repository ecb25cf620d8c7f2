"""A node's record log: what it sent and logged, on its way to the recorder.

Every message a node sends on the bus and every message it only logs goes into the log with
the time it was sent. The node's main thread hands the log to the recorder in
``RecordBatch`` messages on ``ncs/<run>/record/<node>``, numbered, when it is about to wait
and the oldest record has waited :data:`FLUSH_PERIOD_S` or :data:`FLUSH_RECORDS` are waiting
(:meth:`RecordLog.flush_due`): between two messages of the control path, never during one,
and with no thread of its own to take the GIL while a tick is in flight. So the recorder
receives a few messages per second per node instead of every message of the run. A log that
grows past :data:`RECORD_BUDGET_BYTES` (a recorder that stopped taking it) sets
:attr:`RecordLog.error`: the node then fails the run rather than lose what it recorded.

The recorder keeps no record log: its own messages go straight into its file
(:class:`LocalRecords`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from schemas import keys
from schemas import messages as m

FLUSH_PERIOD_S = 0.02  # records wait at most about this long for the recorder
FLUSH_RECORDS = 512  # ... or until this many are waiting
RECORD_BUDGET_BYTES = 256 << 20  # unflushed records a node may hold before it fails the run
_RecordBatchPb = m.proto_class(m.RecordBatch)


class Records(Protocol):
    """Where a node's records go."""

    error: str | None

    def add(self, key: str, data: bytes, publish_ns: int) -> None: ...

    def due_in(self) -> float | None: ...

    def flush_due(self) -> None: ...

    def flush(self) -> None: ...


class RecordLog:
    """The messages a node sent or logged, waiting to go to the recorder in numbered
    batches; ``add`` from any thread (a log line of another thread), the rest on the main
    thread."""

    def __init__(self, run_id: str, node: str, put: Callable[[str, bytes], None]) -> None:
        self.node = node
        self.put = put
        self.key = keys.record(run_id, node)
        self.lock = threading.Lock()
        self.records: list[Any] = []
        self.bytes = 0
        self.oldest = 0.0  # time.monotonic() of the oldest record waiting
        self.seq = 0
        self.error: str | None = None
        self.sent_batches = 0

    def add(self, key: str, data: bytes, publish_ns: int) -> None:
        now = time.time_ns()
        # a Record's fields, made into one when the batch is: protobuf builds a batch's
        # records from dicts in place, where Record objects made here would be copied
        rec = {
            "key": key,
            "payload": data,
            "log_time_ns": now,
            "publish_time_ns": publish_ns or now,
        }
        with self.lock:
            if not self.records:
                self.oldest = time.monotonic()
            self.records.append(rec)
            self.bytes += len(data) + len(key) + 24
            size = self.bytes
        if size > RECORD_BUDGET_BYTES and self.error is None:
            self.error = (
                f"{self.node}: {size >> 20} MiB of records wait for the recorder "
                f"(budget {RECORD_BUDGET_BYTES >> 20} MiB): the recorder does not keep up"
            )

    def due_in(self) -> float | None:
        """Seconds until the records waiting are due to be sent (0: now), None if none."""
        if not self.records:
            return None
        if len(self.records) >= FLUSH_RECORDS:
            return 0.0
        return max(0.0, self.oldest + FLUSH_PERIOD_S - time.monotonic())

    def flush_due(self) -> None:
        """Send what waits if it is due (the node is about to wait for its next message)."""
        if self.due_in() == 0.0:
            self.flush()

    def take(self) -> list[Any]:
        with self.lock:
            out, self.records, self.bytes = self.records, [], 0
        return out

    def flush(self) -> None:
        """Send what waits now, as one batch."""
        records = self.take()
        if not records:
            return
        batch = _RecordBatchPb(node=self.node, seq=self.seq, records=records)
        self.seq += 1
        try:
            self.put(self.key, batch.SerializeToString())
        except Exception as exc:  # noqa: BLE001 - the session is gone: say so at the end
            self.error = f"{self.node}: cannot send records: {exc}"
            raise
        self.sent_batches += 1


class LocalRecords:
    """The recorder's own records: written at once by ``write(key, data, publish_ns)`` once
    :meth:`attach` gave it (held until then: the node logs before its file is open)."""

    error: str | None = None

    def __init__(self) -> None:
        self.write: Callable[[str, bytes, int], None] | None = None
        self.held: list[tuple[str, bytes, int]] = []
        self.lock = threading.Lock()

    def attach(self, write: Callable[[str, bytes, int], None]) -> None:
        with self.lock:
            self.write = write
            held, self.held = self.held, []
        for rec in held:
            write(*rec)

    def add(self, key: str, data: bytes, publish_ns: int) -> None:
        with self.lock:
            write = self.write
            if write is None:
                self.held.append((key, data, publish_ns))
                return
        write(key, data, publish_ns)

    def due_in(self) -> float | None:
        return None

    def flush_due(self) -> None:
        pass

    def flush(self) -> None:
        pass
