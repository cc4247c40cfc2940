"""A study report's figure of one measure (server/figures/study.py), read back from the
matplotlib objects: each participant's grey line across the conditions, the mean in blue,
a box per condition of every trial's value, and the mean with its 95% interval by position."""

from __future__ import annotations

import base64
from typing import Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import to_hex

from server.figures.canvas import TRIAL_COLOURS, Z_COLOUR
from server.figures.study import LINE_COLOUR, REPORT_DPI, measure_figure, measure_png


def block(**over: Any) -> dict[str, Any]:
    m: dict[str, Any] = {
        "unit": "s",
        "conditions": {"no-delay": {"mean": 2.0}, "delay $1": {"mean": 3.5}},
        "participants": {"no-delay": {"p1": 1.0, "p2": 3.0}, "delay $1": {"p1": 4.0}},
        "values": {"no-delay": [1.0, 3.0], "delay $1": [3.0, 4.0, 5.0]},
        "positions": [
            {"position": 1, "mean": 2.0, "ci": [1.0, 3.5]},
            {"position": 2, "mean": 3.0, "ci": None},
            {"position": 3, "mean": None, "ci": None},
        ],
    }
    m.update(over)
    return m


def test_three_panels_of_the_reports_size_and_resolution() -> None:
    fig = measure_figure("time", block())
    assert tuple(fig.get_size_inches()) == (10.0, 3.0) and fig.dpi == REPORT_DPI
    ax_p, ax_b, ax_o = fig.axes
    assert [a.get_title() for a in fig.axes] == [
        "per participant",
        "per condition (every trial)",
        "by position (mean, 95% CI)",
    ]
    assert ax_p.get_ylabel() == "time [s]"
    assert ax_o.get_xlabel() == "position in the session"
    for ax in (ax_p, ax_b):
        assert [t.get_text() for t in ax.get_xticklabels()] == ["no-delay", r"delay \$1"]
        assert list(ax.get_xticks()) == [0, 1]
        assert ax.get_xlim() == (-0.5, 1.5)
    for ax in fig.axes:  # the house style: a grid, no top or right spine
        assert not ax.spines["top"].get_visible() and not ax.spines["right"].get_visible()


def test_a_grey_line_per_participant_across_the_conditions_then_the_mean() -> None:
    fig = measure_figure("time", block())
    ax_p = fig.axes[0]
    p1, p2, mean = ax_p.lines
    np.testing.assert_array_equal(p1.get_xydata(), [[0, 1.0], [1, 4.0]])
    np.testing.assert_array_equal(p2.get_xydata(), [[0, 3.0]])  # p2 only ran no-delay
    for ln in (p1, p2):
        assert (to_hex(ln.get_color()), ln.get_linewidth(), ln.get_marker()) == (
            LINE_COLOUR,
            0.9,
            "o",
        )
        assert ln.get_markersize() == 3
    np.testing.assert_array_equal(mean.get_xydata(), [[0, 2.0], [1, 3.5]])
    assert (mean.get_marker(), mean.get_linestyle()) == ("o", "-")
    assert (to_hex(mean.get_color()), mean.get_linewidth(), mean.get_label()) == (
        Z_COLOUR,
        2.0,
        "mean",
    )
    assert mean.get_markersize() == 5
    legend = ax_p.get_legend()
    assert legend is not None and [t.get_text() for t in legend.get_texts()] == ["mean"]


def test_a_condition_without_a_mean_is_left_out_of_the_mean_line() -> None:
    m = block(conditions={"no-delay": {"mean": None}, "delay $1": {"mean": 3.5}})
    fig = measure_figure("time", m)
    np.testing.assert_array_equal(fig.axes[0].lines[-1].get_xydata(), [[1, 3.5]])
    none = block(conditions={"no-delay": {"mean": None}, "delay $1": {"mean": None}})
    ax_p = measure_figure("time", none).axes[0]
    assert len(ax_p.lines) == 2 and ax_p.get_legend() is None


def test_a_box_per_condition_of_every_trials_value() -> None:
    ax_b = measure_figure("time", block()).axes[1]
    medians = [ln for ln in ax_b.lines if to_hex(ln.get_color()) == TRIAL_COLOURS[1]]
    xy = [np.asarray(ln.get_xydata()) for ln in medians]
    assert [float(d[:, 1].mean()) for d in xy] == [2.0, 4.0]
    assert [float(d[:, 0].mean()) for d in xy] == [0.0, 1.0]
    # the box is 0.5 wide around its position
    assert [float(np.ptp(d[:, 0])) for d in xy] == [0.5, 0.5]


def test_no_values_draw_no_boxes() -> None:
    m = block(values={"no-delay": [], "delay $1": []})
    assert len(measure_figure("time", m).axes[1].lines) == 0


def test_a_measure_without_a_unit_has_its_name_alone() -> None:
    assert measure_figure("sure $x", block(unit=None)).axes[0].get_ylabel() == r"sure \$x"
    m = block()
    del m["unit"]
    assert measure_figure("sure", m).axes[0].get_ylabel() == "sure"


def test_the_mean_by_position_with_its_interval() -> None:
    ax_o = measure_figure("time", block()).axes[2]
    (line,) = ax_o.lines[:1]
    np.testing.assert_array_equal(line.get_xydata(), [[1, 2.0], [2, 3.0]])  # 3 has no mean
    assert to_hex(line.get_color()) == Z_COLOUR
    assert list(ax_o.get_xticks()) == [1, 2]
    (bars,) = ax_o.collections
    assert isinstance(bars, LineCollection)
    segs = [s.tolist() for s in bars.get_segments()]
    assert segs == [[[1.0, 1.0], [1.0, 3.5]], [[2.0, 3.0], [2.0, 3.0]]]  # no CI: no bar
    caps = ax_o.lines[1:]
    assert caps and all(ln.get_markersize() == 6.0 for ln in caps)  # capsize 3 -> 2*3 pt


def test_no_position_with_a_mean_draws_nothing_there() -> None:
    m = block(positions=[{"position": 1, "mean": None, "ci": None}])
    ax_o = measure_figure("time", m).axes[2]
    assert len(ax_o.lines) == 0 and len(ax_o.collections) == 0


def test_the_png_is_the_figure_as_base64() -> None:
    data = base64.b64decode(measure_png("time", block()), validate=True)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (w, h) == (10 * REPORT_DPI, 3 * REPORT_DPI)


def test_the_fixed_layout_puts_the_panels_side_by_side_in_small_type() -> None:
    fig = measure_figure("time", block())
    sp = fig.subplotpars
    assert (sp.left, sp.right, sp.bottom, sp.top, sp.wspace) == (0.07, 0.99, 0.16, 0.9, 0.28)
    ax_p, _, ax_o = fig.axes
    boxes = [a.get_position() for a in fig.axes]
    assert boxes[0].x1 < boxes[1].x0 and boxes[1].x1 < boxes[2].x0  # one row, left to right
    assert [round(b.y0, 9) for b in boxes] == [0.16] * 3
    assert [a.title.get_fontsize() for a in fig.axes] == [9, 9, 9]
    assert ax_p.yaxis.label.get_fontsize() == 8 and ax_o.xaxis.label.get_fontsize() == 8
    legend = ax_p.get_legend()
    assert legend is not None and legend.get_texts()[0].get_fontsize() == 7
    assert not legend.get_frame_on() and getattr(legend, "_loc") == 0  # noqa: B009 (loc "best")
    assert ax_p.lines[-1].get_linestyle() == "-"


def test_the_position_line_is_drawn_with_its_markers() -> None:
    line = measure_figure("time", block()).axes[2].lines[0]
    assert (line.get_linestyle(), line.get_marker()) == ("-", "o")
    assert (line.get_linewidth(), line.get_markersize()) == (1.2, 4)
