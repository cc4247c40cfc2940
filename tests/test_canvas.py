"""What every figure is drawn on (server/figures/canvas.py): the colours that mean z and q_r,
thinning of long records, the field, the obstacles where the scenario puts them, the axes'
limits, and the PNG. Checked on the matplotlib objects, drawn to pixels only for the PNG."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.image import imread
from matplotlib.patches import Circle, Polygon, Rectangle

from server import headless
from server.figures import canvas
from server.figures.canvas import (
    DPI,
    MANY_ROBOTS,
    MAX_POINTS,
    OBSTACLE_COLOUR,
    REF_COLOUR,
    ROBOT_COLOURS,
    draw_field,
    draw_obstacles,
    draw_reference,
    new_figure,
    plain,
    png,
    robot_colour,
    segment_corners,
    set_limits,
    style_axes,
    thin,
    time_axis,
)
from server.figures.recorded import FigureError, Recorded
from server.scenario import Scenario
from tests.servers import FAST


@pytest.fixture(scope="module")
def trial() -> Recorded:
    s = Scenario.parse({**FAST, "sim": {**FAST["sim"], "duration": 0.3}})
    result = headless.run(s)
    return Recorded(result.rows, result.summary, "fast")


def test_user_text_is_drawn_literally() -> None:
    assert plain("$x$ and $$") == r"\$x\$ and \$\$"
    assert plain("no dollars") == "no dollars"


def test_long_records_are_thinned_keeping_the_last_row() -> None:
    short = np.arange(MAX_POINTS, dtype=float).reshape(-1, 1)
    assert thin(short) is short  # few rows: every one
    k = 3 * MAX_POINTS + 5
    long = np.arange(k, dtype=float).reshape(-1, 1)
    thinned = thin(long)
    # Every 4th row (ceil(k / MAX_POINTS) = 4), then the last one.
    np.testing.assert_array_equal(thinned[:-1, 0], np.arange(0, k, 4))
    assert thinned[-1, 0] == k - 1 and len(thinned) <= MAX_POINTS + 1
    just_over = np.arange(MAX_POINTS + 1, dtype=float).reshape(-1, 1)
    assert len(thin(just_over)) == (MAX_POINTS + 1 + 1) // 2 + 1


def test_robot_colours_avoid_the_colours_of_z_and_q_r() -> None:
    assert canvas.Z_COLOUR not in ROBOT_COLOURS and REF_COLOUR not in ROBOT_COLOURS
    assert [robot_colour(i, 6) for i in range(6)] == list(ROBOT_COLOURS[:6])
    assert robot_colour(7, MANY_ROBOTS) == ROBOT_COLOURS[7]
    assert {robot_colour(i, MANY_ROBOTS + 1) for i in range(MANY_ROBOTS + 1)} == {"#9a9a9a"}


def test_a_new_figure_has_its_size_and_resolution() -> None:
    fig = new_figure(4.0, 3.0)
    assert tuple(fig.get_size_inches()) == (4.0, 3.0) and fig.dpi == DPI == 150
    assert fig.get_layout_engine() is not None
    assert type(fig.get_layout_engine()).__name__ == "ConstrainedLayoutEngine"


def test_styled_axes_have_a_light_grid_below_and_no_top_or_right_frame() -> None:
    ax = new_figure(3.0, 3.0).add_subplot()
    style_axes(ax)
    grid = ax.xaxis.get_gridlines()[0]
    assert grid.get_visible() and grid.get_color() == "#e6e6e6" and grid.get_linewidth() == 0.6
    assert ax.get_axisbelow() is True
    assert not ax.spines["top"].get_visible() and not ax.spines["right"].get_visible()
    assert ax.spines["left"].get_visible() and ax.spines["bottom"].get_visible()
    assert ax.xaxis.get_major_ticks()[0].label1.get_fontsize() == 8


def test_obstacles_are_drawn_where_the_scenario_puts_them() -> None:
    ax = new_figure(3.0, 3.0).add_subplot()
    draw_obstacles(
        ax,
        [
            {"kind": "box", "min": [1.0, 2.0], "max": [1.5, 2.75]},
            {"kind": "circle", "center": [0.5, 0.25], "radius": 0.2},
            {"kind": "polygon", "points": [[0, 0], [1, 0], [0, 1]]},
            {"kind": "segment", "a": [0, 0], "b": [2, 0], "thickness": 0.1},
        ],
    )
    box, circle, poly, seg = ax.patches
    assert isinstance(box, Rectangle) and box.get_xy() == (1.0, 2.0)
    assert (box.get_width(), box.get_height()) == (0.5, 0.75)
    assert isinstance(circle, Circle) and circle.center == (0.5, 0.25) and circle.radius == 0.2
    assert isinstance(poly, Polygon) and isinstance(seg, Polygon)
    np.testing.assert_array_equal(poly.get_xy()[:3], [[0, 0], [1, 0], [0, 1]])
    np.testing.assert_allclose(seg.get_xy()[:4], [[0, 0.05], [2, 0.05], [2, -0.05], [0, -0.05]])
    assert poly.get_closed() and seg.get_closed()
    for p in ax.patches:
        assert p.get_facecolor()[:3] == pytest.approx((0xB0 / 255,) * 3)
        assert p.get_edgecolor()[3] == 0.0 and p.get_zorder() == 1
    assert OBSTACLE_COLOUR == "#b0b0b0"
    with pytest.raises(FigureError) as info:
        draw_obstacles(ax, [{"kind": "torus"}])
    assert str(info.value) == "obstacles: unknown kind 'torus' (box, circle, segment, polygon)"


def test_a_thick_segment_has_its_corners_half_its_thickness_off_its_line() -> None:
    corners = segment_corners({"a": [1.0, 1.0], "b": [1.0, 3.0], "thickness": 0.2})
    np.testing.assert_allclose(corners, [[0.9, 1.0], [0.9, 3.0], [1.1, 3.0], [1.1, 1.0]])
    default = segment_corners({"a": [0.0, 0.0], "b": [3.0, 4.0]})  # thickness 0.02
    np.testing.assert_allclose(
        default, [[-0.008, 0.006], [2.992, 4.006], [3.008, 3.994], [0.008, -0.006]]
    )
    short = segment_corners({"a": [0.0, 0.0], "b": [0.3, 0.4], "thickness": 0.1})
    np.testing.assert_allclose(short[0], [-0.04, 0.03])  # a short one is as thick
    point = segment_corners({"a": [1.0, 2.0], "b": [1.0, 2.0], "thickness": 0.5})
    np.testing.assert_allclose(point, [[1.0, 2.25], [1.0, 2.25], [1.0, 1.75], [1.0, 1.75]])


def test_the_field_is_an_empty_frame_from_the_origin() -> None:
    ax = new_figure(3.0, 3.0).add_subplot()
    draw_field(ax, 4.0, 3.0)
    (frame,) = ax.patches
    assert isinstance(frame, Rectangle) and frame.get_xy() == (0, 0)
    assert (frame.get_width(), frame.get_height()) == (4.0, 3.0)
    assert not frame.get_fill() and frame.get_linewidth() == 0.8
    assert to_hex(frame.get_edgecolor()) == "#555555" and frame.get_zorder() == 1


def test_the_limits_hold_the_field_and_every_curve_with_a_margin(trial: Recorded) -> None:
    ax = new_figure(3.0, 3.0).add_subplot()
    far = np.array([[-1.0, -2.0]])
    set_limits(ax, trial, [far])
    f = trial.scenario["field"]
    pts = np.concatenate(
        [trial.q.reshape(-1, 2), trial.z, far, [[0, 0], [f["width"], f["height"]]]]
    )
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.04 * (hi - lo).max()
    assert ax.get_xlim() == pytest.approx((lo[0] - pad, hi[0] + pad))
    assert ax.get_ylim() == pytest.approx((lo[1] - pad, hi[1] + pad))
    assert ax.get_aspect() == 1.0 and ax.get_adjustable() == "box"
    plain_ax = new_figure(3.0, 3.0).add_subplot()
    set_limits(plain_ax, trial)
    assert plain_ax.get_xlim() == pytest.approx((-0.04 * f["width"], 1.04 * f["width"]))
    # The field's corner at the origin counts, however far above it the robots are.
    assert plain_ax.get_ylim()[0] == pytest.approx(-0.04 * max(f["width"], f["height"]))
    assert trial.q[:, :, 1].min() > 1.0


def test_q_r_is_a_red_dot_above_everything(trial: Recorded) -> None:
    ax = new_figure(3.0, 3.0).add_subplot()
    draw_reference(ax, trial.q_r)
    (dot,) = ax.lines
    assert list(dot.get_xdata()) == [2.3] and list(dot.get_ydata()) == [1.4]
    assert dot.get_marker() == "o" and dot.get_linestyle() == "None"
    assert dot.get_color() == REF_COLOUR and dot.get_markersize() == 6
    assert dot.get_markeredgecolor() == "none"
    assert dot.get_zorder() == 10 and dot.get_label() == "$q_r$"


def test_a_time_axis_spans_the_trial(trial: Recorded) -> None:
    ax = new_figure(3.0, 3.0).add_subplot()
    time_axis(ax, trial)
    assert ax.get_xlim() == (0.0, pytest.approx(0.29))
    later = Recorded(trial.rows[5:], trial.summary, "later")  # a record that starts at 0.05 s
    time_axis(ax, later)
    assert ax.get_xlim() == (pytest.approx(0.05), pytest.approx(0.29))


def test_a_png_is_the_figures_pixels_without_a_software_tag() -> None:
    fig = new_figure(2.0, 1.0)
    data = png(fig)
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and b"Software" not in data
    img = imread(io.BytesIO(data), format="png")
    assert img.shape[:2] == (150, 300)
    assert canvas.LEGEND_RIGHT["loc"] == "upper left"
