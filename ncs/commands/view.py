"""``ncs view RUN.mcap``: a recording in the Rerun viewer, saved as ``.rrd`` (headless), or
every tab of its view rendered to PNG by a headless viewer (``--png DIR``)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path
from typing import Any

from ncs.analysis.load import read_run
from ncs.analysis.report import require_whole
from ncs.commands.common import add_partial_flag
from ncs.viz.rerun import view_recording
from ncs.viz.viewer import has_display, no_display_error
from schemas.errors import ConfigError

log = logging.getLogger("ncs")

DEFAULT_SIZE = (1600, 1000)

# --------------------------------------------------------------------------- command line


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    try:
        size = int(w), int(h)
    except ValueError:
        size = (0, 0)
    if not sep or min(size) < 400 or max(size) > 8000:
        raise argparse.ArgumentTypeError(f"size {text!r} must be WxH with 400 <= W, H <= 8000")
    return size


def register(sub: Any) -> None:
    p = sub.add_parser(
        "view",
        description="Show a recording in the Rerun viewer (overview tab: log10 V of every "
        "loop, channel lanes, the run in a table; one tab per loop: states, input, the fs-CLF "
        "checks, the loop's channel lanes, solver time). --save writes an .rrd without a "
        "viewer; --png renders every tab to DIR/<name>-<tab>.png with a headless viewer (no "
        "display needed, a Vulkan driver is: apt-get install mesa-vulkan-drivers libvulkan1).",
    )
    p.add_argument(
        "recording",
        type=Path,
        help="MCAP file written by ncs run or ncs simulate (--png also takes an .rrd)",
    )
    p.add_argument(
        "--save",
        type=Path,
        metavar="OUT.rrd",
        help="write a Rerun recording instead of spawning a viewer (headless)",
    )
    p.add_argument(
        "--connect",
        metavar="URL",
        help="send to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    p.add_argument(
        "--png",
        type=Path,
        metavar="DIR",
        help="render every tab to DIR/<recording>-<tab>.png with a headless viewer",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="serve the recording for Foxglove's player instead (play, pause, seek, speed; "
        "default 127.0.0.1:8765; in Foxglove: Open connection, Foxglove WebSocket) until "
        "Ctrl-C; needs the foxglove extra",
    )
    p.add_argument(
        "--size",
        type=_size,
        default=DEFAULT_SIZE,
        metavar="WxH",
        help=f"window size for --png, in points (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})",
    )
    add_partial_flag(p, "shows its intact part")
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    if args.foxglove is not None:
        if args.save is not None or args.connect is not None or args.png is not None:
            raise ConfigError("--foxglove serves the recording by itself: give it alone")
        _require_whole(args)
        return _foxglove(args)
    if args.save is not None and args.save.suffix != ".rrd":
        raise ConfigError(f"--save {args.save}: the file name must end in .rrd")
    if args.png is not None:
        if args.save is not None or args.connect is not None:
            raise ConfigError("--png renders by itself: give it without --save and --connect")
        _require_whole(args)
        return _render(args)
    if args.recording.suffix == ".rrd":
        raise ConfigError(f"{args.recording}: open an .rrd with `rerun {args.recording}`")
    if args.save is None and args.connect is None and not has_display():
        raise no_display_error()  # before reading the recording: fail at once
    _require_whole(args)
    info = view_recording(args.recording, save=args.save, connect=args.connect)
    rows = sum(info["rows"].values())
    where = (
        ", ".join(x for x in (str(args.save) if args.save else "", args.connect or "") if x)
        or "a spawned viewer"
    )
    print(
        f"{info['messages']} messages -> {rows} rows in {len(info['rows'])} entities, "
        f"{info['seconds']:.2f} s, to {where}"
    )
    return 0


def _require_whole(args: argparse.Namespace) -> None:
    """What is shown is the whole run, or ``--partial`` said that a part will do: one pass
    over the file that decodes nothing, before a viewer or server is started."""
    if args.recording.suffix != ".rrd":
        require_whole(read_run(args.recording, kinds=()), partial=args.partial, doing="view")


def _render(args: argparse.Namespace) -> int:
    from ncs.viz.render import render_tabs

    result = render_tabs(args.recording, args.png, size=args.size)
    for tab, path in zip(result.tabs, result.pngs, strict=True):
        if not args.quiet:
            print(f"{tab:>20}  {path}")
    for view, problems in result.reports.items():
        log.warning("view %r: %s", view, "; ".join(problems))
    print(f"{len(result.pngs)} tabs rendered in {result.seconds:.1f} s")
    return 0


def _foxglove(args: argparse.Namespace) -> int:
    from ncs.viz.foxglove_player import SUBPROTOCOL, serve

    if not args.recording.is_file():
        raise ConfigError(f"{args.recording}: no such file")

    def ready(url: str) -> None:
        print(
            f"ncs view: {args.recording} for Foxglove's player at {url} (Open connection, "
            f"Foxglove WebSocket; {SUBPROTOCOL}); Ctrl-C stops",
            file=sys.stderr,
            flush=True,
        )

    def on_term(signum: int, _frame: object) -> None:  # SIGTERM stops it as Ctrl-C does
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        serve(args.recording, args.foxglove, on_ready=ready)
    except KeyboardInterrupt:  # the way a server is stopped: not a failure
        print("ncs view: stopped", file=sys.stderr)
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0
