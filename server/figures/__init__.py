"""The paper's figures from a recorded trial, with matplotlib (Agg, PNG).

The paper's result figures (Fig. expResult1 and expResult2) show, for one trial: the
trajectories of every robot's biased position q_i and of z (the mean over the accessible
robots), each robot's start as a circle and its end as a cross, q_r as a red dot (top); x(t)
and y(t) (middle); the human input u_h(t) (bottom). This package draws those three, an energy
figure (the passivity balance S - S(0) <= W, paper eq. totalstrfunc) and a two-trial
comparison that answers the paper's question at a glance: how much later does the delayed
network arrive, and how much more does the operator's input fluctuate.

A trial flows through it in this order:

- :mod:`server.figures.recorded`: ``samples.csv`` and ``summary.json`` (a folder written by
  ``hrn run``, a trial fetched from a running server) or the server's stored rows, into a
  checked :class:`Recorded`;
- :mod:`server.figures.canvas`: what every figure is drawn on (colours, axes, the field, PNG);
- :mod:`server.figures.single`: one trial's figures (:data:`FIGURES`);
- :mod:`server.figures.comparison`: two trials overlaid, with a table of their measures;
- :mod:`server.figures.plot`: ``hrn plot DIR_OR_TRIAL [--compare OTHER] [--out DIR]``, the PNGs.

Figures are ``matplotlib.figure.Figure`` objects with no pyplot state, so the server may draw
them from worker threads. The names below are importable from ``server.figures`` itself.
"""

from __future__ import annotations

from server.figures.canvas import (
    DPI,
    MANY_ROBOTS,
    MAX_POINTS,
    OBSTACLE_COLOUR,
    REF_COLOUR,
    ROBOT_COLOURS,
    TRIAL_COLOURS,
    Z_COLOUR,
    plain,
    png,
)
from server.figures.comparison import comparison
from server.figures.plot import add_command, cmd_plot, write
from server.figures.recorded import (
    TRIAL_ID,
    FigureError,
    Recorded,
    fetch,
    from_csv,
    load,
    trial_label,
)
from server.figures.single import FIGURES, energy, human_input, positions, render, trajectories

#: The former name of :class:`Recorded` (kept for importers that use it).
Trial = Recorded

__all__ = [
    "DPI",
    "FIGURES",
    "MANY_ROBOTS",
    "MAX_POINTS",
    "OBSTACLE_COLOUR",
    "REF_COLOUR",
    "ROBOT_COLOURS",
    "TRIAL_COLOURS",
    "TRIAL_ID",
    "Z_COLOUR",
    "FigureError",
    "Recorded",
    "Trial",
    "add_command",
    "cmd_plot",
    "comparison",
    "energy",
    "fetch",
    "from_csv",
    "human_input",
    "load",
    "plain",
    "png",
    "positions",
    "render",
    "trajectories",
    "trial_label",
    "write",
]
