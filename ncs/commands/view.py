"""``ncs view RUN.mcap``: a recording in the Rerun viewer, or saved as ``.rrd`` (headless)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ncs.viz.rerun import view_recording
from ncs.viz.viewer import has_display, no_display_error
from schemas.errors import ConfigError

# --------------------------------------------------------------------------- command line


def register(sub: Any) -> None:
    p = sub.add_parser("view", help="show a recording in the Rerun viewer (or save an .rrd)")
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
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
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    if args.save is not None and args.save.suffix != ".rrd":
        raise ConfigError(f"--save {args.save}: the file name must end in .rrd")
    if args.save is None and args.connect is None and not has_display():
        raise no_display_error()  # before reading the recording: fail at once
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
