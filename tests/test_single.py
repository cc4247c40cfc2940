"""One trial's figures (server/figures/single.py), read back from the matplotlib objects:
each curve holds the recorded quantity it names, in the colour that means it (z blue, q_r
red, robots their own), with the labels and titles the paper's figures have."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from matplotlib.collections import LineCollection, PathCollection, PolyCollection
from matplotlib.colors import to_hex, to_rgba

from server import headless
from server.figures.canvas import REF_COLOUR, Z_COLOUR, robot_colour
from server.figures.recorded import FigureError, Recorded
from server.figures.single import FIGURES, energy, human_input, positions, render, trajectories
from server.scenario import Scenario
from tests.servers import FAST

OBSTACLE = {"kind": "circle", "center": [0.5, 0.5], "radius": 0.1}


def recorded(label: str = "fast $1", **tables: Any) -> Recorded:
    data = {**FAST, "sim": {**FAST["sim"], "duration": 0.3}, **tables}
    result = headless.run(Scenario.parse(data))
    return Recorded(result.rows, result.summary, label)


@pytest.fixture(scope="module")
def trial() -> Recorded:
    return recorded(obstacles=[OBSTACLE])


def lines(ax: Any) -> list[tuple[str, str, float, str]]:
    return [(ln.get_label(), to_hex(ln.get_color()), ln.get_linewidth(), ln.get_linestyle())
            for ln in ax.lines]  # fmt: skip


def test_the_trajectories_of_every_robot_z_and_q_r(trial: Recorded) -> None:
    fig = trajectories(trial)
    assert tuple(fig.get_size_inches()) == (6.6, 3.9)
    (ax,) = fig.axes
    acc = set(trial.accessible)
    names = [f"robot {i + 1}" + (" (accessible)" if i + 1 in acc else "") for i in range(6)]
    assert lines(ax)[:7] == [
        *[(names[i], robot_colour(i, 6), 1.0, "-") for i in range(6)],
        ("$z$ (mean of accessible)", Z_COLOUR, 1.8, "-"),
    ]
    for i in range(6):
        np.testing.assert_array_equal(ax.lines[i].get_xydata(), trial.q[:, i])
        assert ax.lines[i].get_zorder() == 3
    np.testing.assert_array_equal(ax.lines[6].get_xydata(), trial.z)
    assert ax.lines[6].get_zorder() == 5
    z0, z1, dot = ax.lines[7:10]
    assert (list(z0.get_xydata()[0]), z0.get_marker(), z0.get_markeredgecolor()) == (
        list(trial.z[0]),
        "o",
        Z_COLOUR,
    )
    assert z0.get_markerfacecolor() == "none" and z0.get_markersize() == 7
    assert (list(z1.get_xydata()[0]), z1.get_marker(), to_hex(z1.get_color())) == (
        list(trial.z[-1]),
        "x",
        Z_COLOUR,
    )
    assert z1.get_markeredgewidth() == 1.5 and z0.get_zorder() == z1.get_zorder() == 7
    assert list(dot.get_xydata()[0]) == [2.3, 1.4] and dot.get_color() == REF_COLOUR
    start, end = [c for c in ax.collections if isinstance(c, PathCollection)]
    np.testing.assert_array_equal(start.get_offsets(), trial.q[0])
    np.testing.assert_array_equal(end.get_offsets(), trial.q[-1])
    colours = [to_rgba(robot_colour(i, 6)) for i in range(6)]
    np.testing.assert_allclose(start.get_edgecolors(), colours)
    assert len(start.get_facecolors()) == 0 and list(start.get_sizes()) == [36]
    np.testing.assert_allclose(end.get_facecolors(), colours)
    assert list(end.get_sizes()) == [36] and list(start.get_linewidths()) == [1.0]
    assert list(end.get_linewidths()) == [1.2]
    assert len(end.get_paths()[0].vertices) == 4  # an x: two strokes; a circle has more
    assert start.get_zorder() == end.get_zorder() == 6
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    assert ax.get_title() == r"fast \$1: trajectories of $q_i$ and $z$"
    assert ax.title.get_fontsize() == 10
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == [*names, "$z$ (mean of accessible)", "$q_r$", "start", "end", "obstacle"]
    assert len(ax.patches) == 2  # the field's frame and the obstacle


def test_without_obstacles_the_legend_has_none(trial: Recorded) -> None:
    ax = trajectories(recorded()).axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[-2:] == ["start", "end"] and len(ax.patches) == 1


def test_eight_robots_still_have_a_colour_each() -> None:
    eight = recorded(robots={"count": 8, "accessible": [1, 2]})
    ax = trajectories(eight).axes[0]
    assert [to_hex(ln.get_color()) for ln in ax.lines[:8]] == [robot_colour(i, 8) for i in range(8)]
    assert not [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(positions(eight).axes[0].lines) == 8 + 2


def test_many_robots_are_drawn_grey_with_one_legend_entry() -> None:
    many = recorded(robots={"count": 9, "accessible": [1, 2]})
    ax = trajectories(many).axes[0]
    (grey,) = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(grey.get_segments()) == 9 and grey.get_alpha() == 0.6
    np.testing.assert_array_equal(grey.get_segments()[4], many.q[:, 4])
    assert to_hex(grey.get_colors()[0]) == "#9a9a9a" and list(grey.get_linewidths()) == [0.5]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[0] == "robots 1-9" and not any(t.startswith("robot ") for t in legend)
    entry = ax.lines[0]
    assert to_hex(entry.get_color()) == "#9a9a9a" and entry.get_linewidth() == 0.8
    xy = positions(many).axes
    for c, ax in enumerate(xy):
        (col,) = [k for k in ax.collections if isinstance(k, LineCollection)]
        np.testing.assert_array_equal(
            col.get_segments()[8], np.column_stack([many.t, many.q[:, 8, c]])
        )
        assert ax.get_ylim()[0] <= many.q[:, :, c].min() and col.get_alpha() == 0.6


def test_x_and_y_over_time_with_q_r_dashed(trial: Recorded) -> None:
    fig = positions(trial)
    assert tuple(fig.get_size_inches()) == (7.6, 3.0)
    for c, (ax, name) in enumerate(zip(fig.axes, "xy", strict=True)):
        assert lines(ax) == [
            *[(f"robot {i + 1}", robot_colour(i, 6), 1.0, "-") for i in range(6)],
            ("$z$", Z_COLOUR, 1.8, "-"),
            ("$q_r$", REF_COLOUR, 1.0, "--"),
        ]
        for i in range(6):
            np.testing.assert_array_equal(ax.lines[i].get_xydata()[:, 1], trial.q[:, i, c])
            np.testing.assert_array_equal(ax.lines[i].get_xydata()[:, 0], trial.t)
        np.testing.assert_array_equal(
            ax.lines[6].get_xydata(), np.column_stack([trial.t, trial.z[:, c]])
        )
        assert list(ax.lines[7].get_ydata()) == [trial.q_r[c]] * 2
        assert ax.get_xlim() == (0.0, pytest.approx(0.29))
        assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_title()) == (
            "t [s]",
            f"{name} [m]",
            f"{name}(t)",
        )
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()][-2:] == ["$z$", "$q_r$"]
    assert fig.get_suptitle() == r"fast \$1: positions" and fig._suptitle.get_fontsize() == 10
    assert all(ax.title.get_fontsize() == 10 for ax in fig.axes)
    assert legend.get_frame_on() is False and legend.get_texts()[0].get_fontsize() == 7


def test_the_human_input_per_axis(trial: Recorded) -> None:
    fig = human_input(trial)
    assert tuple(fig.get_size_inches()) == (6.4, 2.6)
    (ax,) = fig.axes
    assert lines(ax) == [
        ("$u_{h,x}$", "#1b1b1b", 1.0, "-"),
        ("$u_{h,y}$", "#7a7a7a", 1.0, "--"),
        (ax.lines[2].get_label(), "#bbbbbb", 0.6, "-"),
    ]
    np.testing.assert_array_equal(
        ax.lines[0].get_xydata(), np.column_stack([trial.t, trial.u[:, 0]])
    )
    np.testing.assert_array_equal(
        ax.lines[1].get_xydata(), np.column_stack([trial.t, trial.u[:, 1]])
    )
    assert list(ax.lines[2].get_ydata()) == [0.0, 0.0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("t [s]", "$u_h$ [m/s]")
    assert ax.get_title() == r"fast \$1: human input" and ax.title.get_fontsize() == 10
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["$u_{h,x}$", "$u_{h,y}$"]


def test_the_energy_balance_and_its_largest_excess(trial: Recorded) -> None:
    fig = energy(trial)
    assert tuple(fig.get_size_inches()) == (6.4, 3.0)
    (ax,) = fig.axes
    assert lines(ax) == [
        ("$W$ (supply from the operator)", "#1b1b1b", 1.4, "-"),
        ("$S - S(0)$ (stored)", "#2ca02c", 1.2, "-"),
    ]
    stored = trial.storage - trial.s0
    np.testing.assert_array_equal(
        ax.lines[0].get_xydata(), np.column_stack([trial.t, trial.supply])
    )
    np.testing.assert_array_equal(ax.lines[1].get_ydata(), stored)
    np.testing.assert_array_equal(ax.lines[1].get_xdata(), trial.t)
    (band,) = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert band.get_alpha() == 0.12 and band.get_label() == "$W - (S - S(0))$"
    # Between S - S(0) and W, over t: its outline runs along both curves.
    outline = band.get_paths()[0].vertices
    assert outline[:, 0].min() == 0.0 and outline[:, 0].max() == pytest.approx(0.29)
    assert outline[:, 1].max() == pytest.approx(max(stored.max(), trial.supply.max()))
    assert outline[:, 1].min() == pytest.approx(min(stored.min(), trial.supply.min()))
    assert to_hex(band.get_facecolor()[0]) == "#2ca02c" and list(band.get_linewidths()) == [0]
    excess = float((stored - trial.supply).max())
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == [
        "$W$ (supply from the operator)",
        "$S - S(0)$ (stored)",
        "$W - (S - S(0))$",
        f"max of $S - S(0) - W$: {excess:.2g} m$^2$\n(passive: $\\leq$ 0 up to O(h))",
    ]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("t [s]", "energy [m$^2$]")
    assert ax.get_title() == r"fast \$1: energy balance" and ax.get_xlim()[1] == pytest.approx(0.29)
    assert ax.title.get_fontsize() == 10


def test_each_figure_renders_by_its_name(trial: Recorded) -> None:
    assert list(FIGURES) == ["trajectories", "positions", "input", "energy"]
    assert FIGURES["input"] is human_input and FIGURES["energy"] is energy
    assert render("input", trial)[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(FigureError) as info:
        render("bogus", trial)
    assert str(info.value) == (
        "figure: no figure named 'bogus'; there are trajectories, positions, input, energy"
    )
