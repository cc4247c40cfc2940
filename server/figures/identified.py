"""``operator.png``: a trial's operator analysis (``server.identify``) as one figure.

What flows through it: an :class:`~server.identify.Analysis` (or a recorded trial, analysed
here) in, a ``matplotlib.figure.Figure`` out, drawn on the figures' canvas. Four panels:

- |G(jw)| of the estimate per axis (points; faint outside the coherent band) with the pooled
  fit over it (line), the passive band of the fit shaded, the estimate's upper end dashed;
- the phase of both, with -90 degrees (where Re G turns negative) marked;
- the coherence per axis, with the 0.5 threshold;
- the running supply of the operator, the integral of e^T u_h from 0 to t, and its minimum.
"""

from __future__ import annotations

import textwrap
from typing import TYPE_CHECKING

import numpy as np

from server.figures.canvas import LEGEND_RIGHT, new_figure, plain, style_axes, thin
from server.figures.recorded import Recorded
from server.identify import Analysis, Result, Signals, analyze
from server.spectra import COHERENCE

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: The axes' colours (x, y) and the fit's.
AXIS_COLOURS = ("#1f4fd1", "#e66100")
FIT_COLOUR = "#1b1b1b"
#: The passive band's shade.
PASSIVE_COLOUR = "#2ca02c"
#: The highest frequency drawn (rad/s): people act well below it.
W_TOP = 50.0
#: Characters a line of the verdict under the figure holds.
VERDICT_WIDTH = 110
#: The phase axis (degrees): enough for a delay's first half turns.
PHASE_LIMITS = (-360.0, 30.0)


def operator(trial: Recorded, model: str = "proportional") -> Figure:
    """``operator.png`` of a recorded trial, the ``model`` fitted."""
    return draw(analyze(Signals.of_trial(trial), model), trial.label)


def _shade(ax: Axes, result: Result, legend: bool) -> None:
    top = result.passive_band_fit
    if top is not None and top > 0:
        ax.axvspan(
            0.0,
            top,
            color=PASSIVE_COLOUR,
            alpha=0.12,
            lw=0,
            label=f"passive band of the fit (< {top:.3g} rad/s)" if legend else None,
        )
    if result.passive_band_estimate is not None:
        est = result.passive_band_estimate
        ax.axvline(
            est,
            color=PASSIVE_COLOUR,
            ls="--",
            lw=0.9,
            label=f"passive band of the estimate (< {est:.3g} rad/s)" if legend else None,
        )


def draw(analysis: Analysis, label: str) -> Figure:
    """The four panels (module docstring) of an analysis; ``label`` names the trial."""
    fig = new_figure(7.2, 8.4)
    mag, phase, coh, supply = fig.subplots(4, 1)
    for ax in (mag, phase, coh, supply):
        style_axes(ax)
    both = analysis.both
    w_all: list[float] = []
    for result, colour in zip((analysis.x, analysis.y), AXIS_COLOURS, strict=True):
        est = result.estimate
        if est is None:
            continue
        inside = np.zeros(len(est.w), dtype=bool)
        if est.band is not None:
            inside[est.band] = True
        kind = "instrumental" if est.instrumental else "direct"
        for ax, values in ((mag, np.abs(est.G)), (phase, np.degrees(np.unwrap(np.angle(est.G))))):
            ax.plot(est.w[~inside], values[~inside], ".", ms=2.5, color=colour, alpha=0.25)
            ax.plot(
                est.w[inside],
                values[inside],
                ".",
                ms=3.5,
                color=colour,
                label=f"{result.name}: estimate ({kind})",
            )
        coh.plot(est.w, est.coherence, color=colour, lw=1.0, label=result.name)
        w_all.extend([float(est.w[0]), min(float(est.w[-1]), W_TOP)])
    if w_all:
        w = np.geomspace(min(w_all), max(w_all), 600)
        if both.fit is not None:
            g = both.fit.response(w)
            f = both.fit
            name = (
                f"fit: K = {f.gain:.3g}, $\\tau$ = {f.delay:.3g} s, T = {f.lag:.3g} s"
                + (
                    f",\n$T_L$ = {f.lead:.3g} s, $T_N$ = {f.neuromuscular:.3g} s"
                    if f.model == "precision"
                    else ""
                )
                + f" (VAF {f.vaf:.1f}%)"
            )
            mag.plot(w, np.abs(g), color=FIT_COLOUR, lw=1.3, label=name)
            phase.plot(w, np.degrees(np.unwrap(np.angle(g))), color=FIT_COLOUR, lw=1.3)
        for ax in (mag, phase, coh):
            ax.set_xscale("log")
            ax.set_xlim(min(w_all), max(w_all))
            _shade(ax, both, ax is mag)
        mag.set_yscale("log")
        phase.set_ylim(*PHASE_LIMITS)
    phase.axhline(-90.0, color="#7f7f7f", lw=0.8, ls=":")
    coh.axhline(COHERENCE, color="#7f7f7f", lw=0.8, ls=":")
    coh.set_ylim(0.0, 1.02)
    mag.set_ylabel("|G| [1/s]")
    phase.set_ylabel("phase [deg]")
    coh.set_ylabel("coherence")
    coh.set_xlabel("$\\omega$ [rad/s]")
    t = analysis.signals.t
    colours = (*AXIS_COLOURS, FIT_COLOUR)
    for result, colour in zip((analysis.x, analysis.y, both), colours, strict=True):
        name = "$e^T u_h$" if result.name == "both" else f"$e_{result.name} u_{{h,{result.name}}}$"
        supply.plot(thin(t), thin(result.supply), color=colour, lw=1.0, label=f"$\\int$ {name}")
    if both.min_supply is not None:
        supply.axhline(both.min_supply, color=FIT_COLOUR, ls=":", lw=0.8)
    if len(t):
        supply.set_xlim(float(t[0]), float(t[-1]))
    supply.set_xlabel("t [s]")
    supply.set_ylabel("running supply [m$^2$/s]")
    mag.set_title(f"{plain(label)}: the operator, {analysis.model}", fontsize=10)
    verdict = _verdict(analysis)
    supply.set_title(verdict, fontsize=8, loc="left")
    for ax in (mag, coh, supply):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(**LEGEND_RIGHT)
    return fig


def _verdict(analysis: Analysis) -> str:
    """One line (or a few) under the figure's last panel: the passive band, or why not."""
    b = analysis.both
    if b.reasons:
        return textwrap.fill("not conclusive: " + "; ".join(b.reasons), VERDICT_WIDTH)
    parts = []
    if b.passive_band_fit is not None:
        parts.append(f"passive up to {b.passive_band_fit:.3g} rad/s (fit)")
    if b.passive_band_estimate is not None:
        parts.append(f"{b.passive_band_estimate:.3g} rad/s (estimate)")
    if b.shortage is not None:
        parts.append(f"shortage {b.shortage:.3g} 1/s")
    return ", ".join(parts)


__all__ = ["draw", "operator"]
