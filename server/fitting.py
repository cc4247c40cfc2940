"""The operator model fitted to a trial: e and u_h per tick in, a :class:`Fit` out.

What flows through it: e (shape (N, a), m) and u_h (shape (N, a), m/s) of a axes (1 or 2;
the axes share one operator), and the model's name. The fit minimises the squared error of
u_h against the model's response to the recorded e, simulated with the operators' own
discrete transfer (``server.operator.transfer`` and ``respond``), so the fitted parameters
are those of the model that ``[operator]`` would run:

1. the delay: an equation-error (ARX) least squares u[k] = a u[k-1] + c e[k-d], linear in
   (a, c), for every d up to MAX_DELAY; the d with the smallest residual, and (a, c) as the
   starting point (c / (1 - a) is K, -h / ln a is T);
2. the output error: ``scipy.optimize.least_squares`` on the continuous parameters (K, T,
   and T_L, T_N for ``precision``) at that d, then at its neighbours while they do better.

``respond`` starts as the models start (e held at e[0] before the first tick, u at rest),
so the output error counts every tick; the equation error starts at MAX_DELAY (it needs
e[k-d] recorded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq, least_squares

from server.transfer import Discrete, respond, transfer

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

#: The models the analysis fits.
MODELS = ("proportional", "precision")
#: The longest reaction delay searched (s).
MAX_DELAY = 1.5
#: Frequencies the fit's passive band is searched over: from W_LOW (rad/s) to Nyquist.
W_LOW = 1e-3
W_POINTS = 4000


@dataclass(frozen=True)
class Fit:
    """K e^{-tau s} (T_L s + 1) / ((T s + 1)(T_N s + 1)) fitted (T_L = T_N = 0 for
    ``proportional``), with its variance accounted for.

    Attributes
    ----------
    model : ``proportional`` or ``precision``.
    gain : K (1/s). delay : tau (s), a whole number of ticks.
    lag, lead, neuromuscular : T (T_I), T_L, T_N (s).
    vaf : 100 (1 - var(u - u_fit) / var(u)), %.
    """

    model: str
    gain: float
    delay: float
    lag: float
    lead: float
    neuromuscular: float
    vaf: float

    def response(self, w: FloatArray) -> ComplexArray:
        """G(jw) of the continuous model at w (rad/s)."""
        s = 1j * np.asarray(w, dtype=np.float64)
        g = (
            self.gain
            * np.exp(-s * self.delay)
            * (self.lead * s + 1)
            / ((self.lag * s + 1) * (self.neuromuscular * s + 1))
        )
        out: ComplexArray = np.asarray(g, dtype=np.complex128)
        return out

    def passive_band_upper(self, dt: float) -> float:
        """The highest w (rad/s) up to which Re G(jw) >= 0 continuously from 0: the first
        zero of Re G; 0 when K <= 0; Nyquist (pi / dt) when Re G stays >= 0 below it."""
        if self.gain <= 0:
            return 0.0
        top = math.pi / dt
        w = np.geomspace(W_LOW, top, W_POINTS)
        re = self.response(w).real
        neg = np.flatnonzero(re < 0)
        if len(neg) == 0:
            return top
        i = int(neg[0])
        if i == 0:
            return float(w[0])
        root: float = brentq(
            lambda x: float(self.response(np.array([x])).real[0]), w[i - 1], w[i], xtol=1e-12
        )
        return root

    def discrete(self, dt: float) -> Discrete:
        """The model's discrete transfer (``server.operator.transfer``)."""
        return transfer(
            self.model, dt, self.gain, self.delay, self.lag, self.lead, self.neuromuscular
        )

    def as_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"gain": self.gain, "delay": self.delay, "lag": self.lag}
        if self.model == "precision":
            out["lead"], out["neuromuscular"] = self.lead, self.neuromuscular
        out["vaf"] = self.vaf
        return out


def _two(e: FloatArray) -> FloatArray:
    """e (N, a) as ``respond`` takes it, (N, 2), unused columns zero."""
    out = np.zeros((len(e), 2))
    out[:, : e.shape[1]] = e
    return out


def arx_delay(e: FloatArray, u: FloatArray, dmax: int, skip: int) -> tuple[int, float, float]:
    """(d, a, c) of the least-squares u[k] = a u[k-1] + c e[k-d] over k >= skip (every
    axis's rows stacked), d in 0..dmax with the smallest residual (by the normal
    equations: two unknowns, so a 2 x 2 solve per d)."""
    n = len(u)
    target, prev = u[skip:], u[skip - 1 : n - 1]
    tt, pp, pt = (float((x * y).sum()) for x, y in ((target, target), (prev, prev), (prev, target)))
    best: tuple[float, int, float, float] | None = None
    for d in range(dmax + 1):
        ed = e[skip - d : n - d]
        ee, pe, et = (float((x * y).sum()) for x, y in ((ed, ed), (prev, ed), (ed, target)))
        det = pp * ee - pe * pe
        if det <= 1e-12 * max(pp * ee, 1e-300):
            continue
        a = (ee * pt - pe * et) / det
        c = (pp * et - pe * pt) / det
        cost = tt - a * pt - c * et  # the residual's sum of squares at the solution
        if best is None or cost < best[0]:
            best = (cost, d, a, c)
    if best is None:
        return 0, 0.0, 0.0
    return best[1], best[2], best[3]


def fit_model(e: FloatArray, u: FloatArray, dt: float, model: str) -> Fit:
    """The ``model`` fitted to e (N, a) and u (N, a) recorded every dt s (module docstring).
    Needs N > 2 MAX_DELAY / dt + 2 (the analysis checks the record first)."""
    e = np.asarray(e, dtype=np.float64).reshape(len(e), -1)
    u = np.asarray(u, dtype=np.float64).reshape(len(u), -1)
    axes = e.shape[1]
    dmax = min(round(MAX_DELAY / dt), max(0, len(e) // 4))
    skip = dmax + 1
    if len(e) <= skip + 1:
        raise ValueError(f"a fit needs more than {skip + 1} ticks, got {len(e)}")
    d0, a, c = arx_delay(e, u, dmax, skip)
    gain0 = c / (1 - a) if abs(1 - a) > 1e-9 else c
    lag0 = -dt / math.log(a) if 0 < a < 1 else 0.0
    e2, target = _two(e), u
    centred = target - target.mean(axis=0)
    total = float((centred * centred).sum())

    # Every parameter (>= 0, as transfer requires) enters as the square of an unknown:
    # unbounded, so that MINPACK's Levenberg-Marquardt (far cheaper than the bounded solvers
    # on N x p Jacobians) applies.
    def params(theta: FloatArray) -> tuple[float, float, float, float]:
        sq = [float(x) ** 2 for x in theta]
        if model == "precision":
            return sq[0], sq[2], sq[1], sq[3]
        return sq[0], sq[1], 0.0, 0.0

    def residual(theta: FloatArray, d: int) -> FloatArray:
        gain, lag, lead, nm = params(theta)
        sim = respond(transfer(model, dt, gain, d * dt, lag, lead, nm), e2)[:, :axes]
        out: FloatArray = (sim - target).ravel()
        return out

    root, k0 = math.sqrt(max(lag0, dt)), math.sqrt(max(gain0, 1e-3))
    if model == "precision":
        starts = [
            np.array([k0, math.sqrt(dt), root, math.sqrt(dt)]),
            np.array([k0, math.sqrt(0.1), math.sqrt(lag0 + 0.1), math.sqrt(0.05)]),
        ]
    else:
        starts = [np.array([k0, root])]

    def solve(d: int, guesses: list[FloatArray]) -> tuple[float, FloatArray]:
        best: tuple[float, FloatArray] | None = None
        for x0 in guesses:
            sol = least_squares(residual, x0, method="lm", args=(d,), x_scale="jac")
            cost = float(sol.fun @ sol.fun)
            if best is None or cost < best[0]:
                best = (cost, np.asarray(sol.x, dtype=np.float64))
        assert best is not None
        return best

    costs = {d0: solve(d0, starts)}
    for step in (-1, 1):  # walk to the neighbours while they do better
        d = d0
        while 0 <= d + step <= dmax:
            nxt = d + step
            costs[nxt] = solve(nxt, [costs[d][1]])
            if costs[nxt][0] >= costs[d][0]:
                break
            d = nxt
    d_best = min(costs, key=lambda k: costs[k][0])
    theta = costs[d_best][1]
    gain, lag, lead, nm = params(theta)
    res = residual(theta, d_best).reshape(-1, axes)
    res = res - res.mean(axis=0)
    vaf = 100.0 * (1.0 - float((res * res).sum()) / total) if total > 0 else 0.0
    return Fit(model, gain, d_best * dt, lag, lead, nm, vaf)


__all__ = ["MAX_DELAY", "MODELS", "Fit", "arx_delay", "fit_model"]
