"""One recorded trial's figures: the three panels of the paper's result figures
(trajectories, x(t) and y(t), u_h(t)) and the energy balance.

What flows through it: a :class:`~server.figures.recorded.Recorded` in, a
``matplotlib.figure.Figure`` out (:data:`FIGURES`, by the name of its PNG), or PNG bytes
(:func:`render`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np

from server.figures.canvas import (
    LEGEND_RIGHT,
    MANY_ROBOTS,
    OBSTACLE_COLOUR,
    REF_COLOUR,
    Z_COLOUR,
    draw_field,
    draw_obstacles,
    draw_reference,
    new_figure,
    plain,
    png,
    robot_colour,
    set_limits,
    style_axes,
    thin,
    time_axis,
)
from server.figures.recorded import FigureError, Recorded

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def trajectories(trial: Recorded) -> Figure:
    """Top of the paper's result figures: every robot's q_i and z in the plane, start
    circles, end crosses, q_r as a red dot (a moving one as a red trail to the dot), the
    field and its obstacles."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    n = trial.n
    fig = new_figure(6.6, 3.9)
    ax = fig.add_subplot()
    style_axes(ax)
    sc = trial.scenario
    set_limits(ax, trial)
    draw_field(ax, sc["field"]["width"], sc["field"]["height"])
    draw_obstacles(ax, sc.get("obstacles") or [])
    q = thin(trial.q)
    acc = set(trial.accessible)
    if n <= MANY_ROBOTS:
        for i in range(n):
            name = f"robot {i + 1}" + (" (accessible)" if i + 1 in acc else "")
            ax.plot(q[:, i, 0], q[:, i, 1], color=robot_colour(i, n), lw=1.0, label=name, zorder=3)
    else:
        ax.add_collection(
            LineCollection(
                [q[:, i, :] for i in range(n)],
                colors="#9a9a9a",
                linewidths=0.5,
                alpha=0.6,
                zorder=3,
            )
        )
        ax.plot([], [], color="#9a9a9a", lw=0.8, label=f"robots 1-{n}")
    z = thin(trial.z)
    ax.plot(z[:, 0], z[:, 1], color=Z_COLOUR, lw=1.8, label="$z$ (mean of accessible)", zorder=5)
    colours = [robot_colour(i, n) for i in range(n)]
    start, end = trial.q[0], trial.q[-1]
    ax.scatter(
        start[:, 0], start[:, 1], s=36, facecolors="none", edgecolors=colours, lw=1.0, zorder=6
    )
    ax.scatter(end[:, 0], end[:, 1], s=36, marker="x", c=colours, lw=1.2, zorder=6)
    ax.plot([trial.z[0, 0]], [trial.z[0, 1]], "o", mfc="none", mec=Z_COLOUR, ms=7, zorder=7)
    ax.plot([trial.z[-1, 0]], [trial.z[-1, 1]], "x", color=Z_COLOUR, ms=7, mew=1.5, zorder=7)
    draw_reference(ax, trial.q_r, trial.reference if trial.moving else None)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{plain(trial.label)}: trajectories of $q_i$ and $z$", fontsize=10)
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="none", marker="o", mfc="none", mec="black", label="start"),
        Line2D([], [], ls="none", marker="x", color="black", label="end"),
    ]
    if sc.get("obstacles"):
        handles.append(Patch(color=OBSTACLE_COLOUR, label="obstacle"))
    ax.legend(handles=handles, **LEGEND_RIGHT)
    return fig


def positions(trial: Recorded) -> Figure:
    """Middle of the paper's result figures: x(t) and y(t) of every robot and of z, with
    q_r's coordinates (q_r(t) when it moves) dashed."""
    from matplotlib.collections import LineCollection

    n = trial.n
    fig = new_figure(7.6, 3.0)
    axes = fig.subplots(1, 2, sharex=True)
    t = thin(trial.t)
    q = thin(trial.q)
    z = thin(trial.z)
    for c, (ax, name) in enumerate(zip(axes, ("x", "y"), strict=True)):
        style_axes(ax)
        if n <= MANY_ROBOTS:
            for i in range(n):
                ax.plot(t, q[:, i, c], color=robot_colour(i, n), lw=1.0, label=f"robot {i + 1}")
        else:
            ax.add_collection(
                LineCollection(
                    [np.column_stack([t, q[:, i, c]]) for i in range(n)],
                    colors="#9a9a9a",
                    linewidths=0.5,
                    alpha=0.6,
                )
            )
            ax.autoscale_view()
        ax.plot(t, z[:, c], color=Z_COLOUR, lw=1.8, label="$z$")
        if trial.moving:
            ax.plot(
                t, thin(trial.reference)[:, c], color=REF_COLOUR, lw=1.0, ls="--", label="$q_r$"
            )
        else:
            ax.axhline(float(trial.q_r[c]), color=REF_COLOUR, lw=1.0, ls="--", label="$q_r$")
        time_axis(ax, trial)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"{name} [m]")
        ax.set_title(f"{name}(t)", fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=7, frameon=False)
    fig.suptitle(f"{plain(trial.label)}: positions", fontsize=10)
    return fig


def human_input(trial: Recorded) -> Figure:
    """Bottom of the paper's result figures: the operator's input u_h(t), per axis."""
    fig = new_figure(6.4, 2.6)
    ax = fig.add_subplot()
    style_axes(ax)
    t, u = thin(trial.t), thin(trial.u)
    ax.plot(t, u[:, 0], color="#1b1b1b", lw=1.0, label="$u_{h,x}$")
    ax.plot(t, u[:, 1], color="#7a7a7a", lw=1.0, ls="--", label="$u_{h,y}$")
    ax.axhline(0.0, color="#bbbbbb", lw=0.6)
    time_axis(ax, trial)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$u_h$ [m/s]")
    ax.set_title(f"{plain(trial.label)}: human input", fontsize=10)
    ax.legend(**LEGEND_RIGHT)
    return fig


def energy(trial: Recorded) -> Figure:
    """The passivity balance: stored energy S(t) - S(0) against the operator's supply W(t)
    (paper eq. totalstrfunc: S - S(0) <= W), and the largest excess."""
    from matplotlib.lines import Line2D

    fig = new_figure(6.4, 3.0)
    ax = fig.add_subplot()
    style_axes(ax)
    t = thin(trial.t)
    ds = thin(trial.storage - trial.s0)
    w = thin(trial.supply)
    ax.plot(t, w, color="#1b1b1b", lw=1.4, label="$W$ (supply from the operator)")
    ax.plot(t, ds, color="#2ca02c", lw=1.2, label="$S - S(0)$ (stored)")
    ax.fill_between(t, ds, w, color="#2ca02c", alpha=0.12, lw=0, label="$W - (S - S(0))$")
    excess = float((trial.storage - trial.s0 - trial.supply).max())
    handles, _ = ax.get_legend_handles_labels()
    handles.append(
        Line2D(
            [],
            [],
            ls="none",
            label=f"max of $S - S(0) - W$: {excess:.2g} m$^2$\n(passive: $\\leq$ 0 up to O(h))",
        )
    )
    time_axis(ax, trial)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy [m$^2$]")
    ax.set_title(f"{plain(trial.label)}: energy balance", fontsize=10)
    ax.legend(handles=handles, **LEGEND_RIGHT)
    return fig


#: The single-trial figures, by the name of their PNG.
FIGURES: Mapping[str, Callable[[Recorded], Figure]] = MappingProxyType(
    {
        "trajectories": trajectories,
        "positions": positions,
        "input": human_input,
        "energy": energy,
    }
)


def render(name: str, trial: Recorded) -> bytes:
    """One named figure (a key of FIGURES) as PNG bytes."""
    try:
        draw = FIGURES[name]
    except KeyError:
        raise FigureError(
            f"figure: no figure named {name!r}; there are {', '.join(FIGURES)}"
        ) from None
    return png(draw(trial))
