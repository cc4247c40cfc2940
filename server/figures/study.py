"""A study report's figure of one measure (:mod:`server.report`): each participant's line
across the conditions, a box plot per condition, and the mean by position in the session
(order effects).

What flows through it: one measure's block of the report's numbers (``analyse``'s
``measures[name]``: ``values`` per condition, ``participants`` per condition, ``positions``)
in; a ``matplotlib.figure.Figure`` (no pyplot state) or its PNG as base64 text out.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from server.figures.canvas import TRIAL_COLOURS, Z_COLOUR, plain, png, style_axes

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Resolution of a report's figures (dots per inch): smaller than the trial figures' DPI, as
#: a report carries one per measure.
REPORT_DPI = 90
LINE_COLOUR = "#9a9a9a"


def measure_figure(name: str, m: Mapping[str, Any]) -> Figure:
    """Three panels: per participant (one grey line each across the conditions, their mean
    in blue), per condition (box plots of every trial's value), by position (mean and 95%
    interval at each position of the session)."""
    from matplotlib.figure import Figure

    # A fixed layout: constrained layout costs as much again as drawing, per figure.
    fig = Figure(figsize=(10.0, 3.0), dpi=REPORT_DPI)
    fig.subplots_adjust(left=0.07, right=0.99, bottom=0.16, top=0.9, wspace=0.28)
    ax_p, ax_b, ax_o = fig.subplots(1, 3)
    conditions = list(m["conditions"])
    xs = list(range(len(conditions)))
    unit = f" [{m['unit']}]" if m.get("unit") else ""
    for ax in (ax_p, ax_b, ax_o):
        style_axes(ax)
    people = sorted({p for c in conditions for p in m["participants"][c]})
    for p in people:
        pts = [(x, m["participants"][c].get(p)) for x, c in zip(xs, conditions, strict=True)]
        shown = [(x, v) for x, v in pts if v is not None]
        if shown:
            ax_p.plot(*zip(*shown, strict=True), "o-", color=LINE_COLOUR, lw=0.9, ms=3)
    means = [m["conditions"][c]["mean"] for c in conditions]
    have = [(x, v) for x, v in zip(xs, means, strict=True) if v is not None]
    if have:
        ax_p.plot(*zip(*have, strict=True), "o-", color=Z_COLOUR, lw=2.0, ms=5, label="mean")
        ax_p.legend(fontsize=7, frameon=False, loc="best")
    data = [m["values"][c] for c in conditions]
    if any(data):
        ax_b.boxplot(data, positions=xs, widths=0.5, medianprops={"color": TRIAL_COLOURS[1]})
    for ax in (ax_p, ax_b):
        ax.set_xticks(xs, [plain(c) for c in conditions])
        ax.set_xlim(-0.5, len(conditions) - 0.5)
    ax_p.set_ylabel(plain(name) + unit, fontsize=8)
    ax_p.set_title("per participant", fontsize=9)
    ax_b.set_title("per condition (every trial)", fontsize=9)
    pos = [p for p in m["positions"] if p["mean"] is not None]
    if pos:
        x = [p["position"] for p in pos]
        y = [p["mean"] for p in pos]
        err = [
            [0.0 if p["ci"] is None else p["mean"] - p["ci"][0] for p in pos],
            [0.0 if p["ci"] is None else p["ci"][1] - p["mean"] for p in pos],
        ]
        ax_o.errorbar(x, y, yerr=err, fmt="o-", color=Z_COLOUR, capsize=3, lw=1.2, ms=4)
        ax_o.set_xticks(x)
    ax_o.set_xlabel("position in the session", fontsize=8)
    ax_o.set_title("by position (mean, 95% CI)", fontsize=9)
    return fig


def measure_png(name: str, m: Mapping[str, Any]) -> str:
    """:func:`measure_figure` as a base64 PNG, for a ``data:`` URL."""
    return base64.b64encode(png(measure_figure(name, m))).decode("ascii")
