"""The summary figure of a sweep: cost and late deviation against the period.

The period (or sequence length) axis has a tick at each integer swept and no others; the
log axes are labelled in plain numbers (``20``, ``0.01``, ``1e-05``, never ``6x10^0``),
with minor ticks labelled where the axis spans few decades (:func:`minor_leads`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ncs.sweep.report import best_per_length
from ncs.sweep.runner import PointResult


def plain(v: float) -> str:
    """A tick label as a plain number: ``20``, ``0.01``, ``1e-05`` (never mathtext)."""
    return f"{v:g}"


def minor_leads(decades: float) -> frozenset[int]:
    """Which minor ticks ``k x 10^e`` a log axis spanning ``decades`` labels: every one below
    one decade, 2 and 5 below three, none beyond (the majors are enough)."""
    if decades < 1.0:
        return frozenset(range(2, 10))
    if decades < 3.0:
        return frozenset({2, 5})
    return frozenset()


def plain_log_axis(axis: Any) -> None:
    """Label a log ``axis`` with plain numbers, its minor ticks as :func:`minor_leads` says
    (decided when drawn, from the axis' limits)."""
    from matplotlib.ticker import FuncFormatter

    def minor(v: float, _pos: int | None) -> str:
        lo, hi = sorted(axis.get_view_interval())
        if lo <= 0 or v <= 0:
            return ""
        lead = round(v / 10 ** math.floor(math.log10(v) + 1e-9))
        return plain(v) if lead in minor_leads(math.log10(hi / lo)) else ""

    axis.set_major_formatter(FuncFormatter(lambda v, _pos: plain(v)))
    axis.set_minor_formatter(FuncFormatter(minor))


def sweep_figure(results: Sequence[PointResult], *, mode: str, title: str) -> Any:
    """The summary Figure (Agg canvas): cost and late deviation against the period."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax_c, ax_x = fig.subplots(2, 1, sharex=True)
    names = list(results[0].loops) if results else []
    if mode == "period":
        for name in names:
            ps = [r.point.period for r in results]
            cost = [r.loops[name].cost for r in results]
            dev = [r.loops[name].max_abs_x for r in results]
            (line,) = ax_c.plot(ps, cost, "-", label=name)
            ax_x.plot(ps, dev, "-", color=line.get_color())
            for r, c, d in zip(results, cost, dev, strict=True):
                mk = "o" if r.loops[name].stable else "x"
                ax_c.plot([r.point.period], [c], mk, color=line.get_color())
                ax_x.plot([r.point.period], [d], mk, color=line.get_color())
        ax_c.set_ylabel("closed-loop cost  sum V(x(t))")
        ax_x.set_ylabel("max |x| after the transient")
        ax_c.set_title(title + "   (o stable, x unstable)")
    else:
        ks = [r.point.period for r in results]
        ax_c.plot(ks, [r.total_cost for r in results], ".", color="0.6", label="all sequences")
        best = best_per_length(results)
        bk = list(best)
        ax_c.plot(bk, [best[k][0].total_cost for k in bk], "o-", label="best per length")
        for name in names:
            ax_x.plot(bk, [best[k][0].loops[name].max_abs_x for k in bk], "o-", label=name)
        ax_c.set_ylabel("total closed-loop cost")
        ax_x.set_ylabel("max |x| after the transient\n(best sequence per length)")
        ax_c.set_title(title)
    for ax in (ax_c, ax_x):
        ax.set_yscale("log")
        plain_log_axis(ax.yaxis)
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small")
    periods = sorted({r.point.period for r in results})
    if periods:
        from matplotlib.ticker import FixedLocator, MaxNLocator

        ax_x.xaxis.set_major_locator(
            FixedLocator(periods) if len(periods) <= 16 else MaxNLocator(integer=True)
        )
        ax_x.xaxis.set_major_formatter(lambda v, _pos: f"{v:.0f}")
    ax_x.set_xlabel("period (ticks)" if mode == "period" else "sequence length (ticks)")
    return fig


def plot_png(path: str | Path, results: Sequence[PointResult], *, mode: str, title: str) -> None:
    """Write the summary figure to ``path`` (PNG, Agg, no display)."""
    sweep_figure(results, mode=mode, title=title).savefig(str(path), dpi=110)
