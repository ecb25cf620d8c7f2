"""The summary figure of a sweep: cost and late deviation against the period."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ncs.sweep.report import best_per_length
from ncs.sweep.runner import PointResult


def plot_png(path: str | Path, results: Sequence[PointResult], *, mode: str, title: str) -> None:
    """Summary figure: cost and late deviation against the period (Agg, no display)."""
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
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small")
    ax_x.set_xlabel("period (ticks)" if mode == "period" else "sequence length (ticks)")
    fig.savefig(str(path), dpi=110)
