"""The sweep's summary figure: integer period ticks and plain numbers on its log axes, read
back from the drawn figure of real sweep points."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ncs.sweep.figure import sweep_figure
from ncs.sweep.points import period_points, sequence_points
from ncs.sweep.runner import RunOptions, run_points
from ncs.sweep.sequences import access_sequences
from schemas import scenario as sc

ROOT = Path(__file__).resolve().parents[1]


def drawn_labels(axis) -> list[tuple[float, str]]:
    """``(location, text)`` of the tick labels drawn inside the axis' limits."""
    lo, hi = sorted(axis.get_view_interval())
    out = []
    for tick in axis.get_major_ticks() + axis.get_minor_ticks():
        loc, text = tick.get_loc(), tick.label1.get_text()
        if lo <= loc <= hi and tick.label1.get_visible() and text:
            out.append((loc, text))
    return out


def check_plain_log(axis) -> list[float]:
    """Every label is the plain number of its tick; the labelled values, sorted."""
    labels = drawn_labels(axis)
    for loc, text in labels:
        assert "$" not in text and "times" not in text and "\u00d7" not in text, text
        assert float(text) == pytest.approx(loc, rel=1e-9), (loc, text)
    return sorted(loc for loc, _ in labels)


@pytest.fixture(scope="module")
def period_results(tmp_path_factory):
    scenario = sc.load(ROOT / "scenarios" / "single-loop.toml")
    points = period_points(scenario, range(1, 7))
    out = tmp_path_factory.mktemp("sweep")
    outcome = run_points(points, RunOptions(out_dir=str(out), record=False))
    assert len(outcome.results) == 6
    return outcome.results


def test_period_axis_has_a_tick_per_period(period_results):
    fig = sweep_figure(period_results, mode="period", title="single-loop")
    fig.canvas.draw()
    ax_c, ax_x = fig.axes
    periods = [r.point.period for r in period_results]
    assert drawn_labels(ax_x.xaxis) == [(float(p), str(p)) for p in periods]
    for ax in (ax_c, ax_x):
        assert ax.get_yscale() == "log"
        values = check_plain_log(ax.yaxis)
        lo, hi = sorted(ax.yaxis.get_view_interval())
        # enough labels to read a value off: at least one per decade spanned, and two
        assert len(values) >= max(2, math.floor(math.log10(hi / lo))), values
    costs = [r.loops["reference"].cost for r in period_results]
    assert max(costs) / min(costs) > 10  # the cost axis spans more than a decade


def test_sequence_lengths_are_integers(tmp_path):
    scenario = sc.load(ROOT / "scenarios" / "three-loops.toml")
    seqs = access_sequences(3, 5, min_len=3)
    points = sequence_points(scenario, seqs)
    outcome = run_points(points, RunOptions(out_dir=str(tmp_path), record=False), jobs=2)
    fig = sweep_figure(outcome.results, mode="sequences", title="three-loops")
    fig.canvas.draw()
    ax_c, ax_x = fig.axes
    lengths = sorted({len(s) for s in seqs})
    assert drawn_labels(ax_x.xaxis) == [(float(k), str(k)) for k in lengths]
    for ax in (ax_c, ax_x):
        assert len(check_plain_log(ax.yaxis)) >= 2
    totals = [r.total_cost for r in outcome.results]
    assert max(totals) / min(totals) < 10  # under a decade: minor ticks carry the labels
