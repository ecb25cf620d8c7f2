"""The shape of ``ncs inspect --json`` (``"format": "ncs-inspect/2"``), as types.

:func:`ncs.analysis.report.summarize` returns a :class:`Report`; tests/test_inspect.py checks
the JSON a real recording gives against these classes, every key and no other. New keys may
be added; a key keeps its name, type and meaning within a format version.

Conventions: times are integer ns unless the key says ``_s`` or ``_ms``; an absent value is
``null``; percentiles are numpy's default ("linear" interpolation between closest ranks),
``null`` without a sample. **Time**: a message's MCAP ``log_time`` is simulated time in
lockstep (``origin + t * tick_period``) and the wall clock in real time; its
``publish_time`` is always the wall clock of the node that sent it (docs/protocol.md, "Time
in a recording"). Keys named ``wall_*`` and the dates come from publish times; durations
and rates without ``wall`` from log times.
"""

from __future__ import annotations

from typing import TypedDict

FORMAT = "ncs-inspect/2"


class FileReport(TypedDict):
    """The container, as ``ros2 bag info`` describes it."""

    path: str
    size_bytes: int
    compression: list[str]  # the set of chunk compressions ("zstd", "" = none)
    truncated: bool  # no footer, or damage: the numbers cover the intact part
    warnings: list[str]
    profile: str | None  # the MCAP header's (null if unreadable)
    library: str | None
    chunks: int
    chunk_compression: dict[str, int]  # chunks per compression
    compressed_bytes: int  # the chunks' records as stored
    uncompressed_bytes: int  # ... and decompressed
    compression_ratio: float | None  # uncompressed / compressed (null without chunks)
    metadata: list[str]  # names of the metadata records, in file order
    attachments: int


class RecordingCheck(TypedDict):
    """The recorder's proof (metadata record ``recorder``); all null / empty for an
    in-process recording (nothing crossed a bus) or a file without the record."""

    complete: bool | None  # False also when the file does not read whole (damaged)
    damaged: bool  # truncated, or a chunk failed its CRC or decompression: see file.warnings
    count_check: str | None  # "ok" | "FAILED" | "incomplete"
    missing: list[str]  # node, topic, published and recorded counts
    nodes_without_final_status: list[str]
    stop_reason: str | None
    counted: int | None
    """Messages the recorder's check covered (``messages`` of its record): every message but
    its own final status and the log line that says it, which it writes after counting."""


class TopicReport(TypedDict):
    count: int
    rate_hz: float | None  # count / duration_s: per second of simulated time in lockstep
    schema: str
    encoding: str
    first_ns: int | None  # first and last log_time on the topic
    last_ns: int | None
    undecodable: int  # messages whose bytes do not parse as the schema (decoded types only)


class ChannelReport(TypedDict):
    """ChannelEvents over the whole run."""

    idle_slots: int
    deadline_misses: int
    events: dict[str, int]  # every ChannelEventKind by name


class Percentiles(TypedDict):
    p50: float | None
    p95: float | None
    max: float | None


class HopPercentiles(TypedDict):
    n: int  # the grants measured
    p50: float | None
    p99: float | None


class Hops(TypedDict):
    """When a real-time grant's messages went out, in ms after the start of its tick (the
    end of the tick, ``solve_deadline_ns``, minus one period: when the plant samples)."""

    measurement: HopPercentiles  # the plant sent x(t)
    reply: HopPercentiles  # the controller's solve ended (its stamp plus its solve time)
    deadline_ms: float | None  # a reply arriving later than this after the tick is a miss


class Window(TypedDict):
    """Ticks ``start_tick <= t < end_tick`` (end null: to the end); default start M."""

    start_tick: int
    end_tick: int | None


class Contraction(TypedDict):
    """Blocks whose bound ``V(x(t_b + M)) <= c V(x(t_b))`` was checked (start and end state
    recorded) and met (:mod:`ncs.analysis.contraction`), over the whole run."""

    checked: int
    met: int


class Starts(TypedDict):
    """Over the solves that report their starts (``stats.starts > 0``): how many starts each
    tried (controller_node/nlp.py), how many needed more than one, and the time after the
    first start (``stats.starts_time_ns``) over those."""

    solves: int
    mean: float | None
    max: int | None
    more_than_one: int
    extra_time_ms: Percentiles


class LoopReport(TypedDict):
    index: int  # position in RunStart.loops
    algorithm: int | None  # from the scenario in the metadata (null if absent or invalid)
    M: int | None
    N: int | None
    c: float | None
    states: int  # PlantState messages
    grants: int  # ticks whose Tick.granted holds the loop
    grants_used: int  # replies of kind SEQUENCE
    grants_idle: int  # replies of kind UNUSED_GRANT
    sequences_sent: int  # = grants_used
    dropped: int  # ChannelEvent DROP of the loop
    preempted: int  # ChannelEvent PREEMPTED: lost to higher-priority loops of its slot
    delayed: int  # ChannelEvent DELAY
    stale_sequences: int  # ChannelEvent STALE_SEQUENCE
    skipped_measurements: int  # measurements its SKIPPED_MEASUREMENT events cover
    diverged_at: int | None  # first tick whose state is not finite (DIVERGED event)
    underruns: int  # PlantStates whose input was a fallback ...
    fallback_zero: int  # ... u = 0
    fallback_hold: int  # ... the last input held
    solves: int  # replies with SolverStats
    infeasible_solves: int  # status neither OPTIMAL nor DEADLINE_CUT
    deadline_cuts: int  # solves cut at the end of their tick (real time)
    solver_time_ms: Percentiles
    starts: Starts
    guard_fallbacks: int  # replies whose stats.guard is set: the fallback went out instead
    guard_notes: list[str]  # the first three of them, "t=T: note" (controller_node/guard.py)
    window: Window
    max_abs_x: list[float | None]  # per state component over the window (null: not finite)
    cost: float | None  # sum of V(x(t)) over every recorded tick (null: not finite)
    cost_in_window: float | None
    final_tick: int | None  # tick and V of the last PlantState
    final_v: float | None
    contraction: Contraction | None  # null: Algorithm 3, or no scenario
    deadline_misses: int  # ChannelEvent DEADLINE_MISS (real time)
    lateness_ms: Percentiles  # of the misses that measured a lateness
    hops_ms: Hops | None  # real time only: the tool's own part of a grant's lateness


class NodeLine(TypedDict):
    node: str
    level: str  # "WARNING", "ERROR" or "FATAL"
    wall_ns: int  # when the node logged it
    message: str


class NodeLogs(TypedDict):
    """The nodes' log lines of level WARNING and above (a run that went well has none)."""

    warnings: int
    errors: int  # ERROR and FATAL
    first: list[NodeLine]  # the first NODE_LINES of them, in time order


class Report(TypedDict):
    format: str  # FORMAT
    file: FileReport
    run_id: str | None  # metadata record run, else the RunStart
    kind: str | None  # "bus" | "in-process"
    scenario: str | None  # path of the scenario file the run was started with
    mode: str | None  # "lockstep" | "realtime"
    seed: int | None  # as the run resolved it
    tick_period_ns: int | None
    deadline_fraction: float | None  # [run] of the recorded (resolved) scenario
    max_lead: int | None
    settings: dict[str, int | float | str]  # what the command line set over the file
    ticks: int  # Tick messages recorded (ticks started)
    ticks_planned: int | None  # metadata run.ticks
    ticks_done: int | None  # from the RunStop (null if none recorded)
    stop_reason: str | None
    log_time: str | None
    """``"simulated"`` or ``"wall"``: what the file's log_time is (metadata ``run``; null for
    a file that does not say, whose log_time is the wall clock)."""
    start_ns: int | None  # first and last log_time of any message
    end_ns: int | None
    duration_s: float  # (end_ns - start_ns) / 1e9: seconds of simulated time in lockstep
    wall_start_ns: int | None  # first and last publish_time: the wall clock
    wall_end_ns: int | None
    wall_duration_s: float  # (wall_end_ns - wall_start_ns) / 1e9
    start_utc: str | None  # wall_start_ns as ISO 8601 UTC to the ns ("...T10:52:31.1Z")
    end_utc: str | None
    messages: int  # messages read
    invalid_messages: int  # kept raw on <key>/_invalid topics
    versions: dict[str, str]  # metadata record versions
    recording: RecordingCheck
    topics: dict[str, TopicReport]
    channel: ChannelReport
    node_logs: NodeLogs
    loops: dict[str, LoopReport]
