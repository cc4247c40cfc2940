"""Two trials compared (server/figures/comparison.py), read back from the matplotlib objects:
both z curves in their trial's colour, each arrival marked on the time axes, and the table
of measures, formatted with their units."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from matplotlib.colors import to_hex

from server import headless
from server.figures.canvas import REF_COLOUR, TRIAL_COLOURS
from server.figures.comparison import _fmt, comparison
from server.figures.recorded import Recorded
from server.scenario import Scenario
from tests.servers import FAST


def recorded(label: str, duration: float = 3.0, **tables: Any) -> Recorded:
    data = {**FAST, "sim": {**FAST["sim"], "duration": duration}, **tables}
    result = headless.run(Scenario.parse(data))
    return Recorded(result.rows, result.summary, label)


@pytest.fixture(scope="module")
def pair() -> tuple[Recorded, Recorded]:
    # Both arrive (gain 3 toward q_r 0.36 m away, a = 4): at 3.56 s, and delayed at 4.37 s.
    graph = {"a": 4.0, "b": 1.0}
    fast = recorded("no delay", 5.0, channel={"kind": "scattering", "delay": 0.0}, graph=graph)
    slow = recorded("delay $", 5.0, channel={"kind": "scattering", "delay": 0.3}, graph=graph)
    return fast, slow


def test_a_measure_is_shown_with_its_unit() -> None:
    assert _fmt(None, " s") == "not reached"
    assert _fmt(7) == "7" and _fmt(7, " s") == "7"  # counts as they are
    assert _fmt(True) == "1.0"
    assert _fmt(2.345, " s") == "2.3 s" and _fmt(0.12345, " m/s", 3) == "0.123 m/s"


def test_both_z_curves_in_their_colours_and_q_r(pair: tuple[Recorded, Recorded]) -> None:
    a, b = pair
    fig = comparison(a, b)
    assert tuple(fig.get_size_inches()) == (10.0, 7.2)
    ax_xy, *_, ax_tab = fig.axes
    z_a, a0, a1, z_b, b0, b1, dot = ax_xy.lines
    np.testing.assert_array_equal(z_a.get_xydata(), a.z)
    np.testing.assert_array_equal(z_b.get_xydata(), b.z)
    assert [to_hex(ln.get_color()) for ln in (z_a, a1)] == [TRIAL_COLOURS[0]] * 2
    assert [to_hex(ln.get_color()) for ln in (z_b, b1)] == [TRIAL_COLOURS[1]] * 2
    assert (z_a.get_linewidth(), z_a.get_label()) == (1.5, "$z$: no delay")
    assert z_b.get_label() == r"$z$: delay \$"
    assert list(a0.get_xydata()[0]) == list(a.z[0]) and a0.get_marker() == "o"
    assert a0.get_markeredgecolor() == TRIAL_COLOURS[0] and a0.get_markerfacecolor() == "none"
    assert list(b1.get_xydata()[0]) == list(b.z[-1]) and b1.get_marker() == "x"
    assert b1.get_markeredgewidth() == 1.5 and b0.get_markersize() == b1.get_markersize() == 7
    assert dot.get_color() == REF_COLOUR and list(dot.get_xydata()[0]) == [2.3, 1.4]
    assert (ax_xy.get_xlabel(), ax_xy.get_ylabel()) == ("x [m]", "y [m]")
    assert ax_xy.get_title() == "trajectories of $z$"
    assert ax_xy.get_legend()._loc == 4  # lower right
    assert fig.get_suptitle() == r"no delay vs delay \$"
    assert not ax_tab.axison


def test_a_second_reference_is_drawn_when_it_differs(pair: tuple[Recorded, Recorded]) -> None:
    a, _ = pair
    other = recorded("elsewhere", reference={"position": [2.4, 1.5], "tolerance": 0.05})
    ax = comparison(a, other).axes[0]
    dots = [ln for ln in ax.lines if ln.get_color() == REF_COLOUR]
    assert [list(d.get_xydata()[0]) for d in dots] == [[2.3, 1.4], [2.4, 1.5]]


def test_the_errors_and_inputs_over_time_mark_each_arrival(pair: tuple[Recorded, Recorded]) -> None:
    a, b = pair
    fig = comparison(a, b)
    _, ax_e, ax_ux, ax_uy, _ = fig.axes
    arrivals = [float(tr.metrics["arrival_time"]) for tr in pair]
    assert arrivals == [3.56, 4.37]
    error_a, error_b = ax_e.lines[0], ax_e.lines[2]
    np.testing.assert_array_equal(error_a.get_ydata(), np.maximum(a.error, 1e-4))
    np.testing.assert_array_equal(error_b.get_xydata()[:, 0], b.t)
    assert (error_a.get_label(), error_b.get_label()) == ("no delay", r"delay \$")
    for ax in (ax_e, ax_ux, ax_uy):
        marks = [
            (float(ln.get_xdata()[0]), to_hex(ln.get_color()))
            for ln in ax.lines
            if ln.get_linestyle() == ":"
        ]
        assert marks == [(arrivals[0], TRIAL_COLOURS[0]), (arrivals[1], TRIAL_COLOURS[1])]
        assert ax.get_xlim() == (0.0, pytest.approx(4.99))
    ux = [ln for ln in ax_ux.lines if ln.get_linestyle() == "-" and len(ln.get_xdata()) > 2]
    np.testing.assert_array_equal(ux[0].get_ydata(), a.u[:, 0])
    np.testing.assert_array_equal(ux[1].get_ydata(), b.u[:, 0])
    uy = [ln for ln in ax_uy.lines if ln.get_linestyle() == "-" and len(ln.get_xdata()) > 2]
    np.testing.assert_array_equal(uy[1].get_ydata(), b.u[:, 1])
    notes = [t.get_text() for t in ax_e.texts]
    assert notes == [f"{arrivals[0]:.0f} s", f"{arrivals[1]:.0f} s"]
    assert [to_hex(t.get_color()) for t in ax_e.texts] == list(TRIAL_COLOURS)
    tolerance = [ln for ln in ax_e.lines if ln.get_label() == "tolerance"]
    assert len(tolerance) == 1 and list(tolerance[0].get_ydata()) == [0.05, 0.05]
    assert tolerance[0].get_linestyle() == "--" and ax_e.get_yscale() == "log"
    assert ax_e.get_title() == "largest robot error (dotted: arrival)"
    assert ax_e.get_xlabel() == "t [s]" and ax_e.get_ylabel() == "max$_i\\,|q_i - q_r|$ [m]"
    assert [ax_ux.get_ylabel(), ax_uy.get_ylabel()] == ["$u_{h,x}$ [m/s]", "$u_{h,y}$ [m/s]"]
    assert [ax_ux.get_title(), ax_uy.get_title()] == ["human input, x", "human input, y"]
    assert ax_ux.get_xlabel() == ax_uy.get_xlabel() == "t [s]"
    for ax in (ax_ux, ax_uy):
        zero = [ln for ln in ax.lines if to_hex(ln.get_color()) == "#bbbbbb"]
        assert len(zero) == 1 and list(zero[0].get_ydata()) == [0.0, 0.0]


def test_a_trial_that_never_arrives_is_not_reached_and_unmarked() -> None:
    a = recorded("short", duration=0.2)
    b = recorded("longer", duration=0.4)
    fig = comparison(a, b)
    _, ax_e, ax_ux, _, ax_tab = fig.axes
    assert not [ln for ln in ax_e.lines if ln.get_linestyle() == ":"] and not ax_e.texts
    assert ax_ux.get_xlim() == (0.0, pytest.approx(0.39))  # the longer of the two
    (table,) = ax_tab.tables
    cells = {k: c.get_text().get_text() for k, c in table.get_celld().items()}
    assert cells[(1, 0)] == "not reached" and cells[(2, 1)] == "not reached"


def test_the_table_of_measures(pair: tuple[Recorded, Recorded]) -> None:
    a, b = pair
    (table,) = comparison(a, b).axes[-1].tables
    cells = {k: c.get_text().get_text() for k, c in table.get_celld().items()}
    assert [cells[(0, c)] for c in range(5)] == [
        "arrival time",
        "z arrival time",
        "input variation",
        "reversals",
        "input integral",
    ]
    for row, tr in ((1, a), (2, b)):
        m = tr.metrics
        assert [cells[(row, c)] for c in range(-1, 5)] == [
            tr.label.replace("$", r"\$"),
            f"{m['arrival_time']:.1f} s",
            f"{m['z_arrival_time']:.1f} s",
            f"{m['input_variation']:.3f} m/s",
            str(m["input_reversals"]),
            f"{m['input_integral']:.2f} m",
        ]
        label = table.get_celld()[(row, -1)].get_text()
        assert to_hex(label.get_color()) == TRIAL_COLOURS[row - 1]
    assert {to_hex(c.get_edgecolor()) for c in table.get_celld().values()} == {"#cccccc"}
    assert table.get_celld()[(1, 0)].get_text().get_fontsize() == 8


def test_a_trial_compared_with_itself_is_named_twice(pair: tuple[Recorded, Recorded]) -> None:
    a, _ = pair
    fig = comparison(a, a)
    labels = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
    assert labels[:2] == ["no delay", "no delay (2)"]
    assert fig.get_suptitle() == "no delay vs no delay (2)"


def test_the_layout_two_rows_of_plots_over_the_table(pair: tuple[Recorded, Recorded]) -> None:
    a, b = pair
    fig = comparison(a, b)
    ax_xy, ax_e, ax_ux, ax_uy, _ = fig.axes
    spec = ax_xy.get_subplotspec().get_gridspec()
    assert (spec.nrows, spec.ncols) == (3, 2) and spec.get_height_ratios() == [1.25, 1.0, 0.42]
    where = {
        name: (list(ax.get_subplotspec().rowspan), list(ax.get_subplotspec().colspan))
        for name, ax in zip(("xy", "e", "ux", "uy", "tab"), fig.axes, strict=True)
    }
    assert where == {
        "xy": ([0], [0]),
        "e": ([0], [1]),
        "ux": ([1], [0]),
        "uy": ([1], [1]),
        "tab": ([2], [0, 1]),
    }
    assert ax_uy.get_shared_x_axes().joined(ax_ux, ax_uy)
    assert ax_uy.get_shared_y_axes().joined(ax_ux, ax_uy)
    assert (
        ax_xy.title.get_fontsize() == ax_e.title.get_fontsize() == ax_ux.title.get_fontsize() == 10
    )
    assert fig._suptitle.get_fontsize() == 11
    legend = ax_xy.get_legend()
    assert legend.get_texts()[0].get_fontsize() == 7 and legend.get_frame().get_alpha() == 0.9
    assert legend.get_frame().get_edgecolor()[3] == 0.0
    legend_e = ax_e.get_legend()
    assert legend_e._loc == 3 and legend_e.get_texts()[0].get_fontsize() == 7  # lower left
    assert legend_e.get_frame().get_alpha() == 0.9


def test_each_trials_curves_are_in_its_colour_over_its_time(
    pair: tuple[Recorded, Recorded],
) -> None:
    a, b = pair
    _, ax_e, ax_ux, ax_uy, _ = comparison(a, b).axes
    for ax, col in ((ax_ux, 0), (ax_uy, 1)):
        curves = [ln for ln in ax.lines if len(ln.get_xdata()) > 2]
        assert [(to_hex(ln.get_color()), ln.get_linewidth()) for ln in curves] == [
            (TRIAL_COLOURS[0], 1.0),
            (TRIAL_COLOURS[1], 1.0),
        ]
        for ln, tr in zip(curves, pair, strict=True):
            np.testing.assert_array_equal(ln.get_xydata(), np.column_stack([tr.t, tr.u[:, col]]))
        zero = [ln for ln in ax.lines if to_hex(ln.get_color()) == "#bbbbbb"]
        assert zero[0].get_linewidth() == 0.6
    errors = [ln for ln in ax_e.lines if len(ln.get_xdata()) > 2]
    assert [(to_hex(ln.get_color()), ln.get_linewidth()) for ln in errors] == [
        (TRIAL_COLOURS[0], 1.2),
        (TRIAL_COLOURS[1], 1.2),
    ]
    marks = [ln for ln in ax_e.lines if ln.get_linestyle() == ":"]
    assert {ln.get_linewidth() for ln in marks} == {0.9}
    tolerance = next(ln for ln in ax_e.lines if ln.get_label() == "tolerance")
    assert to_hex(tolerance.get_color()) == "#777777" and tolerance.get_linewidth() == 0.8
    assert ax_e.get_ylabel() == "max$_i\\,|q_i - q_r|$ [m]" and ax_e.yaxis.label.get_fontsize() == 8
    note = ax_e.texts[0]
    assert note.get_fontsize() == 7 and (note.get_ha(), note.get_va()) == ("left", "top")
    assert note.xy == (pytest.approx(3.56), 1.0)


def test_the_longer_trial_sets_the_time_axes_and_both_set_the_field(
    pair: tuple[Recorded, Recorded],
) -> None:
    a, _ = pair  # 5 s
    short = recorded("short", duration=0.2)
    fig = comparison(a, short)
    assert fig.axes[2].get_xlim() == (0.0, pytest.approx(4.99))
    # The other trial's q_r, off the first trial's field (3.5 x 2.5 m), is in view too.
    far = recorded(
        "far",
        duration=0.2,
        field={"width": 5.0, "height": 4.0},
        reference={"position": [4.5, 3.6], "tolerance": 0.05},
    )
    ax_xy = comparison(short, far).axes[0]
    assert ax_xy.get_xlim()[1] > 4.5 and ax_xy.get_ylim()[1] > 3.6


def test_the_obstacles_of_the_first_trial_are_drawn() -> None:
    box = {"kind": "box", "min": [0.2, 0.2], "max": [0.5, 0.5]}
    a = recorded("a", duration=0.1, obstacles=[box])
    b = recorded("b", duration=0.1)
    assert len(comparison(a, b).axes[0].patches) == 2  # the field's frame and the box
    assert len(comparison(b, a).axes[0].patches) == 1
