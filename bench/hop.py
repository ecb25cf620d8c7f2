"""Hop: one bus hop and one round trip between two processes, ours against the bare ones.

``python -m bench hop [--rounds 3] [--count 2000] [--period-ms 2] [--variants PATTERNS]``

Issue 27. Every variant is a pair of processes, started once (one pair after the other) and
kept for the whole run. A round runs one block of each mode on every pair, one pair at a
time, in the same order (reversed on odd rounds); ``--rounds`` rounds, so the variants
alternate within seconds of each other and each figure is a median over rounds with its
range. A block is ``--warmup`` then ``--count`` round trips, back to back (``b2b``: the next
message as soon as the answer is in, as in lockstep) or ``paced`` (one round trip every
``--period-ms``, the CPUs idle in between, as at 500 Hz). Per variant and mode: round trip
(RTT) and one-hop (ping -> echo: the sender's stamp before encoding to the decoded message in
the receiver's main thread) p50 / p90 / p99, CPU per round trip of each process (all its
threads), the machine's steal share (``/proc/stat``) and the load average. An idle pair costs
next to nothing, but ours keeps its record-flush thread (a wake-up every 20 ms per process)
while the others run.

Variants (the peers are :mod:`bench._hop_peer`):

* ``pipe``: an ``os.pipe`` pair, the floor for two wake-ups;
* ``zenoh-callback``: bare zenoh-python, a callback decodes and queues (``SimpleQueue``);
* ``zenoh-callback-codec``: the same with our codec, decoded and checked in the callback
  (what ``bus.node`` does, without the rest of the node);
* ``zenoh-fifo``: bare zenoh-python, FIFO handler, ``recv()`` on the main thread;
* ``ours``: two ``bus.node.Node`` (our session, record log, threads, checked decoding);
* candidate inboxes for the node runtime, our session and codec (Measurement out,
  ControllerReply back, ``decode_for``): ``a-queue`` (raw bytes through a SimpleQueue, decoded
  on the main thread), ``b-fd`` (a deque, an eventfd written only while the main thread sleeps
  in ``poll()``), ``c-fd-spinN-ping`` / ``-both`` (b, spinning N us on the deque before it
  sleeps, in the ping only or in both; ``--spins``), ``d-fifo-spinN`` (FIFO handler,
  ``try_recv()`` for N us then ``recv()``, both sides; ``--fifo-spins``, 0 = ``recv()`` alone);
* A/B on ``--ab-on`` (a design above, or one with a setting: ``b-fd+rt-all``): ``+rt-rx-acc``
  and ``+rt-all`` (``ZENOH_RUNTIME``: see :data:`RUNTIMES`; ``--zenoh-runtime RON`` runs one
  of your own as ``+runtime``),
  ``+sealed`` (both sessions log in with a run's credentials, as every ``ncs run`` does by
  default: Zenoh's user/password authentication),
  ``+lowlatency`` (``transport/unicast/lowlatency``, QoS off), ``+lowlatency+rt`` (both, the
  runtime ``rt-all``), ``+unixsock`` (a ``unixsock-stream`` endpoint instead of TCP
  loopback), ``+spinners`` (paced only: two ``nice -n 19`` busy loops beside the pair, one
  per vCPU); and ``ours+rt-all``: today's nodes with ``rt-all``. ``--variants PATTERNS``
  (fnmatch, comma-separated) picks from every design with every setting (``*+rt-all``).

The bare pairs send 16 raw bytes; ``codec`` in the report is what our codec costs per
message in one process. Targets of issue 27 are printed for ours and every candidate: back to
back RTT p50 and p90 and CPU per message <= 1.3x the bare callback pair's (same round);
paced RTT p50 <= 300 us and p99 <= 2 ms.

Every wait is bounded: each peer has a start-up timeout, a timeout per answer and a hard
deadline (SIGALRM); the section bounds each block and kills what is left of a pair (its
process group) at the end. A pair that does not start (the ``lowlatency`` transport hung 3 of
12 start-ups once, in a run of several processes) or fails a block is reported as failed.

``--split RECORDING`` instead splits the reply path of a real-time loop-tick into its hops
from a recording's stamps (``python -m bench soak --out X.mcap``): see :mod:`bench._hop_split`.
"""

from __future__ import annotations

import argparse
import contextlib
import fnmatch
import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench._hop_report import BARE, BARE_CODEC, _pct, phase_stats, report_tables, summarise

ROOT = Path(__file__).resolve().parents[1]
# ZENOH_RUNTIME (RON) of the +rt-* variants: the receiving and accepting runtimes handed
# over to the one "app" worker, or every runtime (tx and net too): fewer threads per message
RUNTIMES = {
    "rt-rx-acc": "(rx: (handover: app), acc: (handover: app), app: (worker_threads: 1))",
    "rt-all": "(rx: (handover: app), acc: (handover: app), tx: (handover: app), "
    "net: (handover: app), app: (worker_threads: 1))",
}
LOWLATENCY_JSON5 = "{transport: {unicast: {lowlatency: true, qos: {enabled: false}}}}\n"
NOQOS_JSON5 = "{transport: {unicast: {qos: {enabled: false}}}}\n"
SPINNER = ["nice", "-n", "19", "sh", "-c", "while :; do :; done"]


@dataclass(frozen=True)
class Variant:
    name: str
    inbox: str
    spin_us: tuple[float, float] = (0.0, 0.0)  # (ping, echo)
    runtime: str = ""
    lowlatency: bool = False
    noqos: bool = False  # QoS off alone (one priority queue per link), the transport as it is
    unixsock: bool = False
    spinners: bool = False
    modes: tuple[str, ...] = ("b2b", "paced")
    codec: bool = True  # our codec (else 16 raw bytes)
    sealed: bool = False  # both sessions log in with a run's credentials (bus.credentials)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rounds", type=int, default=3, help="rounds of every variant (3)")
    p.add_argument("--count", type=int, default=2000, help="measured round trips (2000)")
    p.add_argument("--warmup", type=int, default=200, help="round trips before (200)")
    p.add_argument("--period-ms", type=float, default=2.0, help="paced: one every (2 ms)")
    p.add_argument("--spins", default="50,200,500", help="spins of design (c), us")
    p.add_argument("--fifo-spins", default="0,200", help="spins of design (d), us (0,200)")
    p.add_argument("--ab-on", default="b-fd", help="the design the A/B variants use (b-fd)")
    p.add_argument(
        "--zenoh-runtime",
        metavar="RON",
        help=f"one ZENOH_RUNTIME for a +runtime variant instead of {', '.join(RUNTIMES)}",
    )
    p.add_argument("--variants", default="*", help="comma-separated names or patterns to run (all)")
    p.add_argument("--modes", default="b2b,paced", help="b2b, paced or both (both)")
    p.add_argument("--startup-timeout", type=float, default=20.0, help="per pair (20 s)")
    p.add_argument("--split", type=Path, metavar="MCAP", help="split a recording's loop-ticks")


def designs(args: argparse.Namespace) -> list[Variant]:
    """The baselines and the candidate inboxes (a)-(d)."""
    out = [
        Variant("pipe", "pipe", codec=False),
        Variant(BARE, "callback-raw", codec=False),
        Variant(BARE_CODEC, "callback"),
        Variant("zenoh-fifo", "fifo-raw", codec=False),
        Variant("ours", "ours"),
        Variant("a-queue", "queue"),
        Variant("b-fd", "fd"),
    ]
    for s in (float(s) for s in args.spins.split(",") if s):
        out.append(Variant(f"c-fd-spin{s:g}-ping", "fd", spin_us=(s, 0.0)))
        out.append(Variant(f"c-fd-spin{s:g}-both", "fd", spin_us=(s, s)))
    for f in (float(f) for f in args.fifo_spins.split(",") if f):
        out.append(Variant(f"d-fifo-spin{f:g}", "fifo", spin_us=(f, f)))
    return out


def ab(base: Variant, args: argparse.Namespace) -> list[Variant]:
    """The settings tried on ``base``: Zenoh runtimes, lowlatency, Unix sockets, spinners."""
    runtimes = {"runtime": args.zenoh_runtime} if args.zenoh_runtime else RUNTIMES
    out = (
        []
        if base.runtime
        else [replace(base, name=f"{base.name}+{k}", runtime=rt) for k, rt in runtimes.items()]
    )
    both = base.runtime or args.zenoh_runtime or RUNTIMES["rt-all"]
    out.append(replace(base, name=f"{base.name}+lowlatency", lowlatency=True))
    if not base.runtime:
        out.append(replace(base, name=f"{base.name}+lowlatency+rt", lowlatency=True, runtime=both))
        out.append(replace(base, name=f"{base.name}+noqos+rt", noqos=True, runtime=both))
    out += [
        replace(base, name=f"{base.name}+unixsock", unixsock=True),
        replace(base, name=f"{base.name}+spinners", spinners=True, modes=("paced",)),
    ]
    return out


def variants(args: argparse.Namespace) -> list[Variant]:
    """The variants of a run. By default: the designs, the A/B on ``--ab-on`` (a design, or
    a design with one A/B setting: ``b-fd+rt-all``) and today's node with the runtime
    setting, unsealed and sealed. ``--variants PATTERNS`` picks from every design with every
    A/B setting."""
    out = designs(args)
    pool = out + [x for d in out if d.codec for x in ab(d, args)]
    base = next((v for v in pool if v.name == args.ab_on), None)
    if base is None:
        raise SystemExit(f"--ab-on {args.ab_on!r} is not one of {[v.name for v in pool]}")
    # today's node with the runtime setting alone: no code change, the launcher's env
    ours_rt = next(v for v in pool if v.name in ("ours+rt-all", "ours+runtime"))
    ours_sealed = replace(ours_rt, name=f"{ours_rt.name}+sealed", sealed=True)
    if base not in out:
        out.append(base)
    out += [*ab(base, args), ours_rt, ours_sealed]
    pool.append(ours_sealed)
    pool += [x for x in ab(base, args) if x not in pool]
    pats = [p.strip() for p in args.variants.split(",") if p.strip()]
    if pats != ["*"]:
        out = pool
    modes = tuple(m for m in ("b2b", "paced") if m in args.modes.split(","))
    out = [replace(v, modes=tuple(m for m in v.modes if m in modes)) for v in out]
    return [v for v in out if v.modes and any(fnmatch.fnmatchcase(v.name, p) for p in pats)]


def loadavg() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return -1.0


@contextlib.contextmanager
def spinners(on: bool):
    """Two ``nice -n 19`` busy loops (one per vCPU) while the block runs, if ``on``."""
    procs = []
    try:
        if on:
            procs = [subprocess.Popen(SPINNER, start_new_session=True) for _ in range(2)]
        yield
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def _env(v: Variant) -> dict[str, str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    # Zenoh's own runtime defaults ("()"), unless the variant names one (our sessions set
    # bus.net.ZENOH_RUNTIME only where the environment says nothing)
    env["ZENOH_RUNTIME"] = v.runtime or "()"
    return env


def _endpoints(v: Variant, tmp: Path, n: int) -> tuple[list[str], list[str]]:
    """(ping's argv, echo's argv) for the network: the ping listens, the echo connects."""
    from bus.net import free_port

    if v.unixsock:
        ping_ep = f"unixsock-stream/{tmp}/p{n}.sock"
        echo_ep = f"unixsock-stream/{tmp}/e{n}.sock"
    else:
        ping_ep, echo_ep = f"tcp/127.0.0.1:{free_port()}", "tcp/127.0.0.1:0"
    extra = []
    if v.sealed:
        from bus.credentials import Credentials

        path = tmp / "credentials" / "credentials.json"
        creds = path if path.exists() else Credentials.create(path.parent).path
        extra += ["--credentials", str(creds)]
    if v.lowlatency or v.noqos:
        conf = tmp / ("lowlatency.json5" if v.lowlatency else "noqos.json5")
        conf.write_text(LOWLATENCY_JSON5 if v.lowlatency else NOQOS_JSON5)
        extra += ["--zenoh-config", str(conf)]
    return ["--listen", ping_ep, *extra], ["--connect", ping_ep, "--listen", echo_ep, *extra]


def _block_s(v: Variant, args: argparse.Namespace) -> float:
    """The longest the blocks of ``v`` in one round may take: 5 ms per round trip beyond
    its period."""
    per = sum((args.period_ms if m == "paced" else 0.0) + 5.0 for m in v.modes)
    return (args.warmup + args.count) * per / 1e3 + 10


def _parse(line: str) -> dict | None:
    """A peer's JSON line, or None (Zenoh's own log lines share its stdout)."""
    if line.startswith('{"role"'):
        with contextlib.suppress(json.JSONDecodeError):
            return json.loads(line)
    return None


class Pair:
    """The two peers of one variant, alive for the whole run: the ping runs the block its
    stdin names (``b2b``, ``paced``), one at a time, and prints each block's line; every
    wait is bounded, and :meth:`close` ends both (their process groups, if need be)."""

    def __init__(self, v: Variant, args: argparse.Namespace, tmp: Path, n: int, life_s: int):
        self.v, self.args, self.tmp, self.n = v, args, tmp, n
        self.failed: str | None = None
        self.startup_s: float | None = None
        self.lines: queue.SimpleQueue = queue.SimpleQueue()
        common = [
            *("--inbox", v.inbox, "--run-id", f"hop{os.getpid()}n{n}", "--stdin"),
            *("--count", str(args.count), "--warmup", str(args.warmup)),
            *("--period-ms", str(args.period_ms), "--deadline-s", str(life_s)),
            *("--startup-timeout-s", str(args.startup_timeout)),
        ]
        ping_net, echo_net = ([], []) if v.inbox == "pipe" else _endpoints(v, tmp, n)
        fds: list[int] = []
        if v.inbox == "pipe":
            a, b = os.pipe(), os.pipe()  # a: ping -> echo, b: echo -> ping
            fds = [*a, *b]
            ping_net = ["--pipe-fds", f"{b[0]},{a[1]}"]
            echo_net = ["--pipe-fds", f"{a[0]},{b[1]}"]
        self.procs: dict[str, subprocess.Popen] = {}
        try:
            for role, net, spin in (
                ("ping", ping_net, v.spin_us[0]),
                ("echo", echo_net, v.spin_us[1]),
            ):
                argv = [sys.executable, "-m", "bench._hop_peer", "--role", role, *common, *net]
                self.procs[role] = self._spawn(role, [*argv, "--spin-us", str(spin)], fds)
        finally:
            for fd in fds:
                os.close(fd)
        self.reader = threading.Thread(target=self._read, daemon=True, name=f"hop-{n}")
        self.reader.start()

    def _spawn(self, role: str, argv: list[str], fds: list[int]) -> subprocess.Popen:
        """The ping talks through pipes (commands in, lines out); the echo writes a file."""
        ping = role == "ping"
        with (
            open(self.tmp / f"{self.n}-{role}.err", "w") as err,
            open(os.devnull if ping else self.tmp / f"{self.n}-echo.out", "w") as out,
        ):
            return subprocess.Popen(
                argv,
                cwd=ROOT,
                env=_env(self.v),
                stdin=subprocess.PIPE if ping else subprocess.DEVNULL,
                stdout=subprocess.PIPE if ping else out,
                stderr=err,
                text=True,
                pass_fds=fds,
                start_new_session=True,
            )

    def _read(self) -> None:
        for line in self.procs["ping"].stdout:
            doc = _parse(line)
            if doc is not None:
                self.lines.put(doc)
        self.lines.put({"role": "ping", "error": "the ping ended"})

    def _wait(self, key: str, timeout_s: float) -> dict | None:
        """The ping's next line with ``key``; None, and the pair failed, on an error."""
        end = time.monotonic() + timeout_s
        while self.failed is None:
            try:
                doc = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                self.failed = f"no {key} line within {timeout_s:.0f} s"
                break
            if key in doc:
                return doc
            if "error" in doc:
                self.failed = doc["error"]
        return None

    def start(self) -> bool:
        doc = self._wait("startup_s", self.args.startup_timeout + 30)  # imports included
        if doc is not None:
            self.startup_s = round(doc["startup_s"], 3)
        return doc is not None

    def block(self, mode: str) -> dict | None:
        """Run one block of ``mode``: the ping's line, the load average beside it."""
        if self.failed is not None:
            return None
        load0 = loadavg()
        try:
            self.procs["ping"].stdin.write(mode + "\n")
            self.procs["ping"].stdin.flush()
        except OSError as exc:
            self.failed = f"the ping took no command: {exc}"
            return None
        doc = self._wait("block", _block_s(self.v, self.args))
        if doc is not None:
            doc["load"] = round((load0 + loadavg()) / 2, 2)
        return doc

    def close(self) -> dict:
        """Quit both peers: their exit codes, the echo's lines by block, the ping's threads."""
        with contextlib.suppress(OSError):
            self.procs["ping"].stdin.write("quit\n")
            self.procs["ping"].stdin.close()
        threads = self._wait("threads", 15) if self.failed is None else None
        codes = {}
        for role, p in self.procs.items():
            try:
                codes[role] = p.wait(15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                codes[role] = f"killed (exit {p.wait(5)})"
        self.reader.join(5)  # the ping's stdout has ended: the reader is done with it
        if not self.reader.is_alive():
            self.procs["ping"].stdout.close()
        echo_lines = [_parse(x) for x in (self.tmp / f"{self.n}-echo.out").read_text().splitlines()]
        stderr = {
            r: (self.tmp / f"{self.n}-{r}.err").read_text(errors="replace")[-1500:]
            for r in self.procs
        }
        return {
            "codes": codes,
            "echo": {d["block"]: d for d in echo_lines if d and "block" in d},
            "echo_errors": [d["error"] for d in echo_lines if d and "error" in d],
            "threads": threads["threads"] if threads else None,
            "stderr": stderr,
        }


def codec_cost(n: int = 3000) -> dict:
    """Microseconds of our codec per message in one process: encode and ``decode_for``."""
    from bench._hop_peer import NcsCodec

    out = {}
    for role, what in (("ping", "measurement"), ("echo", "reply")):
        enc, dec = NcsCodec(role, "hop"), NcsCodec("echo" if role == "ping" else "ping", "hop")
        data = enc.encode(1, 2)
        t0 = time.perf_counter_ns()
        for i in range(n):
            enc.encode(i, i)
        t1 = time.perf_counter_ns()
        for _ in range(n):
            dec.decode(enc.out_key, data)
        t2 = time.perf_counter_ns()
        out[what] = {
            "bytes": len(data),
            "encode_us": round((t1 - t0) / n / 1e3, 1),
            "decode_us": round((t2 - t1) / n / 1e3, 1),
        }
    return out


def run_rounds(vs: list[Variant], args: argparse.Namespace, tmp: Path) -> tuple[list, dict]:
    """Start every pair (one after the other), then ``--rounds`` rounds of one block per
    variant and mode, the order reversed on odd rounds; then end every pair. The rounds'
    raw lines, and per variant what its pair said at the end."""
    life_s = math.ceil(
        (args.startup_timeout + 30) * len(vs) + args.rounds * sum(_block_s(v, args) for v in vs)
    )
    pairs: dict[str, Pair] = {}
    raw: list[dict] = []
    try:
        for n, v in enumerate(vs):
            pairs[v.name] = pair = Pair(v, args, tmp, n, life_s)
            pair.start()
            print(f"{v.name:<28} start-up {pair.startup_s} s {pair.failed or ''}", file=sys.stderr)
        for r in range(args.rounds):
            rnd: dict[str, dict] = {}
            for v in vs if r % 2 == 0 else vs[::-1]:
                with spinners(v.spinners):
                    rnd[v.name] = {m: pairs[v.name].block(m) for m in v.modes}
                print(_progress(r, v.name, rnd[v.name], pairs[v.name]), file=sys.stderr)
            raw.append(rnd)
    finally:
        ends = {name: pair.close() for name, pair in pairs.items()}
    for name, pair in pairs.items():
        ends[name].update(failed=pair.failed, startup_s=pair.startup_s)
    return raw, ends


def round_results(raw: list[dict], ends: dict) -> list[dict]:
    """Per round and variant: the stats of each mode's block (ping and echo lines joined)."""
    rounds = []
    for rnd in raw:
        out = {}
        for name, blocks in rnd.items():
            end = ends[name]
            got = {m: d for m, d in blocks.items() if d is not None}
            modes = {m: phase_stats(d, end["echo"].get(d["block"])) for m, d in got.items()}
            res = {
                "modes": modes,
                "load": round(float(np.mean([d["load"] for d in got.values()])), 2)
                if got
                else None,
                "startup_s": end["startup_s"],
            }
            if len(got) < len(blocks):
                res["failed"] = end["failed"] or "; ".join(end["echo_errors"]) or "?"
            out[name] = res
        rounds.append(out)
    return rounds


def run(args: argparse.Namespace) -> dict:
    if args.split is not None:
        from bench._hop_split import split_loop_ticks

        return {"split": split_loop_ticks(args.split)}
    vs = variants(args)
    tmp = Path(tempfile.mkdtemp(prefix="hop-"))
    res: dict = {
        "variants": [v.name for v in vs],
        "count": args.count,
        "warmup": args.warmup,
        "period_ms": args.period_ms,
        "zenoh_runtime": {v.name: v.runtime for v in vs if v.runtime},
        "loadavg_start": Path("/proc/loadavg").read_text().strip(),
        "codec": codec_cost(),
    }
    try:
        raw, ends = run_rounds(vs, args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res["loadavg_end"] = Path("/proc/loadavg").read_text().strip()
    res["rounds"] = round_results(raw, ends)
    res["pairs"] = {
        name: {k: e[k] for k in ("codes", "failed", "startup_s", "threads")}
        | ({"stderr": e["stderr"]} if e["failed"] else {})
        for name, e in ends.items()
    }
    res["summary"] = summarise(res, vs)
    return res


def _progress(r: int, name: str, blocks: dict, pair: Pair) -> str:
    parts = [f"round {r} {name:<28}"]
    for mode, d in blocks.items():
        if d is not None:
            rtt = np.asarray(d["rtt_ns"], dtype=float) / 1e3
            parts.append(f"{mode} p50 {_pct(rtt, 50):.0f} p99 {_pct(rtt, 99):.0f} us")
    if pair.failed:
        parts.append(f"FAILED: {pair.failed[:200]}")
    return "  ".join(parts)


def report(res: dict) -> str:
    """Markdown tables, as they go into bench/README.md (:mod:`bench._hop_report`)."""
    return report_tables(res)
