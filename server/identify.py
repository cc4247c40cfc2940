"""The operator, measured: a recorded trial's e and u_h in, ``operator.json``'s numbers out.

What flows through it: the operator's signals of one trial (:class:`Signals`: e = q_r - z as
the operator saw it, u_h as the operator sent it, q_r when it moves, all per tick), then per
axis and for both axes pooled

- a non-parametric estimate of G(jw) from e to u_h (:mod:`server.spectra`: Welch spectra,
  instrumental through q_r when the reference moves, its coherence and coherent band);
- a parametric fit of the operator model by least squares on the time series
  (:mod:`server.fitting`, simulating with ``server.operator.respond``);
- the passivity indices of issue 12 (``passive_band_upper``, ``shortage``, ``strict_index``,
  ``time_domain_index``, ``min_supply``);

into an :class:`Analysis` whose :meth:`Analysis.as_json` is ``operator.json``. When the data
cannot back a number (too few samples, no excitation, no response, low coherence, a poor
fit) the number is None (``null``) and ``reasons`` says why. The equations are in
docs/model.md, "Identifying the operator"; how to read the results in docs/operator.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from server.fitting import MODELS, Fit, fit_model
from server.rows import RowLayout
from server.spectra import COHERENCE, Estimate, estimate

if TYPE_CHECKING:  # the figures import this module: no cycle at run time
    from server.figures.recorded import Recorded

FloatArray = NDArray[np.float64]

#: Fewest ticks the analysis runs on: Welch needs several segments of at least 64 ticks.
MIN_SAMPLES = 512
#: Smallest RMS of e (m) that counts as an excitation.
MIN_EXCITATION = 1e-3
#: Smallest RMS of u_h (m/s) that counts as a response.
MIN_RESPONSE = 1e-4
#: Smallest variance accounted for (%) of a fit whose numbers are reported.
MIN_VAF = 50.0
#: The axes, in the order of the signals' columns.
AXES = ("x", "y")


@dataclass(frozen=True)
class Signals:
    """The operator's signals of one trial, one row a tick.

    Attributes
    ----------
    t : shape (N,), s.
    e : shape (N, 2), m: q_r - z as the operator saw it (``zshown`` when recorded, else z).
    u : shape (N, 2), m/s: u_h as the operator sent it (``uhsent`` when recorded, else u_h).
    r : shape (N, 2), m, the reference q_r(t) when it moves, else None.
    dt : the tick period (s), the median step of t.
    """

    t: FloatArray
    e: FloatArray
    u: FloatArray
    r: FloatArray | None
    dt: float

    @classmethod
    def of_rows(
        cls, rows: FloatArray, layout: RowLayout, position: Sequence[float], dt: float
    ) -> Signals:
        """From sample rows (shape (N, layout.width)) read by their layout; ``position``:
        the summary's ``reference.position`` (m), q_r when the rows have no ``qr``;
        ``dt``: the scenario's tick (s), used when there are fewer than two rows."""
        rows = np.asarray(rows, dtype=np.float64)
        t = rows[:, layout.t]
        zs = rows[:, layout.zshown] if layout.zshown is not None else rows[:, layout.z]
        cols = _uhsent(layout)
        u = rows[:, cols] if cols is not None else rows[:, layout.u_h]
        if layout.qr is not None:
            qr = rows[:, layout.qr]
            moving = bool(len(qr) and np.ptp(qr, axis=0).max() > 0)
        else:
            qr = np.broadcast_to(np.asarray(position, dtype=np.float64), zs.shape)
            moving = False
        h = float(np.median(np.diff(t))) if len(t) > 1 else float(dt)
        return cls(t, np.asarray(qr - zs), np.asarray(u), np.asarray(qr) if moving else None, h)

    @classmethod
    def of_trial(cls, trial: Recorded) -> Signals:
        """From a ``server.figures.Recorded`` (rows, layout, its scenario)."""
        sc: Mapping[str, Any] = trial.scenario
        return cls.of_rows(
            trial.rows, trial.layout, sc["reference"]["position"], float(sc["sim"]["dt"])
        )


def _uhsent(layout: RowLayout) -> slice | None:
    """Where the rows hold ``uhsent_x/y`` (issue 11's command as sent), if they do."""
    names = layout.columns()
    if "uhsent_x" in names and "uhsent_y" in names:
        i = names.index("uhsent_x")
        if names[i + 1] == "uhsent_y":
            return slice(i, i + 2)
    return None


@dataclass(frozen=True)
class Result:
    """The analysis of one axis (``x``, ``y``) or of both pooled (``both``).

    ``estimate`` and ``fit`` are None when the data could not give them; ``supply``
    (shape (N,), m^2/s) is the running h sum_{j<k} e[j]^T u[j]. Every number is None when
    ``reasons`` says the data cannot back it.
    """

    name: str
    estimate: Estimate | None
    fit: Fit | None
    supply: FloatArray
    passive_band_fit: float | None
    passive_band_estimate: float | None
    shortage: float | None
    strict_index: float | None
    time_domain_index: float | None
    min_supply: float | None
    coherent_band: tuple[float, float] | None
    reasons: tuple[str, ...]

    @property
    def conclusive(self) -> bool:
        return not self.reasons

    def as_json(self) -> dict[str, Any]:
        fit = None if self.fit is None else self.fit.as_json()
        return {
            "fit": fit,
            "passive_band_upper": {
                "fit": self.passive_band_fit,
                "estimate": self.passive_band_estimate,
            },
            "shortage": self.shortage,
            "strict_index": self.strict_index,
            "time_domain_index": self.time_domain_index,
            "min_supply": self.min_supply,
            "coherent_band": None if self.coherent_band is None else list(self.coherent_band),
            "conclusive": self.conclusive,
            "reasons": list(self.reasons),
        }


@dataclass(frozen=True)
class Analysis:
    """A trial's operator analysis: each axis and both pooled (the top level)."""

    model: str
    signals: Signals
    x: Result
    y: Result
    both: Result

    def as_json(self) -> dict[str, Any]:
        """``operator.json``: the pooled numbers at the top level, each axis under its name."""
        s = self.signals
        top = {
            "model": self.model,
            "samples": len(s.t),
            "duration": float(len(s.t) * s.dt),
            "estimator": "instrumental" if s.r is not None else "direct",
            **self.both.as_json(),
        }
        top["x"], top["y"] = self.x.as_json(), self.y.as_json()
        return top


def analyze(signals: Signals, model: str = "proportional") -> Analysis:
    """The operator analysis of a trial's signals with the ``model`` fitted
    (``proportional`` or ``precision``)."""
    if model not in MODELS:
        raise ValueError(f"model: expected one of {', '.join(MODELS)}, got {model!r}")
    x = _analyze(signals, model, (0,), "x")
    y = _analyze(signals, model, (1,), "y")
    both = _analyze(signals, model, (0, 1), "both")
    return Analysis(model, signals, x, y, both)


#: The analysis' columns of a study's trials.csv (``server.dataset``): the pooled numbers of
#: the proportional fit, ``passive_band_upper`` the estimate's (model-free, as ``shortage``
#: and ``strict_index`` are).
STUDY_COLUMNS = (
    "op_gain",
    "op_delay",
    "op_lag",
    "op_vaf",
    "passive_band_upper",
    "shortage",
    "strict_index",
    "time_domain_index",
    "min_supply",
)


def study_row(signals: Signals) -> dict[str, float | None]:
    """The :data:`STUDY_COLUMNS` of a trial (None where the analysis cannot back a number);
    only the pooled analysis is made (a third of the full one's time)."""
    r = _analyze(signals, "proportional", (0, 1), "both")
    f = r.fit
    return {
        "op_gain": None if f is None else f.gain,
        "op_delay": None if f is None else f.delay,
        "op_lag": None if f is None else f.lag,
        "op_vaf": None if f is None else f.vaf,
        "passive_band_upper": r.passive_band_estimate,
        "shortage": r.shortage,
        "strict_index": r.strict_index,
        "time_domain_index": r.time_domain_index,
        "min_supply": r.min_supply,
    }


def _analyze(s: Signals, model: str, axes: tuple[int, ...], name: str) -> Result:
    e, u = s.e[:, axes], s.u[:, axes]
    power = (e * u).sum(axis=1)
    supply = np.concatenate([[0.0], np.cumsum(power[:-1]) * s.dt]) if len(power) else power
    prefix = "" if name == "both" else f"{name}: "
    n = len(s.t)
    if n < MIN_SAMPLES:
        why = f"{prefix}too few samples: {n} ticks < MIN_SAMPLES = {MIN_SAMPLES}"
        return _empty(name, supply, (why,))
    bad = int(n * len(axes) * 2 - np.isfinite(e).sum() - np.isfinite(u).sum())
    if bad:
        why = f"{prefix}bad samples: {bad} values of e or u_h are not finite (NaN or inf)"
        return _empty(name, supply, (why,))
    min_supply = float(supply.min())  # <= 0: the running supply starts at 0
    e_rms = float(np.sqrt((e * e).sum(axis=1).mean()))
    u_rms = float(np.sqrt((u * u).sum(axis=1).mean()))
    if e_rms < MIN_EXCITATION:
        why = (
            f"{prefix}no excitation: RMS of e = {e_rms:.3g} m < MIN_EXCITATION = "
            f"{MIN_EXCITATION:g} m (a reference that moves, or a start away from it, excites)"
        )
        return _empty(name, supply, (why,), min_supply=min_supply)
    tdi = float(power.sum() / (e * e).sum())
    if u_rms < MIN_RESPONSE:
        why = (
            f"{prefix}no response: RMS of u_h = {u_rms:.3g} m/s < MIN_RESPONSE = "
            f"{MIN_RESPONSE:g} m/s (the operator did not act)"
        )
        return _empty(name, supply, (why,), min_supply=min_supply, tdi=tdi)
    reasons: list[str] = []
    r = None if s.r is None else s.r[:, axes]
    est = estimate(e, u, r, s.dt)
    band = est.band
    if band is None:
        reasons.append(
            f"{prefix}low coherence: coherence > {COHERENCE} in {est.coherent_bins} "
            f"contiguous bins, fewer than the {est.min_bins} the estimate needs "
            f"(best {float(np.max(est.coherence, initial=0.0)):.2f})"
        )
    fit = fit_model(e, u, s.dt, model)
    if fit.vaf < MIN_VAF:
        reasons.append(
            f"{prefix}poor fit: VAF = {fit.vaf:.1f}% < MIN_VAF = {MIN_VAF:g}% "
            f"(the {model} model does not describe this operator)"
        )
        good_fit: Fit | None = None
    else:
        good_fit = fit
    band_est = shortage = strict = None
    lohi = None
    if band is not None:
        re = est.G.real[band]
        w = est.w[band]
        lohi = (float(w[0]), float(w[-1]))
        strict = float(re.min())
        shortage = max(0.0, -strict)
        band_est = passive_upper_estimate(w, re)
    return Result(
        name=name,
        estimate=est,
        fit=good_fit,
        supply=supply,
        passive_band_fit=None if good_fit is None else good_fit.passive_band_upper(s.dt),
        passive_band_estimate=band_est,
        shortage=shortage,
        strict_index=strict,
        time_domain_index=tdi,
        min_supply=min_supply,
        coherent_band=lohi,
        reasons=tuple(reasons),
    )


def _empty(
    name: str,
    supply: FloatArray,
    reasons: tuple[str, ...],
    min_supply: float | None = None,
    tdi: float | None = None,
) -> Result:
    return Result(name, None, None, supply, None, None, None, None, tdi, min_supply, None, reasons)


def passive_upper_estimate(w: FloatArray, re: FloatArray) -> float:
    """The highest w (rad/s) up to which Re G >= 0 continuously from the band's lowest
    frequency ``w[0]``: the zero crossing interpolated linearly between the last bin with
    Re G >= 0 and the first with Re G < 0; ``w[0]`` when Re G < 0 there already; the
    band's top ``w[-1]`` when Re G >= 0 throughout (the data say nothing above it)."""
    neg = np.flatnonzero(re < 0)
    if len(neg) == 0:
        return float(w[-1])
    i = int(neg[0])
    if i == 0:
        return float(w[0])
    w0, w1, r0, r1 = float(w[i - 1]), float(w[i]), float(re[i - 1]), float(re[i])
    return w0 + (w1 - w0) * r0 / (r0 - r1)


def proportional_passive_band(delay: float, lag: float) -> float:
    """The analytic passive band of K e^{-tau s}/(T s + 1) (K > 0): the w that solves
    w tau + atan(w T) = pi/2 (rad/s); math.inf when tau = 0 (a lag alone never passes
    -pi/2)."""
    if delay <= 0:
        return math.inf
    lo, hi = 0.0, math.pi / (2 * delay)
    for _ in range(200):  # bisection: the left side grows with w, so one root
        mid = 0.5 * (lo + hi)
        if mid * delay + math.atan(mid * lag) < math.pi / 2:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


__all__ = [
    "AXES",
    "MIN_EXCITATION",
    "MIN_RESPONSE",
    "MIN_SAMPLES",
    "MIN_VAF",
    "STUDY_COLUMNS",
    "Analysis",
    "Result",
    "Signals",
    "analyze",
    "passive_upper_estimate",
    "proportional_passive_band",
    "study_row",
]
