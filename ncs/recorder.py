"""The recorder process: every message under ``ncs/<run-id>/**`` into one MCAP file.

The recorder's main thread does the recording itself: one FIFO subscriber on
``ncs/<run-id>/**`` that it drains (no Zenoh callback thread to wake per message, a
hand-off that costs CPU on every message of the run). The FIFO is bounded: a recorder that
falls behind blocks Zenoh's delivery, so publishers (congestion control
BLOCK) slow down instead of anything being lost. A helper thread wakes the
main thread every 50 ms with a session-local message, so that timeouts and
SIGINT/SIGTERM are seen while it waits.

Valid messages go to a channel per key expression with the protobuf schema
of their type; bytes that do not decode are kept too, raw, on
``<key>/_invalid`` (no schema), and counted as protocol errors. When the run
stops, the recorder waits for every node's final ``NodeStatus`` and checks
its per-topic counts against the counts the nodes say they published: a
single missing message fails the run loudly. The file is finalised (summary,
index) on every way out, SIGINT and SIGTERM included.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import Node, Stop
from ncs.recording.layout import open_writer, run_metadata
from schemas import keys
from schemas import scenario as sc
from schemas.errors import ProtocolError, RunError
from schemas.messages import Batch, NodeState, NodeStatus, RunStop, decode

log = logging.getLogger(__name__)

FINAL_STATUS_TIMEOUT_S = 10.0  # after RunStop: wait this long for the nodes' final counts
INTERRUPTED_GRACE_S = 2.0  # after SIGINT/SIGTERM (the launcher kills after 10 s)
FLUSH_EVERY_S = 1.0
# samples waiting for the main thread, then Zenoh blocks (see above); small, because a waiting
# sample pins the whole Zenoh receive batch it came in (up to 64 KiB): 8 MiB at most
FIFO_CAPACITY = 128
WAKE_PERIOD_S = 0.05
DRAIN_BATCH = 256


class Recorder:
    def __init__(self, writer, run_id: str) -> None:
        self.writer, self.run_id = writer, run_id
        self.counts: Counter[str] = Counter()
        self.invalid = 0
        self.errors = 0
        self.lock = threading.Lock()
        self.on_control = None  # callback for RunStop / NodeStatus
        self.live = None  # ncs.viz.live.LiveLogger when streaming to Rerun

    def on_sample(self, sample, key: str | None = None) -> None:
        """Record one Zenoh sample; no exception escapes (counted, logged, and then the
        count check fails)."""
        try:
            self._on_sample(sample, str(sample.key_expr) if key is None else key)
        except Exception as exc:  # noqa: BLE001 - counted, logged, and fails the count check
            with self.lock:
                self.errors += 1
            log.exception("recorder could not record a sample on %s: %s", sample.key_expr, exc)

    def _on_sample(self, sample, key: str) -> None:
        if self.writer.closed:  # the run is over and the file final: nothing more goes in
            return
        self.record(key, sample.payload.to_bytes(), time.time_ns())

    def record(
        self, key: str, data: bytes, now: int, *, batch_kind: str | None = None, via: str = ""
    ) -> None:
        """One message on its key; a Batch is recorded entry by entry on the entries' keys
        (each must be a key of this run of the batch's kind), never as a topic of its own;
        a bad entry is kept raw on ``<batch key>/_invalid`` (``via``)."""
        try:
            run_id, kind, _ = keys.parse(key)
            if run_id != self.run_id:
                raise ProtocolError(f"{key} is not a key of run {self.run_id}")
            if batch_kind is not None and kind != keys.BATCH_KINDS[batch_kind]:
                raise ProtocolError(f"a {batch_kind} batch holds an entry on {key}")
            cls = keys.KIND_SCHEMA[kind]
            if cls is None:
                raise ProtocolError(f"{key} carries no messages")
            msg = decode(cls, data)
        except ProtocolError as exc:
            self._invalid(via or key, data, now, exc)
            return
        if isinstance(msg, Batch) and batch_kind is None:
            bkind = key.split("/")[3]  # ncs/<run>/batch/<kind>/<node>
            for e in msg.entries:
                self.record(e.key, e.payload, now, batch_kind=bkind, via=key)
            return
        self.writer.write(
            key,
            cls.schema_name,
            data,
            log_time_ns=now,
            publish_time_ns=getattr(msg, "stamp_ns", 0) or now,
        )
        with self.lock:
            self.counts[key] += 1
        if self.live is not None:
            self.live.on_message(key, msg, now)
        if isinstance(msg, NodeStatus | RunStop) and self.on_control is not None:
            self.on_control(key, msg)

    def _invalid(self, key: str, data: bytes, now: int, exc: Exception) -> None:
        with self.lock:
            self.invalid += 1
            n = self.invalid
        if n <= 10 or n % 1000 == 0:  # a flood of garbage must not flood the log
            log.error("protocol error #%d on %s: %s (kept raw on %s/_invalid)", n, key, exc, key)
        self.writer.write(key + "/_invalid", "", data, log_time_ns=now)


class SampleFifo:
    """The recorder's receive path (see the module docstring): ``wait`` records every
    sample that arrives and returns the next control item (RunStop, NodeStatus) the
    recorder queued in ``node.inbox``, or None after ``timeout``; raises Stop when asked."""

    def __init__(self, node: Node, rec: Recorder, run_id: str) -> None:
        import zenoh

        self.node, self.rec = node, rec
        # not an ncs key (keys.parse rejects it), and it never leaves this session
        self.wake_key = f"{keys.everything(run_id)[:-3]}/_local/recorder-wake"
        self.sub = node.session.declare_subscriber(
            keys.everything(run_id), zenoh.handlers.FifoChannel(FIFO_CAPACITY)
        )
        self._done = threading.Event()
        self._waiting = False  # the main thread is blocked in recv(): only then wake it
        self._local = zenoh.Locality.SESSION_LOCAL
        self._waker = threading.Thread(target=self._wake, name="recorder-wake", daemon=True)
        self._waker.start()

    def _wake(self) -> None:
        # (waking only a waiting main thread: wake-ups must not fill the FIFO while nobody
        # drains it, e.g. during the join, or Zenoh would block delivering real messages)
        while not self._done.wait(WAKE_PERIOD_S):
            if not self._waiting:
                continue
            try:
                self.node.session.put(self.wake_key, b"", allowed_destination=self._local)
            except Exception:  # noqa: BLE001 - the session is closing: nothing left to wake
                return

    def close(self) -> None:
        self._done.set()
        self._waker.join(timeout=1.0)

    def _handle(self, sample) -> None:
        key = str(sample.key_expr)
        if key != self.wake_key:
            self.rec.on_sample(sample, key)

    def wait(self, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            more = False
            for _ in range(DRAIN_BATCH):  # first, what is there (in bounded batches, so
                sample = self.sub.try_recv()  # that a busy recorder still flushes on time)
                if sample is None:
                    break
                self._handle(sample)
            else:
                more = True
            item = self.node.next(0.0)  # raises Stop only after a drain
            if item is not None or time.monotonic() >= deadline:
                return item
            if more:
                continue
            self._waiting = True
            sample = self.sub.recv()  # a wake-up comes within WAKE_PERIOD_S
            self._waiting = False
            self._handle(sample)


def check_counts(recorded: Counter, finals: dict[str, NodeStatus]) -> list[str]:
    """Topics where the recorder holds fewer messages than the nodes published."""
    expected: Counter[str] = Counter()
    for st in finals.values():
        expected.update(st.published)
    return [
        f"{topic}: published {n}, recorded {recorded.get(topic, 0)}"
        for topic, n in sorted(expected.items())
        if recorded.get(topic, 0) < n
    ]


def live_logger(scenario: sc.Scenario, run_id: str, target: str):
    """A LiveLogger on a Rerun stream: a spawned viewer ("spawn"), a file (``*.rrd``, what
    the tests use) or a viewer at a URL (``rerun+http://HOST:PORT/proxy``)."""
    import rerun as rr

    from ncs.viz.live import LiveLogger
    from ncs.viz.rerun import APPLICATION_ID, viewer_executable

    stream = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
    if target == "spawn":
        rr.spawn(executable_path=viewer_executable(), recording=stream)
    elif target.endswith(".rrd"):
        stream.set_sinks(rr.FileSink(target))
    else:
        stream.set_sinks(rr.GrpcSink(target))
    return LiveLogger(stream, scenario_toml=scenario.text, loops=[lp.name for lp in scenario.loops])


def serve(
    *,
    scenario: sc.Scenario,
    run_id: str,
    node: Node,
    out: Path,
    mode: str,
    ticks: int,
    rerun: str | None = None,
) -> int:
    writer = open_writer(
        out, run_metadata(scenario, run_id=run_id, kind="bus", mode=mode, ticks=ticks)
    )
    rec = Recorder(writer, run_id)
    if rerun:
        rec.live = live_logger(scenario, run_id, rerun)
    rec.on_control = lambda key, msg: node.inbox.put((key, msg))
    fifo = None
    try:
        fifo = SampleFifo(node, rec, run_id)
        node.join(scenario)
        node.status(NodeState.READY, f"recording to {out}")
        started: set[str] = set()
        finals: dict[str, NodeStatus] = {}
        stop: RunStop | None = None
        interrupted = False
        last_flush = time.monotonic()
        while stop is None:
            try:
                item = fifo.wait(FLUSH_EVERY_S)
            except Stop:
                interrupted = True
                break
            if time.monotonic() - last_flush >= FLUSH_EVERY_S:
                writer.flush()  # a killed recorder loses at most the last second
                last_flush = time.monotonic()
            if item is None:
                continue
            _, msg = item
            if isinstance(msg, RunStop):
                stop = msg
            elif isinstance(msg, NodeStatus):
                started.add(msg.node)
                if msg.state in (NodeState.DONE, NodeState.FAILED):
                    finals[msg.node] = msg
        # the run is over: collect final statuses, then compare counts (short grace period)
        # after a failed or interrupted run a node may be dead and never report: wait less
        completed = stop is not None and stop.reason == "completed"
        grace = FINAL_STATUS_TIMEOUT_S if completed else INTERRUPTED_GRACE_S
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            pending = started - set(finals) - {"recorder"}
            missing = check_counts(rec.counts, finals)
            if not pending and not missing:
                log.info(
                    "counts complete %.3f s after the run stopped",
                    grace - (deadline - time.monotonic()),
                )
                break
            try:
                item = fifo.wait(0.05)
            except Stop:  # asked to stop while waiting: finish the file now
                deadline = min(deadline, time.monotonic() + 0.5)
                time.sleep(0.01)
                continue
            if (
                item
                and isinstance(item[1], NodeStatus)
                and item[1].state in (NodeState.DONE, NodeState.FAILED)
            ):
                finals[item[1].node] = item[1]
                started.add(item[1].node)
        pending = sorted(started - set(finals) - {"recorder"})
        missing = check_counts(rec.counts, finals)
        total = sum(rec.counts.values())
        writer.add_metadata(
            "recorder",
            {
                "messages": str(total),
                "invalid": str(rec.invalid),
                "stop_reason": stop.reason if stop else ("interrupted" if interrupted else "?"),
                "nodes_without_final_status": ",".join(pending),
                "missing": "; ".join(missing)[:4000],
                "count_check": "ok" if not missing else "FAILED",
            },
        )
    finally:
        if fifo is not None:
            fifo.close()
        writer.close()
        if rec.live is not None:
            rec.live.stream.flush()
            rec.live.stream.disconnect()
    # the nodes keep their sessions open until they see this (see Node._linger)
    node.status(
        NodeState.FAILED if missing else NodeState.DONE,
        f"{total} messages recorded; count check {'FAILED' if missing else 'ok'}",
    )
    time.sleep(0.2)  # let the final status leave before the session closes
    print(
        f"recorder: {total} messages on {len(rec.counts)} topics in {out}"
        f"{f', {rec.invalid} invalid payloads kept raw' if rec.invalid else ''}",
        file=sys.stderr,
    )
    if missing:
        raise RunError("recording is missing messages: " + "; ".join(missing[:10]))
    if pending:
        print(
            f"recorder: no final status from {', '.join(pending)} (died?); counts checked "
            "for the others",
            file=sys.stderr,
        )
    if stop is not None and stop.reason == "failed":
        return 1
    return 0 if stop is not None and stop.reason == "completed" else 130


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ncs-recorder", description=__doc__.splitlines()[0])
    add_network_flags(p)
    p.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    p.add_argument("--ticks", type=int)
    p.add_argument("--clock", choices=("lockstep", "realtime"))
    p.add_argument("--rerun", metavar="URL|spawn", help="also stream to a Rerun viewer")
    args = p.parse_args(argv)
    return node_main(
        args,
        role="recorder",
        serve=lambda *, scenario, node, loops: serve(
            scenario=scenario,
            run_id=args.run_id,
            node=node,
            out=args.out,
            mode=args.clock or scenario.run.mode,
            ticks=args.ticks or scenario.run.ticks,
            rerun=args.rerun,
        ),
    )


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
