"""What every figure is drawn on: colours, the PNG's size and resolution, thinning of long
records, axes style, the field, its obstacles and q_r, and the figure as PNG bytes.

What flows through it: a ``matplotlib.figure.Figure`` (made by :func:`new_figure`, with no
pyplot state, so that the server may draw from worker threads) and its axes, styled here for
:mod:`server.figures.single` and :mod:`server.figures.comparison`, then :func:`png`.
matplotlib is imported only when a figure is drawn, so that ``hrn`` starts faster.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

from server.figures.recorded import FigureError, FloatArray, Recorded

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn: `hrn` starts faster
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: z's colour (the paper's blue curve) and q_r's (the paper's red dot).
Z_COLOUR = "#1f4fd1"
REF_COLOUR = "#d62728"
#: Robot colours: matplotlib's tab10 without its blue and red, which mean z and q_r here.
ROBOT_COLOURS = (
    "#ff7f0e",
    "#2ca02c",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)
#: Above this many robots they are drawn in one grey, without a legend entry each.
MANY_ROBOTS = len(ROBOT_COLOURS)
#: Two trials compared: their colours.
TRIAL_COLOURS = (Z_COLOUR, "#e66100")
OBSTACLE_COLOUR = "#b0b0b0"
#: Most points drawn per curve; longer records are thinned evenly (the last row kept).
MAX_POINTS = 8000
#: Resolution of the PNGs (dots per inch).
DPI = 150


def plain(text: str) -> str:
    """User text (a label, a scenario name) as matplotlib draws it literally: each ``$``
    escaped, so that no part of it is read as mathtext (``$\\frac{$`` would break the
    figure) and it sits safely beside the figure's own ``$z$``."""
    return text.replace("$", r"\$")


def _stride(k: int) -> slice:
    """Every row when few, else evenly thinned to about MAX_POINTS."""
    return slice(None, None, max(1, math.ceil(k / MAX_POINTS)))


def thin(a: FloatArray) -> FloatArray:
    """Rows of ``a`` thinned to about MAX_POINTS, keeping the last one."""
    s = _stride(len(a))
    if s.step == 1:
        return a
    return np.concatenate([a[s], a[-1:]])


def robot_colour(i: int, n: int) -> str:
    """Colour of robot i (0-based) among n."""
    return ROBOT_COLOURS[i] if n <= MANY_ROBOTS else "#9a9a9a"


def new_figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    return fig


def style_axes(ax: Axes) -> None:
    ax.grid(True, color="#e6e6e6", linewidth=0.6)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.tick_params(labelsize=8)


def draw_obstacles(ax: Axes, obstacles: Sequence[Mapping[str, Any]]) -> None:
    """The scenario's obstacles as grey shapes, in field coordinates."""
    from matplotlib.patches import Circle, Polygon, Rectangle

    for ob in obstacles:
        kind = ob.get("kind")
        style: dict[str, Any] = {"facecolor": OBSTACLE_COLOUR, "edgecolor": "none", "zorder": 1}
        if kind == "box":
            (x0, y0), (x1, y1) = ob["min"], ob["max"]
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, **style))
        elif kind == "circle":
            ax.add_patch(Circle(tuple(ob["center"]), ob["radius"], **style))
        elif kind == "polygon":
            ax.add_patch(Polygon(np.asarray(ob["points"], dtype=float), closed=True, **style))
        elif kind == "segment":
            ax.add_patch(Polygon(segment_corners(ob), closed=True, **style))
        else:
            raise FigureError(f"obstacles: unknown kind {kind!r} (box, circle, segment, polygon)")


def segment_corners(ob: Mapping[str, Any]) -> FloatArray:
    """The four corners of a thick segment (m), shape (4, 2)."""
    a = np.asarray(ob["a"], dtype=np.float64)
    b = np.asarray(ob["b"], dtype=np.float64)
    d = b - a
    length = float(np.hypot(*d))
    normal = np.array([-d[1], d[0]]) / length if length > 0 else np.array([0.0, 1.0])
    h = 0.5 * float(ob.get("thickness", 0.02)) * normal
    return np.array([a + h, b + h, b - h, a - h])


def draw_field(ax: Axes, width: float, height: float) -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(
        Rectangle((0, 0), width, height, fill=False, edgecolor="#555555", linewidth=0.8, zorder=1)
    )


def set_limits(ax: Axes, trial: Recorded, extra: Sequence[FloatArray] = ()) -> None:
    """Axes limits: the field and every curve, with a margin; equal aspect."""
    f = trial.scenario["field"]
    pts = [trial.q.reshape(-1, 2), trial.z, trial.q_r[None], trial.reference, *extra]
    allp = np.concatenate([*pts, np.array([[0.0, 0.0], [f["width"], f["height"]]])])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.04 * float((hi - lo).max())
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")


def draw_reference(ax: Axes, q_r: FloatArray, path: FloatArray | None = None) -> None:
    """q_r as the paper's red dot; a moving one (``path``, q_r(t) per sample, shape
    (ticks, 2)) as a thin red trail ending in the dot at its last position."""
    if path is not None:
        trail = thin(path)
        ax.plot(trail[:, 0], trail[:, 1], color=REF_COLOUR, lw=1.1, alpha=0.8, zorder=9)
        q_r = path[-1]
    ax.plot(
        [q_r[0]],
        [q_r[1]],
        "o",
        color=REF_COLOUR,
        markersize=6,
        markeredgecolor="none",
        zorder=10,
        label="$q_r$",
    )


#: A legend beside the axes, outside it (constrained layout makes room).
LEGEND_RIGHT: Mapping[str, Any] = MappingProxyType(
    {
        "loc": "upper left",
        "bbox_to_anchor": (1.02, 1.0),
        "fontsize": 7,
        "frameon": False,
        "borderaxespad": 0.0,
    }
)


def time_axis(ax: Axes, trial: Recorded) -> None:
    ax.set_xlim(float(trial.t[0]), float(trial.t[-1]))


def png(fig: Figure) -> bytes:
    """The figure as PNG bytes, at the figure's own dpi (so that ``transData`` of its axes
    maps data to the PNG's pixels, y from the bottom)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi, metadata={"Software": None})
    return buf.getvalue()
