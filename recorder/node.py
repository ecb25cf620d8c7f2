"""The recorder process: every message of a run into one MCAP file, and the proof of it
(``python -m recorder``; logic in :mod:`recorder.core`).

The nodes send what they published and logged in ``RecordBatch`` messages on
``ncs/<run>/record/<node>`` (:mod:`bus.records`): a few per second per node, whatever the
run's message rate, so the recorder is never on the path of a control message and never holds
one up. Zenoh's callback queues each batch at once (:mod:`bus.inbox`; the bytes waiting are
bounded by :data:`BACKLOG_BUDGET_BYTES`: past it the run fails, saying so, rather than slow
the nodes or lose anything), and the main thread writes the records to a channel per key with
the protobuf schema of their type, and feeds the live views (:mod:`recorder.taps`).

The run is over when the ``RunStop`` and the final status of every node that took part have
arrived (a node whose liveliness token vanished is not waited for), or when no record has
come for :data:`STALL_S`. The file is finalised (summary, index) on every way out, SIGINT and
SIGTERM included, after what had arrived is written.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from bus.main import node_main
from bus.net import add_network_flags
from bus.node import POLL_S, Node, Stop
from recorder.core import Recorder, tokens_of, without_final
from recorder.taps import Tap, open_taps
from recording.layout import open_writer, run_metadata
from recording.simtime import LogClock
from schemas import keys
from schemas import messages as m
from schemas import scenario as sc
from schemas.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, RunError
from schemas.messages import NodeState, RecordAck
from schemas.validate import RunContext

log = logging.getLogger(__name__)

STALL_S = 10.0  # after the RunStop: give up on nodes once no record has come this long
LINGER_S = 0.5  # after the last final status: the acks' time to leave before the session ends
LEAVING_POLL_S = 0.005  # then: how often it looks whether every node has left
INTERRUPTED_GRACE_S = 1.0  # after SIGINT/SIGTERM: what arrives this long, then
INTERRUPTED_DRAIN_S = 5.0  # what is still queued, this long at most (SIGKILL comes at 10 s)
BACKLOG_BUDGET_BYTES = 512 << 20  # record batches received and not yet written
FLUSH_EVERY_S = 1.0  # a killed recorder loses at most the last second
TAP_READY_S = 600.0  # how long a tap may wait for its viewer before the run starts


class RecorderRun:
    """One run's recording: the loop over record batches and the file's end."""

    def __init__(self, *, scenario: sc.Scenario, run_id: str, node: Node, out: Path) -> None:
        self.scenario, self.run_id, self.node, self.out = scenario, run_id, node, out
        clock = LogClock.of(scenario.run)
        try:
            self.writer = open_writer(
                out, run_metadata(scenario, run_id=run_id, kind="bus", clock=clock)
            )
        except OSError as exc:
            raise RunError(_cannot_write(out, exc)) from None
        ctx = RunContext.of(scenario, run_id=run_id)
        self.rec = Recorder(self.writer, ctx, tuple(lp.name for lp in scenario.loops), clock)
        node.records.attach(
            lambda key, data, stamp: self.rec.write(
                key, data, time.time_ns(), stamp or time.time_ns(), "recorder"
            )
        )
        self.interrupted = False
        node.subscribe_raw(keys.every_record(run_id))

    def gone(self, who: str) -> bool:
        first = self.rec.first.get(who)
        return first is not None and not (tokens_of(first) & self.node.alive)

    def pending(self) -> list[str]:
        """Nodes that took part, are still alive and have not sent their final status."""
        rec = self.rec
        return [n for n in rec.first if n not in rec.finals and not self.gone(n)]

    def record(self) -> None:
        """Write what arrives until the run is over (see the module's docstring)."""
        node, rec = self.node, self.rec
        last_flush = last_item = time.monotonic()
        ending_by: float | None = None  # once the run is over: the bound of the wait
        while True:
            if node.inbox.bytes > BACKLOG_BUDGET_BYTES:
                raise RunError(
                    f"{node.inbox.bytes >> 20} MiB of records wait to be written (budget "
                    f"{BACKLOG_BUDGET_BYTES >> 20} MiB): the recorder cannot keep up"
                )
            answered = ending_by is not None and not self.pending()
            try:
                item = node.next(
                    LEAVING_POLL_S if answered else POLL_S, interruptible=not self.interrupted
                )
            except Stop:
                self.interrupted = True
                ending_by = time.monotonic() + INTERRUPTED_GRACE_S
                continue
            if item is not None:
                last_item = time.monotonic()
                self.take(item)
            now = time.monotonic()
            if now - last_flush >= FLUSH_EVERY_S:
                self.writer.flush()
                last_flush = now
            if ending_by is None and (rec.stop is not None or self.gone("scheduler")):
                ending_by = now + STALL_S
            quiet = now - last_item >= POLL_S
            if ending_by is not None and self.over(quiet, now, ending_by):
                if self.interrupted:  # what has arrived, behind a backlog maybe
                    self.drain(now + INTERRUPTED_DRAIN_S)
                return

    def take(self, item: tuple[str, bytes]) -> None:
        who = self.rec.on_batch(*item)
        if who is not None:
            self.ack(who)

    def drain(self, until: float) -> None:
        """Write what has arrived, without waiting for more, until ``until``: a flood of
        garbage ahead of the records (every item is checked and kept raw) must not cost
        the records behind it, nor keep the file open for ever."""
        while time.monotonic() < until:
            item = self.node.next(0.0, interruptible=False)
            if item is None:
                return
            self.take(item)

    def over(self, quiet: bool, now: float, ending_by: float) -> bool:
        """Once the run is over: whether the recording is done. It waits for the final status
        of every node that took part while records keep coming (STALL_S), then until every
        such node has left (a node leaves once our ack has reached it), or else a moment for
        the last acks to leave (``quiet``: nothing for POLL_S; LINGER_S at most), and never
        for a flood of bytes that are no records of the run."""
        since = now - self.rec.last_record
        if not self.pending():
            return quiet or since > LINGER_S or all(self.gone(n) for n in self.rec.first)
        if self.interrupted and now > ending_by:
            return True
        return quiet and now > max(ending_by, self.rec.last_record + STALL_S)

    def ack(self, who: str) -> None:
        """Tell ``who`` whether the recording holds everything its final status counts."""
        lacking = self.rec.missing(who)
        ack = RecordAck(node=who, complete=not lacking, detail="; ".join(lacking)[:2000])
        self.node.put(keys.ack(self.run_id, who), m.encode(ack))

    def finalise(self) -> tuple[list[str], list[str]]:
        """The count check into the file's metadata, the final status, the file closed:
        ``(missing messages, nodes without a final status)``."""
        rec = self.rec
        missing = [line for who in sorted(rec.finals) for line in rec.missing(who)]
        no_final = sorted(without_final(rec, self.scenario))
        complete = not missing and not no_final and rec.stop is not None
        total = sum(rec.counts.values())
        reason = rec.stop.reason if rec.stop else ("interrupted" if self.interrupted else "?")
        error: OSError | None = None
        try:
            self.writer.add_metadata("recorder", {
                "messages": str(total),
                "invalid": str(rec.invalid),
                "stop_reason": reason,
                "nodes_without_final_status": ",".join(no_final),
                "missing": "; ".join(missing)[:4000],
                "count_check": "ok" if complete else ("FAILED" if missing else "incomplete"),
            })  # fmt: skip
        except OSError as exc:  # the file cannot take it: the status says so below
            error, complete = exc, False
        self.node.status(
            NodeState.DONE if complete else NodeState.FAILED,
            f"{total} messages recorded; count check {'ok' if complete else 'FAILED'}"
            + (f"; {_warned(rec.warnings)}" if rec.warnings else "")
            + (f"; {_cannot_write(self.out, error)}" if error else ""),
        )
        self.node.finished = True  # that was the final status: no other after the close
        try:
            self.writer.close()
        except OSError as exc:
            error = error or exc
        for tap in rec.taps:
            try:
                tap.close()
            except Exception as exc:  # noqa: BLE001 - a live view never fails the recording
                log.warning("a live view did not close: %s", exc)
        print(
            f"recorder: {total} messages on {len(rec.counts)} topics in {self.out}"
            f"{f', {rec.invalid} invalid payloads kept raw' if rec.invalid else ''}",
            file=sys.stderr,
        )
        if error is not None:
            raise error
        return missing, no_final

    def exit_code(self, missing: list[str], no_final: list[str]) -> int:
        rec = self.rec
        if missing:
            raise RunError("recording is missing messages: " + "; ".join(missing[:10]))
        if self.interrupted or (rec.stop is not None and rec.stop.reason == "interrupted"):
            return EXIT_INTERRUPTED
        if no_final:
            raise RunError(f"no final status from {', '.join(no_final)}")
        if rec.stop is None or rec.stop.reason != "completed":
            return EXIT_FAILED
        return EXIT_OK


def serve(
    *, scenario: sc.Scenario, run_id: str, node: Node, out: Path, taps: tuple[str, ...] = ()
) -> int:
    run = RecorderRun(scenario=scenario, run_id=run_id, node=node, out=out)
    failed: OSError | None = None
    try:
        run.rec.taps = _open_taps(taps, scenario, run_id)
        node.watch()
        node.join(scenario)
        node.status(NodeState.READY, f"recording to {out}")
        run.record()
    except OSError as exc:  # the file cannot take more (a full disk): the first error said
        failed = exc
    finally:
        try:
            missing, no_final = run.finalise()
        except OSError as exc:
            failed = failed or exc
    if failed is not None:
        raise RunError(_cannot_write(out, failed))
    return run.exit_code(missing, no_final)


def _warned(n: int) -> str:
    if n == 1:
        return "1 node warning or error (ncs inspect quotes it)"
    return f"{n} node warnings or errors (ncs inspect quotes them)"


def _cannot_write(out: Path, exc: OSError) -> str:
    why = exc.strerror or str(exc)
    return (
        f"cannot write the recording {out}: {why.lower()} (errno {exc.errno}); what was "
        "written before is readable as far as it is intact"
    )


def _open_taps(specs: tuple[str, ...], scenario: sc.Scenario, run_id: str) -> list[Tap]:
    taps = open_taps(specs, scenario=scenario, run_id=run_id)
    for tap in taps:
        tap.ready(TAP_READY_S)
    return taps


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="ncs-recorder", description=__doc__.splitlines()[0])
    add_network_flags(p)
    p.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    p.add_argument(
        "--tap",
        action="append",
        default=[],
        metavar="NAME=ARG",
        help="also feed a live view: rerun=URL|FILE.rrd|spawn, foxglove=HOST:PORT (repeatable)",
    )
    args = p.parse_args(argv)
    return node_main(
        args,
        role="recorder",
        serve=lambda *, scenario, node, loops: serve(
            scenario=scenario, run_id=args.run_id, node=node, out=args.out, taps=tuple(args.tap)
        ),
    )


def entry() -> None:
    raise SystemExit(main())


if __name__ == "__main__":
    raise SystemExit(main())
