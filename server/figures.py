"""The paper's figures from a recorded trial, with matplotlib (Agg, PNG).

The paper's result figures (Fig. expResult1 and expResult2) show, for one trial: the
trajectories of every robot's biased position q_i and of z (the mean over the accessible
robots), each robot's start as a circle and its end as a cross, q_r as a red dot (top); x(t)
and y(t) (middle); the human input u_h(t) (bottom). This module draws those three, an energy
figure (the passivity balance S - S(0) <= W, paper eq. totalstrfunc) and a two-trial
comparison that answers the paper's question at a glance: how much later does the delayed
network arrive, and how much more does the operator's input fluctuate.

Everything is read from a trial's ``samples.csv`` (columns ``server.export.columns(n)``) and
``summary.json`` (the resolved scenario and the metrics): a folder written by ``hrn run``, a
trial fetched from a running server, or rows handed over by the server itself. Figures are
``matplotlib.figure.Figure`` objects with no pyplot state, so the server may draw them from
worker threads.

``hrn plot DIR_OR_TRIAL [--compare OTHER] [--out DIR]`` writes the PNGs.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from server import export
from server.metrics import from_rows
from server.rows import RowLayout

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn: `hrn` starts faster
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FloatArray = NDArray[np.float64]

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

#: A trial id of the live server (``uuid4().hex[:12]``).
TRIAL_ID = re.compile(r"^[0-9a-f]{12}$")


class FigureError(ValueError):
    """A trial that cannot be drawn: says what was expected and what was found."""


@dataclass(frozen=True)
class Trial:
    """A recorded trial, as the figures need it.

    Parameters
    ----------
    rows : array with shape (ticks, RowLayout(n).width)
        One sample a tick, columns ``server.rows.RowLayout(n).columns()``.
    summary : dict
        The trial's summary.json: ``scenario`` (resolved), ``metrics``.
    label : str
        How legends and tables name the trial.
    """

    rows: FloatArray
    summary: Mapping[str, Any]
    label: str
    n: int = field(init=False)
    layout: RowLayout = field(init=False)

    def __post_init__(self) -> None:
        scenario = self.summary.get("scenario")
        if not isinstance(scenario, Mapping):
            raise FigureError(
                f"{self.label}: summary.json has no 'scenario' table (the resolved scenario "
                "that hrn run and the server write)"
            )
        try:
            n = int(scenario["robots"]["count"])
        except (KeyError, TypeError, ValueError):
            raise FigureError(f"{self.label}: summary.json has no scenario.robots.count") from None
        layout = RowLayout(n)
        if self.rows.ndim != 2 or self.rows.shape[1] != layout.width:
            raise FigureError(
                f"{self.label}: samples have {self.rows.shape[-1]} columns, but the scenario's "
                f"{n} robots need {layout.width} (server.export.columns({n}))"
            )
        if len(self.rows) == 0:
            raise FigureError(f"{self.label}: samples.csv has no rows: nothing to draw")
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "layout", layout)

    # Columns, by name (model.md's symbols).

    @property
    def scenario(self) -> Mapping[str, Any]:
        """The resolved scenario (a JSON document)."""
        s: Mapping[str, Any] = self.summary["scenario"]
        return s

    @property
    def t(self) -> FloatArray:
        """Sample times, shape (ticks,) (s)."""
        return self.rows[:, self.layout.t]

    @property
    def z(self) -> FloatArray:
        """z, shape (ticks, 2) (m)."""
        return self.rows[:, self.layout.z]

    @property
    def u(self) -> FloatArray:
        """u_h applied over each tick, shape (ticks, 2) (m/s)."""
        return self.rows[:, self.layout.u_h]

    @property
    def q(self) -> FloatArray:
        """Biased positions q_i, shape (ticks, n, 2) (m)."""
        return self.layout.positions(self.rows)

    @property
    def storage(self) -> FloatArray:
        """S = S_rob + S_ch, shape (ticks,)."""
        return self.rows[:, self.layout.S_rob] + self.rows[:, self.layout.S_ch]

    @property
    def supply(self) -> FloatArray:
        """W, the operator's supply so far, shape (ticks,)."""
        return self.rows[:, self.layout.W]

    @property
    def s0(self) -> float:
        """S(0): the summary's, else the first row's."""
        s0 = self.metrics.get("s0")
        return float(s0) if isinstance(s0, int | float) else float(self.storage[0])

    @property
    def q_r(self) -> FloatArray:
        """The reference q_r, shape (2,) (m)."""
        return np.asarray(self.scenario["reference"]["position"], dtype=np.float64)

    @property
    def tolerance(self) -> float:
        return float(self.scenario["reference"]["tolerance"])

    @property
    def accessible(self) -> list[int]:
        """V_h, 1-based."""
        return [int(i) for i in self.scenario["robots"]["accessible"]]

    @property
    def metrics(self) -> Mapping[str, Any]:
        """The summary's measures, or measured from the rows when it has none."""
        m = self.summary.get("metrics")
        if isinstance(m, Mapping):
            return m
        dt = float(self.scenario["sim"]["dt"])
        return from_rows(self.rows, self.n, self.q_r, self.tolerance, dt)

    @property
    def error(self) -> FloatArray:
        """max_i |q_i - q_r| per sample, shape (ticks,) (m)."""
        d = self.q - self.q_r
        return np.asarray(np.sqrt((d * d).sum(axis=2)).max(axis=1))


# -- loading ---------------------------------------------------------------------------------


def from_csv(samples: str | bytes, summary: Mapping[str, Any], label: str) -> Trial:
    """A trial from the text of a samples.csv and a parsed summary.json."""
    text = samples.decode("utf-8") if isinstance(samples, bytes) else samples
    header, _, body = text.partition("\n")
    cols = header.strip().split(",")
    if not cols or cols[0] != "t":
        raise FigureError(
            f"{label}: samples.csv must start with a header 't,z_x,z_y,...', got {header[:60]!r}"
        )
    rows = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2) if body.strip() else None
    return _checked(cols, rows if rows is not None else np.empty((0, len(cols))), summary, label)


def load(path: str | Path, label: str | None = None) -> Trial:
    """A trial from a folder holding ``samples.csv`` and ``summary.json`` (as ``hrn run``
    writes), or from a ``samples.csv`` with its ``summary.json`` beside it."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    samples = path if path.is_file() else path / "samples.csv"
    if not folder.is_dir():
        raise FigureError(
            f"{path}: no such folder (expected one with samples.csv and summary.json)"
        )
    if not samples.is_file():
        raise FigureError(f"{folder}: no samples.csv here (hrn run --out {folder} writes one)")
    summary_path = folder / "summary.json"
    if not summary_path.is_file():
        raise FigureError(f"{folder}: no summary.json beside samples.csv (hrn run writes both)")
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FigureError(f"{summary_path}: not valid JSON: {exc}") from None
    if not isinstance(summary, dict):
        raise FigureError(f"{summary_path}: expected a JSON object, got {type(summary).__name__}")
    with samples.open(encoding="utf-8") as f:
        header_line, first_row = f.readline(), f.readline()
    if not first_row.strip():  # numpy would warn; say it plainly
        return _checked(
            header_line.strip().split(","), np.empty((0, 0)), summary, label or folder.name
        )
    try:
        header, rows = export.read_samples(samples)
    except ValueError as exc:
        raise FigureError(f"{samples}: not a samples.csv of numbers: {exc}") from None
    return _checked(header, rows, summary, label or _label(summary, folder.name))


def fetch(url: str, token: str, trial: str, timeout: float = 60.0) -> Trial:
    """A trial from a running server (``hrn serve``): its samples.csv and summary.json
    through the REST API, with the experimenter token."""
    base = url.rstrip("/")
    if not TRIAL_ID.match(trial):
        raise FigureError(f"trial id: expected 12 hex digits, got {trial!r}")

    def get(name: str) -> bytes:
        req = urllib.request.Request(
            f"{base}/api/trials/{trial}" + (f"/{name}" if name else ""),
            headers={"Authorization": f"Bearer {token}"},
        )
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                data: bytes = resp.read()
                return data
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode("utf-8", "replace")
            with contextlib.suppress(json.JSONDecodeError, AttributeError):
                detail = str(json.loads(detail).get("detail", detail))
            what = name or "the trial"
            raise FigureError(f"{base}: trial {trial}: {what}: HTTP {exc.code}: {detail}") from None
        except urllib.error.URLError as exc:
            raise FigureError(f"{base}: cannot reach the server: {exc.reason}") from None

    view = json.loads(get(""))
    summary = json.loads(get("summary.json"))
    label = trial_label(
        str(view.get("scenario") or _label(summary, trial)),
        view.get("participant"),
        view.get("condition"),
        trial,
    )
    return from_csv(get("samples.csv"), summary, label)


def trial_label(scenario: str, participant: str | None, condition: str | None, trial: str) -> str:
    """How a server's trial is named in figures: its condition and participant when it has
    them (``delay, p01``), else its scenario and id."""
    parts = [p for p in (condition, participant) if p]
    return ", ".join(parts) if parts else f"{scenario} {trial}"


def _label(summary: Mapping[str, Any], fallback: str) -> str:
    scenario = summary.get("scenario")
    name = scenario.get("name") if isinstance(scenario, Mapping) else None
    return str(name) if name else fallback


def _checked(
    header: Sequence[str], rows: FloatArray, summary: Mapping[str, Any], label: str
) -> Trial:
    trial_rows = np.asarray(rows, dtype=np.float64).reshape(-1, len(header))
    trial = Trial(trial_rows, summary, label)
    expected = export.columns(trial.n)
    if list(header) != expected:
        diff = next(
            (
                f"column {i + 1} is {h!r}, expected {e!r}"
                for i, (h, e) in enumerate(zip(header, expected, strict=False))
                if h != e
            ),
            f"{len(header)} columns, expected {len(expected)}",
        )
        raise FigureError(f"{label}: samples.csv header does not match {trial.n} robots: {diff}")
    return trial


# -- drawing helpers -------------------------------------------------------------------------


def _stride(k: int) -> slice:
    """Every row when few, else evenly thinned to about MAX_POINTS."""
    return slice(None, None, max(1, math.ceil(k / MAX_POINTS)))


def _thin(a: FloatArray) -> FloatArray:
    """Rows of ``a`` thinned to about MAX_POINTS, keeping the last one."""
    s = _stride(len(a))
    if s.step == 1:
        return a
    return np.concatenate([a[s], a[-1:]])


def _robot_colour(i: int, n: int) -> str:
    """Colour of robot i (0-based) among n."""
    return ROBOT_COLOURS[i] if n <= MANY_ROBOTS else "#9a9a9a"


def _figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    return fig


def _style(ax: Axes) -> None:
    ax.grid(True, color="#e6e6e6", linewidth=0.6)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.tick_params(labelsize=8)


def _obstacles(ax: Axes, obstacles: Sequence[Mapping[str, Any]]) -> None:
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
            ax.add_patch(Polygon(_segment_corners(ob), closed=True, **style))
        else:
            raise FigureError(f"obstacles: unknown kind {kind!r} (box, circle, segment, polygon)")


def _segment_corners(ob: Mapping[str, Any]) -> FloatArray:
    """The four corners of a thick segment (m), shape (4, 2)."""
    a = np.asarray(ob["a"], dtype=np.float64)
    b = np.asarray(ob["b"], dtype=np.float64)
    d = b - a
    length = float(np.hypot(*d))
    normal = np.array([-d[1], d[0]]) / length if length > 0 else np.array([0.0, 1.0])
    h = 0.5 * float(ob.get("thickness", 0.02)) * normal
    return np.array([a + h, b + h, b - h, a - h])


def _field_box(ax: Axes, width: float, height: float) -> None:
    from matplotlib.patches import Rectangle

    ax.add_patch(
        Rectangle((0, 0), width, height, fill=False, edgecolor="#555555", linewidth=0.8, zorder=1)
    )


def _limits(ax: Axes, trial: Trial, extra: Sequence[FloatArray] = ()) -> None:
    """Axes limits: the field and every curve, with a margin; equal aspect."""
    f = trial.scenario["field"]
    pts = [trial.q.reshape(-1, 2), trial.z, trial.q_r[None], *extra]
    allp = np.concatenate([*pts, np.array([[0.0, 0.0], [f["width"], f["height"]]])])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.04 * float((hi - lo).max())
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")


def _reference(ax: Axes, q_r: FloatArray) -> None:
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
_LEGEND_RIGHT: dict[str, Any] = {
    "loc": "upper left",
    "bbox_to_anchor": (1.02, 1.0),
    "fontsize": 7,
    "frameon": False,
    "borderaxespad": 0.0,
}


def _time_axis(ax: Axes, trial: Trial) -> None:
    ax.set_xlim(float(trial.t[0]), float(trial.t[-1]))


# -- the figures -----------------------------------------------------------------------------


def trajectories(trial: Trial) -> Figure:
    """Top of the paper's result figures: every robot's q_i and z in the plane, start
    circles, end crosses, q_r as a red dot, the field and its obstacles."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    n = trial.n
    fig = _figure(6.6, 3.9)
    ax = fig.add_subplot()
    _style(ax)
    sc = trial.scenario
    _limits(ax, trial)
    _field_box(ax, sc["field"]["width"], sc["field"]["height"])
    _obstacles(ax, sc.get("obstacles") or [])
    q = _thin(trial.q)
    acc = set(trial.accessible)
    if n <= MANY_ROBOTS:
        for i in range(n):
            name = f"robot {i + 1}" + (" (accessible)" if i + 1 in acc else "")
            ax.plot(q[:, i, 0], q[:, i, 1], color=_robot_colour(i, n), lw=1.0, label=name, zorder=3)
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
    z = _thin(trial.z)
    ax.plot(z[:, 0], z[:, 1], color=Z_COLOUR, lw=1.8, label="$z$ (mean of accessible)", zorder=5)
    colours = [_robot_colour(i, n) for i in range(n)]
    start, end = trial.q[0], trial.q[-1]
    ax.scatter(
        start[:, 0], start[:, 1], s=36, facecolors="none", edgecolors=colours, lw=1.0, zorder=6
    )
    ax.scatter(end[:, 0], end[:, 1], s=36, marker="x", c=colours, lw=1.2, zorder=6)
    ax.plot([trial.z[0, 0]], [trial.z[0, 1]], "o", mfc="none", mec=Z_COLOUR, ms=7, zorder=7)
    ax.plot([trial.z[-1, 0]], [trial.z[-1, 1]], "x", color=Z_COLOUR, ms=7, mew=1.5, zorder=7)
    _reference(ax, trial.q_r)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{trial.label}: trajectories of $q_i$ and $z$", fontsize=10)
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls="none", marker="o", mfc="none", mec="black", label="start"),
        Line2D([], [], ls="none", marker="x", color="black", label="end"),
    ]
    if sc.get("obstacles"):
        handles.append(Patch(color=OBSTACLE_COLOUR, label="obstacle"))
    ax.legend(handles=handles, **_LEGEND_RIGHT)
    return fig


def positions(trial: Trial) -> Figure:
    """Middle of the paper's result figures: x(t) and y(t) of every robot and of z, with
    q_r's coordinates dashed."""
    from matplotlib.collections import LineCollection

    n = trial.n
    fig = _figure(7.6, 3.0)
    axes = fig.subplots(1, 2, sharex=True)
    t = _thin(trial.t)
    q = _thin(trial.q)
    z = _thin(trial.z)
    for c, (ax, name) in enumerate(zip(axes, ("x", "y"), strict=True)):
        _style(ax)
        if n <= MANY_ROBOTS:
            for i in range(n):
                ax.plot(t, q[:, i, c], color=_robot_colour(i, n), lw=1.0, label=f"robot {i + 1}")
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
        ax.axhline(float(trial.q_r[c]), color=REF_COLOUR, lw=1.0, ls="--", label="$q_r$")
        _time_axis(ax, trial)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"{name} [m]")
        ax.set_title(f"{name}(t)", fontsize=10)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=7, frameon=False)
    fig.suptitle(f"{trial.label}: positions", fontsize=10)
    return fig


def human_input(trial: Trial) -> Figure:
    """Bottom of the paper's result figures: the operator's input u_h(t), per axis."""
    fig = _figure(6.4, 2.6)
    ax = fig.add_subplot()
    _style(ax)
    t, u = _thin(trial.t), _thin(trial.u)
    ax.plot(t, u[:, 0], color="#1b1b1b", lw=1.0, label="$u_{h,x}$")
    ax.plot(t, u[:, 1], color="#7a7a7a", lw=1.0, ls="--", label="$u_{h,y}$")
    ax.axhline(0.0, color="#bbbbbb", lw=0.6)
    _time_axis(ax, trial)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$u_h$ [m/s]")
    ax.set_title(f"{trial.label}: human input", fontsize=10)
    ax.legend(**_LEGEND_RIGHT)
    return fig


def energy(trial: Trial) -> Figure:
    """The passivity balance: stored energy S(t) - S(0) against the operator's supply W(t)
    (paper eq. totalstrfunc: S - S(0) <= W), and the largest excess."""
    from matplotlib.lines import Line2D

    fig = _figure(6.4, 3.0)
    ax = fig.add_subplot()
    _style(ax)
    t = _thin(trial.t)
    ds = _thin(trial.storage - trial.s0)
    w = _thin(trial.supply)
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
    _time_axis(ax, trial)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy [m$^2$]")
    ax.set_title(f"{trial.label}: energy balance", fontsize=10)
    ax.legend(handles=handles, **_LEGEND_RIGHT)
    return fig


#: The single-trial figures, by the name of their PNG.
FIGURES: dict[str, Callable[[Trial], Figure]] = {
    "trajectories": trajectories,
    "positions": positions,
    "input": human_input,
    "energy": energy,
}


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None:
        return "not reached"
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return f"{float(v):.{digits}f}{unit}"


def comparison(a: Trial, b: Trial) -> Figure:
    """Two trials overlaid (e.g. without and with delay): z's trajectories, the largest
    robot error and u_h over time with each arrival time marked, and a table of arrival time,
    input variation and reversals."""
    if a.label == b.label:
        b = Trial(b.rows, b.summary, b.label + " (2)")
    fig = _figure(10.0, 7.2)
    grid = fig.add_gridspec(3, 2, height_ratios=[1.25, 1.0, 0.42])
    ax_xy = fig.add_subplot(grid[0, 0])
    ax_e = fig.add_subplot(grid[0, 1])
    ax_ux = fig.add_subplot(grid[1, 0])
    ax_uy = fig.add_subplot(grid[1, 1], sharex=ax_ux, sharey=ax_ux)
    ax_tab = fig.add_subplot(grid[2, :])
    trials = (a, b)

    _style(ax_xy)
    _limits(ax_xy, a, extra=[b.z, b.q_r[None]])
    sc = a.scenario
    _field_box(ax_xy, sc["field"]["width"], sc["field"]["height"])
    _obstacles(ax_xy, sc.get("obstacles") or [])
    for tr, colour in zip(trials, TRIAL_COLOURS, strict=True):
        z = _thin(tr.z)
        ax_xy.plot(z[:, 0], z[:, 1], color=colour, lw=1.5, label=f"$z$: {tr.label}")
        ax_xy.plot([tr.z[0, 0]], [tr.z[0, 1]], "o", mfc="none", mec=colour, ms=7)
        ax_xy.plot([tr.z[-1, 0]], [tr.z[-1, 1]], "x", color=colour, ms=7, mew=1.5)
    _reference(ax_xy, a.q_r)
    if not np.allclose(a.q_r, b.q_r):
        _reference(ax_xy, b.q_r)
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_title("trajectories of $z$", fontsize=10)
    ax_xy.legend(loc="lower right", fontsize=7, framealpha=0.9, edgecolor="none")

    t_end = max(float(a.t[-1]), float(b.t[-1]))
    for ax in (ax_e, ax_ux, ax_uy):
        _style(ax)
        ax.set_xlim(0.0, t_end)
    for tr, colour in zip(trials, TRIAL_COLOURS, strict=True):
        t = _thin(tr.t)
        ax_e.plot(t, np.maximum(_thin(tr.error), 1e-4), color=colour, lw=1.2, label=tr.label)
        u = _thin(tr.u)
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
        rowLabels=[tr.label for tr in trials],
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
    fig.suptitle(f"{a.label} vs {b.label}", fontsize=11)
    return fig


# -- output ----------------------------------------------------------------------------------


def png(fig: Figure) -> bytes:
    """The figure as PNG bytes, at the figure's own dpi (so that ``transData`` of its axes
    maps data to the PNG's pixels, y from the bottom)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi, metadata={"Software": None})
    return buf.getvalue()


def render(name: str, trial: Trial) -> bytes:
    """One named figure (a key of FIGURES) as PNG bytes."""
    try:
        draw = FIGURES[name]
    except KeyError:
        raise FigureError(
            f"figure: no figure named {name!r}; there are {', '.join(FIGURES)}"
        ) from None
    return png(draw(trial))


def write(trial: Trial, out: str | Path, other: Trial | None = None) -> list[Path]:
    """Write every figure of ``trial`` (and, with ``other``, ``compare.png``) to ``out``;
    return the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, draw in FIGURES.items():
        path = out / f"{name}.png"
        path.write_bytes(png(draw(trial)))
        written.append(path)
    if other is not None:
        path = out / "compare.png"
        path.write_bytes(png(comparison(trial, other)))
        written.append(path)
    return written


# -- hrn plot --------------------------------------------------------------------------------


def add_command(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``hrn plot`` on the CLI's subparsers."""
    p = subparsers.add_parser(
        "plot",
        help="draw the paper's figures of a trial (PNG)",
        description="Draw the paper's figures of a recorded trial: trajectories, x(t) and "
        "y(t), u_h(t), the energy balance; with --compare, both trials overlaid. A trial is "
        "a folder written by hrn run, or the id of a trial on a running server.",
    )
    p.add_argument(
        "trial",
        metavar="DIR_OR_TRIAL",
        help="a folder with samples.csv and summary.json, or a server's trial id",
    )
    p.add_argument("--compare", metavar="OTHER", help="a second trial to compare with")
    p.add_argument(
        "--out",
        help="folder for the PNGs (default: the trial's folder, or "
        "./TRIAL-figures for a server's trial)",
    )
    p.add_argument(
        "--server",
        metavar="URL",
        help="the server of a trial id (default HRN_URL, else http://127.0.0.1:8000)",
    )
    p.add_argument("--token", help="the experimenter token (default HRN_TOKEN)")
    p.set_defaults(func=cmd_plot)


def _open(spec: str, args: argparse.Namespace) -> Trial:
    path = Path(spec)
    if path.exists() or not TRIAL_ID.match(spec):
        return load(path)
    url = args.server or os.environ.get("HRN_URL") or "http://127.0.0.1:8000"
    token = args.token or os.environ.get("HRN_TOKEN")
    if not token:
        raise FigureError(
            f"{spec}: a trial on a server needs the experimenter token: --token T or HRN_TOKEN"
        )
    return fetch(url, token, spec)


def cmd_plot(args: argparse.Namespace) -> int:
    """``hrn plot``: write the PNGs; errors as one line on stderr, exit code 1."""
    started = time.perf_counter()
    try:
        trial = _open(args.trial, args)
        other = _open(args.compare, args) if args.compare else None
        if args.out:
            out = Path(args.out)
        elif Path(args.trial).exists():
            p = Path(args.trial)
            out = p.parent if p.is_file() else p
        else:
            out = Path(f"{args.trial}-figures")
        written = write(trial, out, other)
    except FigureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    took = time.perf_counter() - started
    print(f"{trial.label}: {len(written)} figures in {took:.1f} s")
    for path in written:
        print(f"  wrote {path}")
    return 0
