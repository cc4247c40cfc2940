"""Two recorded trials compared (e.g. without and with delay): the paper's question at a
glance, how much later the delayed network arrives and how much more the operator's input
fluctuates.

What flows through it: two :class:`~server.figures.recorded.Recorded` in; one
``matplotlib.figure.Figure`` out, with z's trajectories, the largest robot error and u_h
over time (each arrival marked) and a table of their measures.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from server.figures.canvas import (
    TRIAL_COLOURS,
    draw_field,
    draw_obstacles,
    draw_reference,
    new_figure,
    plain,
    set_limits,
    style_axes,
    thin,
)
from server.figures.recorded import Recorded

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None:
        return "not reached"
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return f"{float(v):.{digits}f}{unit}"


def comparison(a: Recorded, b: Recorded) -> Figure:
    """Two trials overlaid (e.g. without and with delay): z's trajectories, the largest
    robot error and u_h over time with each arrival time marked, and a table of arrival time,
    input variation and reversals."""
    if a.label == b.label:
        b = Recorded(b.rows, b.summary, b.label + " (2)", b.layout.columns())
    fig = new_figure(10.0, 7.2)
    grid = fig.add_gridspec(3, 2, height_ratios=[1.25, 1.0, 0.42])
    ax_xy = fig.add_subplot(grid[0, 0])
    ax_e = fig.add_subplot(grid[0, 1])
    ax_ux = fig.add_subplot(grid[1, 0])
    ax_uy = fig.add_subplot(grid[1, 1], sharex=ax_ux, sharey=ax_ux)
    ax_tab = fig.add_subplot(grid[2, :])
    trials = (a, b)

    style_axes(ax_xy)
    set_limits(ax_xy, a, extra=[b.z, b.q_r[None], b.reference])
    sc = a.scenario
    draw_field(ax_xy, sc["field"]["width"], sc["field"]["height"])
    draw_obstacles(ax_xy, sc.get("obstacles") or [])
    for tr, colour in zip(trials, TRIAL_COLOURS, strict=True):
        z = thin(tr.z)
        ax_xy.plot(z[:, 0], z[:, 1], color=colour, lw=1.5, label=f"$z$: {plain(tr.label)}")
        ax_xy.plot([tr.z[0, 0]], [tr.z[0, 1]], "o", mfc="none", mec=colour, ms=7)
        ax_xy.plot([tr.z[-1, 0]], [tr.z[-1, 1]], "x", color=colour, ms=7, mew=1.5)
    draw_reference(ax_xy, a.q_r, a.reference if a.moving else None)
    if b.moving or not np.allclose(a.q_r, b.q_r):
        draw_reference(ax_xy, b.q_r, b.reference if b.moving else None)
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_title("trajectories of $z$", fontsize=10)
    ax_xy.legend(loc="lower right", fontsize=7, framealpha=0.9, edgecolor="none")

    t_end = max(float(a.t[-1]), float(b.t[-1]))
    for ax in (ax_e, ax_ux, ax_uy):
        style_axes(ax)
        ax.set_xlim(0.0, t_end)
    for tr, colour in zip(trials, TRIAL_COLOURS, strict=True):
        t = thin(tr.t)
        ax_e.plot(t, np.maximum(thin(tr.error), 1e-4), color=colour, lw=1.2, label=plain(tr.label))
        u = thin(tr.u)
        ax_ux.plot(t, u[:, 0], color=colour, lw=1.0)
        ax_uy.plot(t, u[:, 1], color=colour, lw=1.0)
        arrival = tr.metrics.get("arrival_time")
        if isinstance(arrival, int | float):
            for ax in (ax_e, ax_ux, ax_uy):
                ax.axvline(float(arrival), color=colour, lw=0.9, ls=":")
            ax_e.annotate(
                f"{float(arrival):.0f} s",
                (float(arrival), 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -2),
                textcoords="offset points",
                ha="left",
                va="top",
                fontsize=7,
                color=colour,
            )
    ax_e.axhline(a.tolerance, color="#777777", lw=0.8, ls="--", label="tolerance")
    ax_e.set_yscale("log")
    ax_e.set_ylabel("max$_i\\,|q_i - q_r|$ [m]", fontsize=8)
    ax_e.set_title("largest robot error (dotted: arrival)", fontsize=10)
    ax_e.set_xlabel("t [s]")
    ax_e.legend(loc="lower left", fontsize=7, framealpha=0.9, edgecolor="none")
    ax_ux.set_ylabel("$u_{h,x}$ [m/s]")
    ax_uy.set_ylabel("$u_{h,y}$ [m/s]")
    ax_ux.set_title("human input, x", fontsize=10)
    ax_uy.set_title("human input, y", fontsize=10)
    for ax in (ax_ux, ax_uy):
        ax.set_xlabel("t [s]")
        ax.axhline(0.0, color="#bbbbbb", lw=0.6)

    ax_tab.axis("off")
    cols = ["arrival time", "z arrival time", "input variation", "reversals", "input integral"]
    cells = []
    for tr in trials:
        m = tr.metrics
        cells.append(
            [
                _fmt(m.get("arrival_time"), " s"),
                _fmt(m.get("z_arrival_time"), " s"),
                _fmt(m.get("input_variation"), " m/s", 3),
                _fmt(m.get("input_reversals")),
                _fmt(m.get("input_integral"), " m", 2),
            ]
        )
    table = ax_tab.table(
        cellText=cells,
        rowLabels=[plain(tr.label) for tr in trials],
        colLabels=cols,
        loc="center",
        cellLoc="center",
    )
    table.auto_set_font_size(False)
    table.set_fontsize(8)
    table.scale(1.0, 1.3)
    for (row, col), cell in table.get_celld().items():
        cell.set_edgecolor("#cccccc")
        if row > 0 and col == -1:
            cell.get_text().set_color(TRIAL_COLOURS[row - 1])
    fig.suptitle(f"{plain(a.label)} vs {plain(b.label)}", fontsize=11)
    return fig
