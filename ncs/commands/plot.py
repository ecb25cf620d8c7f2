"""``ncs plot RUN.mcap --loop NAME``: a paper figure of a loop (``--compare`` several)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ncs.commands.argtypes import tick_window
from ncs.commands.common import add_partial_flag
from ncs.viz.figures import DPI, WIDTH_IN, plot_recording
from schemas.errors import ConfigError


def _height(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a height in inches, got {text!r}") from None
    if not 1.0 <= v <= 20.0:
        raise argparse.ArgumentTypeError(f"height {v:g} in: expected 1 to 20 inches")
    return v


def _dpi(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected dots per inch, got {text!r}") from None
    if not 50 <= v <= 1200:
        raise argparse.ArgumentTypeError(f"dpi {v}: expected 50 to 1200")
    return v


def register(sub: Any) -> None:
    sizes = ", ".join(f"{k} {v:g} in" for k, v in WIDTH_IN.items())
    p = sub.add_parser(
        "plot",
        description="A figure of states x_i(t), inputs u_j(t) and V(x(t)) with the "
        "contraction bound c V(x(t_b)) at each block end t_b + M (met, or violated: a "
        "cross), block starts as dashed lines. Components are numbered from 0, as in the "
        "CSV and the scenario's expressions.",
    )
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--loop", metavar="NAME", help="the loop to plot (default: the recording's only loop)"
    )
    g.add_argument("--compare", metavar="A,B,...", help="several loops side by side")
    p.add_argument(
        "-o",
        "--out",
        type=Path,
        metavar="FIG",
        help="output file; its extension picks the format: .png, .pdf, .svg, .eps "
        "(default: RUN-<loop>.png beside RUN)",
    )
    p.add_argument(
        "--size",
        choices=sorted(WIDTH_IN),
        help=f"printed width ({sizes}; default column, page with --compare); fonts are "
        "8 and 7 pt at that size",
    )
    p.add_argument(
        "--height", type=_height, metavar="IN", help="figure height in inches (default: by size)"
    )
    p.add_argument(
        "--window",
        type=tick_window,
        metavar="A:B",
        help="show ticks A <= t < B (A: or :B leave an end open)",
    )
    p.add_argument("--dpi", type=_dpi, default=DPI, help=f"PNG resolution (default {DPI})")
    add_partial_flag(p, "plots its intact part")
    p.set_defaults(func=cmd_plot)


def cmd_plot(args: argparse.Namespace) -> int:
    loops: list[str] | None = None
    if args.loop:
        loops = [args.loop]
    elif args.compare is not None:
        loops = [n.strip() for n in args.compare.split(",") if n.strip()]
        if not loops:
            raise ConfigError("--compare: name at least one loop")
    size = args.size or ("page" if loops and len(loops) > 1 else "column")
    written = plot_recording(
        args.recording,
        loops,
        args.out,
        size=size,
        height_in=args.height,
        window=args.window,
        dpi=args.dpi,
        partial=args.partial,
    )
    print(f"wrote {written}")
    return 0
