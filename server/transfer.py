"""The operator models' linear part as one discrete transfer, shared with the analysis.

An operator model maps the error it perceives, e = q_r - z (m, per axis), to its command
u_h (m/s). Without noise and before the speed limit that map is linear and the same on both
axes: u[k] = sum_i b[i] e[k-d-i] - sum_{i>=1} a[i] u[k-i] (docs/model.md, "Operator
models"). :func:`transfer` gives (b, a, d) for a model's parameters; :func:`respond`
simulates it on a whole series, which is what ``server.identify`` fits and what the models
compute one tick at a time (tests check the two agree to 1e-12).

Start-up convention, the models': before its first sample the operator has seen e[0]
(its delay line starts full of the first sample), and its output starts at zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: The models :func:`transfer` knows (the others are not linear in e).
LINEAR = ("proportional", "precision")


@dataclass(frozen=True)
class Discrete:
    """u[k] = sum_i b[i] e[k-d-i] - sum_{i>=1} a[i] u[k-i], per axis.

    b : numerator coefficients (m/s per m); a : denominator, a[0] == 1; delay : d (ticks).
    """

    b: tuple[float, ...]
    a: tuple[float, ...]
    delay: int

    def __post_init__(self) -> None:
        if not self.b or not self.a or self.a[0] != 1.0 or self.delay < 0:
            raise ValueError(
                f"a discrete transfer needs b and a non-empty, a[0] == 1 and delay >= 0, got "
                f"b = {self.b}, a = {self.a}, delay = {self.delay}"
            )

    def at(self, omega: FloatArray, dt: float) -> FloatArray:
        """The frequency response at ``omega`` (rad/s, any shape) for tick ``dt`` (s):
        complex, (m/s) per m."""
        w = np.exp(-1j * np.asarray(omega, dtype=np.float64) * dt)
        num = sum(c * w**i for i, c in enumerate(self.b))
        den = sum(c * w**i for i, c in enumerate(self.a))
        out: FloatArray = num / den * w**self.delay
        return out


def _section(tau: float, dt: float) -> tuple[float, float]:
    """Tustin's (T s + 1) times (1 + z^-1): (c + 1) + (1 - c) z^-1, c = 2 T / h."""
    c = 2.0 * tau / dt
    return c + 1.0, 1.0 - c


def _times(p: list[float], q: tuple[float, float] | list[float]) -> list[float]:
    out = [0.0] * (len(p) + len(q) - 1)
    for i, x in enumerate(p):
        for j, y in enumerate(q):
            out[i + j] += x * y
    return out


def transfer(
    model: str,
    dt: float,
    gain: float,
    reaction_delay: float,
    lag: float,
    lead: float = 0.0,
    neuromuscular: float = 0.0,
) -> Discrete:
    """The discrete transfer from e to u_h of ``model`` at tick ``dt`` (s).

    ``proportional``: K e^{-tau s}/(T s + 1) as the model has always computed it,
    u[k] = (1 - alpha) u[k-1] + alpha K e[k-d], alpha = 1 - exp(-h/T) (1 without a lag).
    ``precision``: K e^{-tau s}(T_L s + 1)/((T_I s + 1)(T_N s + 1)) by Tustin's rule
    s -> (2/h)(1 - z^-1)/(1 + z^-1) (a pure lead, with no lag to make it proper, by the
    backward difference s -> (1 - z^-1)/h instead). In both, d = round(tau / h).

    Raises ValueError for another model, a tick that is not > 0, or a negative or
    non-finite time constant, naming it.
    """
    if model not in LINEAR:
        raise ValueError(f"transfer: model must be one of {list(LINEAR)}, got {model!r}")
    values = dict(dt=dt, gain=gain, reaction_delay=reaction_delay, lag=lag, lead=lead)
    values["neuromuscular"] = neuromuscular
    for name, v in values.items():
        if not math.isfinite(v) or v < 0 or (name == "dt" and v == 0):
            limit = "> 0" if name == "dt" else ">= 0"
            raise ValueError(f"transfer: {name} must be finite and {limit}, got {v!r}")
    delay = round(reaction_delay / dt)
    if model == "proportional":
        if lead or neuromuscular:
            raise ValueError(
                "transfer: proportional has no lead or neuromuscular time constant, got "
                f"lead = {lead!r}, neuromuscular = {neuromuscular!r}"
            )
        alpha = 1.0 if lag <= 0 else 1.0 - math.exp(-dt / lag)
        a = (1.0,) if alpha == 1.0 else (1.0, alpha - 1.0)
        return Discrete((alpha * gain,), a, delay)
    lags = [t for t in (lag, neuromuscular) if t > 0]
    if lead > 0 and not lags:
        r = lead / dt
        return Discrete((gain * (1.0 + r), -gain * r), (1.0,), delay)
    num: list[float] = [1.0] if lead <= 0 else list(_section(lead, dt))
    den: list[float] = [1.0]
    for t in lags:
        den = _times(den, _section(t, dt))
    # Each section brings a (1 + z^-1) to the other side: a lead's cancels a lag's.
    for _ in range(len(lags) - (lead > 0)):
        num = _times(num, (1.0, 1.0))
    a0 = den[0]
    return Discrete(tuple(gain * c / a0 for c in num), tuple(c / a0 for c in den), delay)


def respond(d: Discrete, e: FloatArray) -> FloatArray:
    """u (N, 2) (m/s) of the transfer ``d`` to the error e (N, 2) (m), per axis, started as
    the models start: e held at e[0] before the first sample, u zero."""
    e = np.asarray(e, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 2:
        raise ValueError(f"respond: e must have shape (N, 2), got {e.shape}")
    n = e.shape[0]
    if n == 0:
        return np.zeros((0, 2))
    from scipy.signal import lfilter  # here: scipy is slow to import and only fits need it

    # Feed-forward part by shifts of the held series, then the recursion from rest.
    k = np.arange(n)
    v = np.zeros((n, 2))
    for i, c in enumerate(d.b):
        v += c * e[np.maximum(k - d.delay - i, 0)]
    if len(d.a) == 1:
        return v
    out: FloatArray = lfilter([1.0], list(d.a), v, axis=0)
    return out


__all__ = ["LINEAR", "Discrete", "respond", "transfer"]
