"""A sweep's map: ``results.csv`` and ``sweep.json`` of a sweep's folder (``hrn sweep``) in,
one measure over one or two swept keys out, as a figure (``hrn plot DIR --x KEY [--y KEY]
--measure NAME [--facet KEY]``).

What flows through it: the folder's two files, read into :class:`SweepResults` (the swept
columns, the measures, one row per run, as text; server/figures/sweepresults.py); a choice
of keys and a measure, checked against them (:func:`check`); per panel (one per value of
``facet``) a :class:`Panel`, the median of the measure per cell over every other swept
dimension (seeds, other keys) with the counts of its runs that never arrived and that broke
passivity; then a ``matplotlib.figure.Figure`` (:func:`draw`): heat maps with two keys,
lines with one, points when an axis is a ``[random]`` key (its values do not repeat, so
there are no cells).

Nothing else of the sweep is read: not its scenario, not its cache, so a folder copied off a
cluster draws the same map.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from server.figures.canvas import LEGEND_RIGHT, new_figure, plain, png, style_axes
from server.figures.recorded import FigureError, FloatArray
from server.figures.sweepresults import BOOKKEEPING as BOOKKEEPING
from server.figures.sweepresults import RESULTS_CSV as RESULTS_CSV
from server.figures.sweepresults import SEED_KEY as SEED_KEY
from server.figures.sweepresults import SWEEP_JSON as SWEEP_JSON
from server.figures.sweepresults import SweepResults as SweepResults
from server.figures.sweepresults import as_number
from server.figures.sweepresults import is_sweep as is_sweep
from server.figures.sweepresults import load as load

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

#: The measure that says whether a run arrived (empty: it never did).
ARRIVAL = "arrival_time"
#: The measure compared with PASSIVITY_TOLERANCE.
PASSIVITY = "passivity_excess"
#: A run broke passivity when its ``passivity_excess`` is above this. A passive network
#: (``scattering``, ``direct``) shows O(h) numerical excess: 1.8e-5 in the paper's 600 s
#: run at dt = 0.01, and up to 3.9e-3 with a moving reference through a link layer
#: (docs/model.md); the naive ``delayed`` scheme shows 0.26 on the paper's own gains.
PASSIVITY_TOLERANCE = 1e-2
#: Colours go on a log scale when every value is > 0 and the largest is at least this many
#: times the smallest (arrival times stay linear; final errors from 1e-6 m to 1 m do not).
LOG_SPAN = 100.0
#: The narrowest figure (in): room for the title and the marks' legend under it.
MIN_WIDTH = 7.0
#: Most panels (values of ``--facet``) in one figure, and per row of it.
MAX_PANELS = 12
PANELS_PER_ROW = 3
#: Cells per axis up to which each cell's marks are drawn (beyond, they would hide the map).
MAX_MARKED = 40
#: The figure's colour map, and the colour of a cell where no run has a value.
CMAP = "viridis"
EMPTY_COLOUR = "#d9d9d9"
#: The marks: a run that never arrived (black x) and one that broke passivity (red ring).
NEVER_MARK: Mapping[str, Any] = MappingProxyType(
    {"marker": "x", "color": "black", "linewidths": 1.1}
)
BROKE_MARK: Mapping[str, Any] = MappingProxyType(
    {"marker": "o", "facecolors": "none", "edgecolors": "#d62728", "linewidths": 1.3}
)


class ChoiceError(FigureError):
    """A bad --x, --y, --measure or --facet: ``option`` (``"x"``...), the ``value`` given
    (None: missing) and the message, which lists the valid ones."""

    def __init__(self, option: str, value: str | None, message: str) -> None:
        super().__init__(message)
        self.option = option
        self.value = value


def check(
    results: SweepResults, x: str | None, y: str | None, measure: str | None, facet: str | None
) -> tuple[str, str | None, str, str | None]:
    """``(x, y, measure, facet)`` when they name distinct swept keys and a measure; else a
    FigureError naming the option and its value, and listing the valid ones."""
    keys = ", ".join(results.keys) or "none"
    if x is None or measure is None:
        raise ChoiceError(
            "x" if x is None else "measure",
            None,
            "a sweep's map needs --x KEY and --measure NAME; "
            f"keys: {keys}; measures: {', '.join(results.measures)}",
        )
    chosen: list[str] = []
    for option, key in (("--x", x), ("--y", y), ("--facet", facet)):
        if key is None:
            continue
        if key not in results.keys:
            raise ChoiceError(
                option[2:], key, f"{option} {key}: not a swept key of this sweep; keys: {keys}"
            )
        if key in chosen:
            raise ChoiceError(
                option[2:], key, f"{option} {key}: already on another axis; give each key once"
            )
        chosen.append(key)
    if measure not in results.measures:
        raise ChoiceError(
            "measure",
            measure,
            f"--measure {measure}: not a measure of this sweep; "
            f"measures: {', '.join(results.measures)}",
        )
    if facet is not None and len(results.values(facet)) > MAX_PANELS:
        raise ChoiceError(
            "facet",
            facet,
            f"--facet {facet}: {len(results.values(facet))} values, more panels than "
            f"MAX_PANELS = {MAX_PANELS}",
        )
    return x, y, measure, facet


@dataclass(frozen=True)
class Panel:
    """One panel's cells, rows ``ys`` by columns ``xs`` (a line: one row, ``ys == ("",)``).

    ``median``: the measure's median over the cell's runs that have it, NaN when none has;
    ``runs``: the cell's runs; ``never``: how many never arrived (``arrival_time``, or the
    measure, null); ``broke``: how many broke passivity (``passivity_excess`` above
    PASSIVITY_TOLERANCE). Each is shape (len(ys), len(xs))."""

    title: str
    xs: tuple[str, ...]
    ys: tuple[str, ...]
    median: FloatArray
    runs: IntArray
    never: IntArray
    broke: IntArray


def flags(results: SweepResults, measure: str) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Per run: the measure (NaN when null), whether it never arrived, whether it broke
    passivity."""
    value = results.column(measure)
    never = np.isnan(value)
    if ARRIVAL in results.measures:
        never = never | np.isnan(results.column(ARRIVAL))
    broke = np.zeros(len(results.rows), dtype=bool)
    if PASSIVITY in results.measures:
        broke = results.column(PASSIVITY) > PASSIVITY_TOLERANCE  # NaN > t is False
    return value, never, broke


def panels(
    results: SweepResults, x: str, y: str | None, measure: str, facet: str | None
) -> list[Panel]:
    """The cells of every panel (one per value of ``facet``, else one)."""
    value, never, broke = flags(results, measure)
    xs = tuple(results.values(x))
    ys = tuple(results.values(y)) if y is not None else ("",)
    col = {v: i for i, v in enumerate(xs)}
    line = {v: i for i, v in enumerate(ys)}
    out = []
    for f in results.values(facet) if facet is not None else [""]:
        cells: list[list[list[int]]] = [[[] for _ in xs] for _ in ys]
        for k, row in enumerate(results.rows):
            if facet is None or row[facet] == f:
                cells[line[row[y]] if y is not None else 0][col[row[x]]].append(k)
        shape = (len(ys), len(xs))
        median = np.full(shape, np.nan)
        runs, nev, brk = (np.zeros(shape, dtype=np.int64) for _ in range(3))
        for i, j in np.ndindex(shape):
            ks = cells[i][j]
            have = value[ks][~np.isnan(value[ks])]
            if have.size:
                median[i, j] = float(np.median(have))
            runs[i, j], nev[i, j], brk[i, j] = len(ks), int(never[ks].sum()), int(broke[ks].sum())
        out.append(
            Panel(f"{facet} = {f}" if facet is not None else "", xs, ys, median, runs, nev, brk)
        )
    return out


def norm(values: FloatArray) -> Normalize:
    """The colour (or y) scale of the finite ``values``: logarithmic when all are > 0 and
    span at least LOG_SPAN, else linear."""
    from matplotlib.colors import LogNorm, Normalize

    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return Normalize(0.0, 1.0)
    lo, hi = float(finite.min()), float(finite.max())
    if lo > 0 and hi >= LOG_SPAN * lo:
        return LogNorm(lo, hi)
    if lo == hi:
        return Normalize(lo - 0.5 * abs(lo) - 0.5, hi + 0.5 * abs(hi) + 0.5)
    return Normalize(lo, hi)


def _others(results: SweepResults, used: Sequence[str | None]) -> str:
    rest = [k for k in results.keys if k not in used and len(results.values(k)) > 1]
    return f"median over {', '.join(rest)}" if rest else "one run per cell"


def draw(
    results: SweepResults,
    x: str | None,
    y: str | None,
    measure: str | None,
    facet: str | None = None,
) -> Figure:
    """The map of ``measure`` over ``x`` (and ``y``), one panel per value of ``facet``."""
    x, y, measure, facet = check(results, x, y, measure, facet)
    if x in results.random or (y is not None and y in results.random):
        return _points(results, x, y, measure, facet)
    cells = panels(results, x, y, measure, facet)
    if y is None:
        return _lines(results, cells, x, measure, facet)
    return _heat(results, cells, x, y, measure, facet)


def _grid(count: int, width: float, height: float) -> tuple[Figure, list[Axes]]:
    cols = min(count, PANELS_PER_ROW)
    rows = math.ceil(count / cols)
    fig = new_figure(max(MIN_WIDTH, width * cols + 1.2), height * rows + 0.6)
    axes = [fig.add_subplot(rows, cols, i + 1) for i in range(count)]
    return fig, axes


def _legend(fig: Figure, ax: Axes, what: str) -> None:
    """The marks' meanings, under the figure's title."""
    from matplotlib.lines import Line2D

    handles: list[Artist] = [
        Line2D([], [], ls="none", marker="x", color="black", label="a run never arrived"),
        Line2D(
            [],
            [],
            ls="none",
            marker="o",
            markerfacecolor="none",
            markeredgecolor="#d62728",
            label=f"a run broke passivity ({PASSIVITY} > {PASSIVITY_TOLERANCE:g})",
        ),
    ]
    if what == "heat":
        from matplotlib.patches import Patch

        handles.append(Patch(facecolor=EMPTY_COLOUR, hatch="//", label="no run has a value"))
    fig.legend(
        handles=handles, loc="outside lower center", ncols=len(handles), fontsize=7, frameon=False
    )


def _heat(
    results: SweepResults, cells: list[Panel], x: str, y: str, measure: str, facet: str | None
) -> Figure:
    scale = norm(np.concatenate([p.median.ravel() for p in cells]))
    nx, ny = len(cells[0].xs), len(cells[0].ys)
    side = min(4.2, max(2.6, 0.22 * max(nx, ny)))
    fig, axes = _grid(len(cells), side * max(1.0, nx / ny) ** 0.5, side)
    image = None
    for ax, p in zip(axes, cells, strict=True):
        ax.set_facecolor(EMPTY_COLOUR)
        masked = np.ma.masked_invalid(p.median)
        image = ax.pcolormesh(
            np.arange(nx + 1) - 0.5, np.arange(ny + 1) - 0.5, masked, cmap=CMAP, norm=scale
        )
        empty = np.argwhere(np.isnan(p.median))
        for i, j in empty:
            ax.add_patch(_hatched(j, i))
        if max(nx, ny) <= MAX_MARKED:
            _marks(ax, p, size=max(12.0, 900.0 / max(nx, ny) ** 1.6))
        _ticks(ax.set_xticks, ax.set_xticklabels, p.xs)
        _ticks(ax.set_yticks, ax.set_yticklabels, p.ys)
        ax.set_xlim(-0.5, nx - 0.5)
        ax.set_ylim(-0.5, ny - 0.5)
        ax.set_xlabel(plain(x), fontsize=8)
        ax.set_ylabel(plain(y), fontsize=8)
        ax.tick_params(labelsize=7)
        if p.title:
            ax.set_title(plain(p.title), fontsize=9)
    assert image is not None
    bar = fig.colorbar(image, ax=axes, shrink=0.9)
    bar.set_label(plain(measure), fontsize=8)
    bar.ax.tick_params(labelsize=7)
    fig.suptitle(
        plain(f"{results.label}: {measure}, {_others(results, (x, y, facet))}"), fontsize=10
    )
    _legend(fig, axes[0], "heat")
    return fig


def _hatched(j: int, i: int) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(
        (j - 0.5, i - 0.5), 1, 1, facecolor=EMPTY_COLOUR, hatch="//", edgecolor="#a0a0a0", lw=0
    )


def _ticks(set_ticks: Any, set_labels: Any, values: Sequence[str]) -> None:
    """Every value's label when few, else about a dozen of them."""
    step = max(1, math.ceil(len(values) / 12))
    at = list(range(0, len(values), step))
    set_ticks(at)
    set_labels([plain(_short(values[k])) for k in at])


def _short(text: str) -> str:
    n = as_number(text)
    return f"{n:.4g}" if n is not None and len(text) > 6 else text


def _marks(ax: Axes, p: Panel, size: float) -> None:
    never = np.argwhere(p.never > 0)
    broke = np.argwhere(p.broke > 0)
    if len(broke):
        ax.scatter(broke[:, 1], broke[:, 0], s=size * 2.2, zorder=3, **BROKE_MARK)
    if len(never):
        ax.scatter(never[:, 1], never[:, 0], s=size, zorder=4, **NEVER_MARK)


def _lines(
    results: SweepResults, cells: list[Panel], x: str, measure: str, facet: str | None
) -> Figure:
    from matplotlib.colors import LogNorm

    fig = new_figure(6.4, 3.8)
    ax = fig.add_subplot(1, 1, 1)
    style_axes(ax)
    xs = cells[0].xs
    numbers = [as_number(v) for v in xs]
    numeric = all(n is not None for n in numbers)
    at = np.array(numbers, dtype=float) if numeric else np.arange(len(xs), dtype=float)
    for k, p in enumerate(cells):
        colour = f"C{k % 10}"
        ax.plot(at, p.median[0], "-o", color=colour, ms=3, lw=1.2, label=plain(p.title) or None)
        mark = p.never[0] > 0
        # A run that never arrived may have no value: mark it on the axis' floor.
        floor = _floored(p.median[0], p.median)
        ax.scatter(at[mark], floor[mark], s=40, zorder=4, **NEVER_MARK)
        brk = p.broke[0] > 0
        ax.scatter(at[brk], floor[brk], s=90, zorder=3, **BROKE_MARK)
    if isinstance(norm(np.concatenate([p.median.ravel() for p in cells])), LogNorm):
        ax.set_yscale("log")
    if not numeric:
        _ticks(ax.set_xticks, ax.set_xticklabels, xs)
    ax.set_xlabel(plain(x), fontsize=8)
    ax.set_ylabel(plain(measure), fontsize=8)
    if facet is not None:
        ax.legend(**LEGEND_RIGHT)
    fig.suptitle(plain(f"{results.label}: {measure}, {_others(results, (x, facet))}"), fontsize=10)
    _legend(fig, ax, "lines")
    return fig


def _floored(values: FloatArray, among: FloatArray) -> FloatArray:
    """``values`` with each NaN (a run without a value) at the least finite value of
    ``among`` (0 when none), so that its mark sits on the panel's floor."""
    finite = among[np.isfinite(among)]
    return np.where(np.isnan(values), float(finite.min()) if finite.size else 0.0, values)


def _points(
    results: SweepResults, x: str, y: str | None, measure: str, facet: str | None
) -> Figure:
    """Each run a point (an axis is a [random] key: no two runs share a cell)."""
    value, never, broke = flags(results, measure)
    facets = results.values(facet) if facet is not None else [""]
    scale = norm(value)
    fig, axes = _grid(len(facets), 3.6, 3.2)
    shown = None
    for ax, f in zip(axes, facets, strict=True):
        style_axes(ax)
        pick = np.array([facet is None or row[facet] == f for row in results.rows])
        px = _axis(results, x)[pick]
        if y is None:
            py = _floored(value[pick], value[pick])
            ax.scatter(px, py, s=10, color="C0")
        else:
            py = _axis(results, y)[pick]
            shown = ax.scatter(px, py, c=value[pick], s=14, cmap=CMAP, norm=scale)
        ax.scatter(px[broke[pick]], py[broke[pick]], s=60, zorder=3, **BROKE_MARK)
        ax.scatter(px[never[pick]], py[never[pick]], s=24, zorder=4, **NEVER_MARK)
        ax.set_xlabel(plain(x), fontsize=8)
        ax.set_ylabel(plain(y or measure), fontsize=8)
        if facet is not None:
            ax.set_title(plain(f"{facet} = {f}"), fontsize=9)
    if shown is not None:
        fig.colorbar(shown, ax=axes, shrink=0.9).set_label(plain(measure), fontsize=8)
    fig.suptitle(plain(f"{results.label}: {measure}, every run"), fontsize=10)
    _legend(fig, axes[0], "points")
    return fig


def _axis(results: SweepResults, key: str) -> FloatArray:
    """A key's value per run as a number (its rank among the values when not numbers)."""
    values = results.values(key)
    rank = {v: i for i, v in enumerate(values)}
    numbers = [as_number(v) for v in values]
    if all(n is not None for n in numbers):
        return np.array([float(row[key]) for row in results.rows])
    return np.array([float(rank[row[key]]) for row in results.rows])


def default_out(folder: str | Path, measure: str) -> Path:
    """Where ``hrn plot`` writes a sweep's map unless told: ``DIR/map-<measure>.png``."""
    return Path(folder) / f"map-{measure}.png"


def render(
    folder: str | Path,
    x: str | None,
    y: str | None,
    measure: str | None,
    facet: str | None = None,
) -> bytes:
    """The map of the sweep in ``folder``, as PNG bytes."""
    return png(draw(load(folder), x, y, measure, facet))
