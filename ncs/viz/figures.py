"""A static figure of a loop's states over ticks, for reports.

In the style of the paper's figures: every state component ``x_i(t)`` over the tick ``t``
with its own marker (circle, square, triangle, ...) joined by thin lines; light vertical
lines mark block starts (ticks of SEQUENCE replies of problem ``OCP-1``). ``--compare A,B,...``
stacks one such panel per loop in one figure, sharing both axes so that the loops compare at
a glance. The figure is drawn with matplotlib's Agg backend (no display needed); its size in
pixels is exactly ``--size`` (default 1000x600, or 1000 x 320 per loop when comparing).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ncs.analysis.columns import LoopData, RunData, block_starts
from ncs.analysis.run import read_run
from schemas.errors import ConfigError

log = logging.getLogger(__name__)

MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">")
COLORS = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#9467bd",
    "#ff7f0e",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
DEFAULT_WIDTH_PX = 1000
DEFAULT_HEIGHT_PX = 600
COMPARE_PANEL_HEIGHT_PX = 320
DPI = 100


def _panel(ax: Any, lp: LoopData, *, title: str, markers: bool = True) -> None:
    st = lp.states
    for i in range(st.x.shape[1] if st.x.ndim == 2 else 0):
        ax.plot(
            st.t,
            st.x[:, i],
            linestyle="-",
            linewidth=0.8,
            color=COLORS[i % len(COLORS)],
            marker=MARKERS[i % len(MARKERS)] if markers else None,
            markersize=4,
            markerfacecolor="none",
            markeredgewidth=0.9,
            label=f"$x_{{{i + 1}}}$",
        )
    for t in block_starts(lp.replies).tolist():
        ax.axvline(t, color="0.85", linewidth=0.6, zorder=0)
    ax.axhline(0.0, color="0.6", linewidth=0.6, zorder=0)
    ax.set_title(title, fontsize=10)
    ax.set_ylabel("$x_i(t)$")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.legend(loc="upper right", fontsize=8, ncols=max(1, min(5, st.x.shape[1])))


def _title(lp: LoopData) -> str:
    spec = lp.spec
    if spec is None:
        return lp.name
    extra = f", N = {spec.N}" if spec.algorithm == 3 else ""
    return f"{lp.name}: Algorithm {spec.algorithm}, M = {spec.M}{extra}"


def figure(
    run: RunData, loops: Sequence[str], *, size_px: tuple[int, int] | None = None, dpi: int = DPI
) -> Any:
    """A matplotlib Figure (Agg canvas) with one panel per loop in ``loops``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    missing = [n for n in loops if n not in run.loops]
    if missing:
        raise ConfigError(
            f"{run.path}: no loop named {', '.join(map(repr, missing))} "
            f"(loops: {', '.join(run.loops) or 'none'})"
        )
    empty = [n for n in loops if len(run.loops[n].states) == 0]
    if empty:
        raise ConfigError(f"{run.path}: loop {', '.join(empty)} has no recorded PlantState")
    if size_px is None:
        size_px = (
            DEFAULT_WIDTH_PX,
            DEFAULT_HEIGHT_PX if len(loops) == 1 else COMPARE_PANEL_HEIGHT_PX * len(loops),
        )
    w, h = size_px
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(loops), 1, sharex=True, sharey=True, squeeze=False)[:, 0]
    for ax, name in zip(axes, loops, strict=True):
        _panel(ax, run.loops[name], title=_title(run.loops[name]))
    axes[-1].set_xlabel("tick $t$")
    if run.truncated:
        fig.suptitle(
            "truncated recording: only its intact part is shown", color="#d62728", fontsize=9
        )
    return fig


def plot_recording(
    path: str | Path,
    loops: Sequence[str],
    out: str | Path,
    *,
    size_px: tuple[int, int] | None = None,
    dpi: int = DPI,
) -> Path:
    """Write the figure of ``loops`` in the recording ``path`` to ``out`` (PNG, SVG, PDF)."""
    run = read_run(path, kinds={"state", "reply", "run_start"}, loops=set(loops))
    fig = figure(run, loops, size_px=size_px, dpi=dpi)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out
