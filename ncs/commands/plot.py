"""``ncs plot RUN.mcap --loop NAME``: a static figure of a loop (``--compare`` several)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ncs.viz.figures import (
    COMPARE_PANEL_HEIGHT_PX,
    DEFAULT_HEIGHT_PX,
    DEFAULT_WIDTH_PX,
    DPI,
    plot_recording,
)
from schemas.errors import ConfigError


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    try:
        size = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels, got {text!r}") from None
    if not sep or min(size) < 50 or max(size) > 20000:
        raise argparse.ArgumentTypeError(f"size {text!r} must be WxH with 50 <= W, H <= 20000")
    return size


def register(sub: Any) -> None:
    p = sub.add_parser("plot", help="static figure of a loop's states (or several: --compare)")
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--loop", metavar="NAME", help="the loop to plot")
    g.add_argument("--compare", metavar="A,B,...", help="several loops, one panel each")
    p.add_argument(
        "-o",
        "--out",
        type=Path,
        metavar="FIG.png",
        help="output file, .png/.svg/.pdf (default: RUN-<loop>.png beside RUN)",
    )
    p.add_argument(
        "--size",
        type=_size,
        metavar="WxH",
        help=f"figure size in pixels (default {DEFAULT_WIDTH_PX}x{DEFAULT_HEIGHT_PX};"
        f" {DEFAULT_WIDTH_PX}x{COMPARE_PANEL_HEIGHT_PX} per loop with --compare)",
    )
    p.add_argument("--dpi", type=int, default=DPI, help=f"dots per inch (default {DPI})")
    p.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> int:
    loops = [args.loop] if args.loop else [n.strip() for n in args.compare.split(",") if n.strip()]
    if not loops:
        raise ConfigError("--compare: name at least one loop")
    out = args.out or args.recording.with_name(f"{args.recording.stem}-{'+'.join(loops)}.png")
    written = plot_recording(args.recording, loops, out, size_px=args.size, dpi=args.dpi)
    print(f"wrote {written}")
    return 0
