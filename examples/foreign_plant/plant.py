"""A plant node written from docs/protocol.md and messages.proto alone.

It imports none of ncs-cosim's packages: only Zenoh, the code ``protoc`` generates from
``schemas/proto/ncs/v1/messages.proto`` (``messages_pb2``, see README.md) and the standard
library. It hosts the plants of the loops given with ``--loops``; it supports linear models
(``kind = "linear"`` with ``A`` and ``B``, and the built-in ``reference``) without
disturbance or noise, ``V(x) = x' P x``, and both underrun fallbacks. The arithmetic is
written as plainly as a reader of the spec would write it (row by row, left to right, terms
with a zero coefficient left out), which is also how the project computes it, so the states
agree bit for bit. The same flags as ``python -m plant_node``::

    python plant.py --scenario FILE --run-id RUN --loops loop-b --connect tcp/127.0.0.1:PORT
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import sys
import threading
import time
import tomllib

import messages_pb2 as pb  # protoc --python_out=. messages.proto (README.md)
import zenoh

REFERENCE = {"A": [[1.0, 1.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.5]], "B": [[0.0], [0.0], [1.0]]}
SOURCE_NEW, SOURCE_BUFFER, SOURCE_ZERO, SOURCE_HOLD = 1, 2, 3, 4  # InputSource
EVENT_UNDERRUN, EVENT_STALE = 5, 8  # ChannelEventKind


def matvec(M, v):
    """Row by row, left to right, leaving out zero coefficients."""
    out = []
    for row in M:
        acc = None
        for a, b in zip(row, v, strict=True):
            if a != 0.0:
                term = a * b
                acc = term if acc is None else acc + term
        out.append(0.0 if acc is None else acc)
    return out


def quadratic(P, x):
    """x' P x: the sum over i, then j, of (P_ij x_j) x_i, leaving out zero P_ij."""
    acc = None
    for i, row in enumerate(P):
        for j, p in enumerate(row):
            if p != 0.0:
                term = x[i] * x[i] if p == 1.0 and i == j else (p * x[j]) * x[i]
                acc = term if acc is None else acc + term
    return 0.0 if acc is None else acc


class Loop:
    def __init__(self, index: int, name: str, spec: dict, model: dict) -> None:
        self.index, self.name = index, name
        self.A, self.B = model["A"], model["B"]
        self.x = [float(v) for v in spec["x0"]]
        self.P = spec["P"]
        self.m = len(self.B[0])
        self.hold = spec.get("underrun", "zero") == "hold"
        self.seq = None  # the buffered ControlSequence
        self.last_u = [0.0] * self.m
        self.pos = 0  # every tick before this one is applied

    def tick(self, t: int, deliveries: list, now: int) -> tuple[pb.PlantState, list]:
        events, fresh = [], False
        for seq in sorted(deliveries, key=lambda s: s.t_sent):
            if self.seq is not None and seq.t_sent <= self.seq.t_sent:
                events.append(
                    pb.ChannelEvent(t=t, stamp_ns=now, loop=self.index, kind=EVENT_STALE,
                                    detail=f"sequence sent at t={seq.t_sent} is stale")
                )  # fmt: skip
            else:
                self.seq, fresh = seq, True
        u, source = None, None
        if self.seq is not None and 0 <= t - self.seq.t0 < len(self.seq.u) // self.m:
            k = t - self.seq.t0
            u = list(self.seq.u[k * self.m : (k + 1) * self.m])
            source = SOURCE_NEW if fresh else SOURCE_BUFFER
            self.last_u = u
        elif self.hold:
            u, source = self.last_u, SOURCE_HOLD
        else:
            u, source = [0.0] * self.m, SOURCE_ZERO
            self.last_u = u
        if source in (SOURCE_ZERO, SOURCE_HOLD):
            events.append(
                pb.ChannelEvent(t=t, stamp_ns=now, loop=self.index, kind=EVENT_UNDERRUN,
                                detail=f"no buffered input for t={t}")
            )  # fmt: skip
        from_buffer = source in (SOURCE_NEW, SOURCE_BUFFER)
        state = pb.PlantState(
            loop=self.index, t=t, stamp_ns=now, x=self.x, u=u, v=quadratic(self.P, self.x),
            source=source, seq_t0=self.seq.t0 if from_buffer else -1,
            seq_status=self.seq.status if from_buffer else 0,
        )  # fmt: skip
        ax, bu = matvec(self.A, self.x), matvec(self.B, u)
        # a row of B without a nonzero entry adds nothing (not even a zero: -0.0 stays -0.0)
        self.x = [
            a if not any(self.B[i]) else a + b for i, (a, b) in enumerate(zip(ax, bu, strict=True))
        ]
        return state, events


class Node:
    """Session, counts, the record log and its flusher, the inbox (docs/protocol.md)."""

    def __init__(self, args: argparse.Namespace, name: str) -> None:
        self.run, self.node = args.run_id, name
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/shared_memory/enabled", "false")
        # of two peers that learn of each other only one connects: with a login, Zenoh refuses
        # a second transport between the same two peers, and the pair may end up with none
        conf.insert_json5(
            "scouting/gossip/autoconnect_strategy",
            json.dumps({"peer": {"to_router": "always", "to_peer": "greater-zid"}}),
        )
        if args.credentials:  # the run's login (docs/protocol.md, "Joining a run")
            with open(args.credentials, encoding="utf-8") as f:
                conf.insert_json5("transport/auth/usrpwd", f.read())
        self.session = zenoh.open(conf)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.counts: dict[str, int] = {}
        self.records: list = []
        self.seq = 0
        self.lock = threading.Lock()
        self.sending = threading.Lock()  # record batches leave one at a time, in seq order
        self.ack = threading.Event()
        self.keep = []

    def key(self, *parts: str) -> str:
        return "/".join(("ncs", self.run, *parts))

    def log(self, key: str, msg) -> bytes:
        data = msg.SerializeToString()
        now = time.time_ns()
        with self.lock:
            self.counts[key] = self.counts.get(key, 0) + 1
            self.records.append(
                pb.Record(key=key, payload=data, log_time_ns=now,
                          publish_time_ns=getattr(msg, "stamp_ns", 0) or now)
            )  # fmt: skip
        return data

    def put(self, key: str, data: bytes) -> None:
        # BLOCK: a full queue slows the plant down; the default, DROP, would lose the message
        self.session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)

    def publish(self, key: str, msg) -> None:
        self.put(key, self.log(key, msg))

    def flush(self) -> None:
        with self.sending:  # the flusher thread and the final flush: never seq 7 before 6
            with self.lock:
                records, self.records = self.records, []
                seq, self.seq = self.seq, self.seq + (1 if records else 0)
            if records:
                batch = pb.RecordBatch(node=self.node, seq=seq, records=records)
                self.put(self.key("record", self.node), batch.SerializeToString())

    def flusher(self, stop: threading.Event) -> None:
        while not stop.wait(0.02):
            self.flush()

    def status(self, state: int, detail: str) -> None:
        with self.lock:
            published = dict(self.counts)
        msg = pb.NodeStatus(node=self.node, role="plant", state=state, stamp_ns=time.time_ns(),
                            published=published, detail=detail, pid=os.getpid())  # fmt: skip
        self.publish(self.key("node", self.node), msg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--loops", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])  # accepted, as plant_node's
    p.add_argument("--zenoh-mode", default="peer")
    p.add_argument("--credentials")
    p.add_argument("--exit-with-parent", action="store_true")
    p.add_argument("--ready-timeout", type=float, default=60.0)
    p.add_argument("--rt-priority", type=int)  # ncs run --rt-priority: SCHED_FIFO at N
    args = p.parse_args(argv)
    if args.rt_priority:  # before the session, whose threads inherit it
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
    with open(args.scenario, "rb") as f:
        scenario = tomllib.load(f)
    names = args.loops.split(",")
    all_loops = [lp["name"] for lp in scenario["loops"]]
    models = {"reference": REFERENCE, **scenario.get("models", {})}
    loops = {}
    for i, spec in enumerate(scenario["loops"]):
        if spec["name"] in names:
            model = models[spec.get("plant", spec["model"])]
            loops[i] = Loop(i, spec["name"], spec, model)
    node_name = "plant/" + (names[0] if len(names) == 1 else f"group-{min(loops)}-{max(loops)}")
    node = Node(args, node_name)
    stopping = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: (stopping.set(), node.inbox.put(None)))
    signal.signal(signal.SIGTERM, lambda *_: (stopping.set(), node.inbox.put(None)))

    def on(schema):
        return lambda s: node.inbox.put((str(s.key_expr), schema.FromString(s.payload.to_bytes())))

    ours = {node.key("loop", lp.name, "advance") for lp in loops.values()}

    def on_batch(sample) -> None:  # the scheduler sends the advances it has at once in a Batch
        for e in pb.Batch.FromString(sample.payload.to_bytes()).entries:
            if e.key in ours:
                node.inbox.put((e.key, pb.Advance.FromString(e.payload)))

    for key in ours:
        node.keep.append(node.session.declare_subscriber(key, on(pb.Advance)))
    node.keep.append(node.session.declare_subscriber(node.key("batch", "advance", "**"), on_batch))
    node.keep.append(node.session.declare_subscriber(node.key("run", "stop"), on(pb.RunStop)))
    node.keep.append(node.session.declare_subscriber(
        node.key("ack", node_name), lambda s: node.ack.set()))  # fmt: skip

    # join: tokens, everybody seen, then ready tokens (docs/protocol.md, "Joining")
    tokens = [f"plant/{lp.name}" for lp in loops.values()]
    for t in tokens:
        node.keep.append(node.session.liveliness().declare_token(node.key("alive", t)))
    need = {"scheduler", "recorder"} | {
        f"{r}/{n}" for n in all_loops for r in ("plant", "controller")
    }
    seen: set[str] = set()
    prefix = node.key("alive", "")
    sub = node.session.liveliness().declare_subscriber(
        node.key("alive", "**"), lambda s: seen.add(str(s.key_expr)[len(prefix) :]), history=True
    )
    deadline = time.monotonic() + args.ready_timeout
    while not need <= seen:
        if stopping.wait(0.05):
            return 130
        if time.monotonic() > deadline:
            print(f"timed out waiting for: {', '.join(sorted(need - seen))}", file=sys.stderr)
            return 1
    sub.undeclare()
    for t in tokens:
        node.keep.append(node.session.liveliness().declare_token(node.key("alive", "ready", t)))
    stop_flush = threading.Event()
    flusher = threading.Thread(target=node.flusher, args=(stop_flush,), daemon=True)
    flusher.start()
    node.status(1, "loops=" + ",".join(lp.name for lp in loops.values()))  # READY

    held: dict[int, dict[int, object]] = {i: {} for i in loops}
    stop = None
    while stop is None or min(lp.pos for lp in loops.values()) < stop.ticks_done:
        try:
            item = node.inbox.get(timeout=5.0 if stop is not None else 120.0)
        except queue.Empty:
            break
        if item is None:  # a signal
            break
        key, msg = item
        if key.endswith("/run/stop"):
            stop = msg
            if msg.reason != "completed":
                break
            continue
        lp = loops.get(msg.loop)
        if lp is None or key != node.key("loop", lp.name, "advance"):
            continue  # not ours (the protocol calls it a protocol error)
        held[msg.loop][msg.t_apply] = msg
        while (adv := held[lp.index].pop(lp.pos, None)) is not None:
            now = time.time_ns()
            for t in range(adv.t_apply, adv.t):
                state, events = lp.tick(t, [d.sequence for d in adv.deliveries if d.t == t], now)
                node.log(node.key("loop", lp.name, "state"), state)
                for ev in events:
                    node.log(node.key("channel", "event"), ev)
            lp.pos = adv.t
            if adv.granted:
                meas = pb.Measurement(
                    loop=lp.index,
                    t=adv.t,
                    stamp_ns=time.time_ns(),
                    x=lp.x,
                    solve_deadline_ns=adv.solve_deadline_ns,
                )
                node.publish(node.key("loop", lp.name, "measurement"), meas)
    # the end: final status, the last records, the recorder's ack
    stop_flush.set()
    flusher.join()
    node.status(3, f"stopped at t={min(lp.pos for lp in loops.values())}")  # DONE
    node.flush()
    acked = node.ack.wait(10.0)
    for k in reversed(node.keep):
        k.undeclare()
    node.session.close()
    return 0 if acked else 1


if __name__ == "__main__":
    sys.exit(main())
