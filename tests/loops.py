"""Synthetic operator records for the analysis' tests: a known discrete operator in a closed
loop with a simple plant (z' = u_h, the robots as one integrator), driven by a reference of
steps or sines, with noise. Written tick by tick, independently of ``server.transfer``, so
that the fit's simulation is checked against another implementation."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from server.identify import Signals

FloatArray = NDArray[np.float64]


def steps(n: int, dt: float, seed: int, interval: float = 15.0, moves: int = 10) -> FloatArray:
    """q_r (n, 2), m: from (1, 1), a jump of 0.3..0.5 m in a random direction every
    ``interval`` s, ``moves`` times (the lab simulator's reference)."""
    rng = np.random.default_rng(seed)
    r = np.empty((n, 2))
    pos = np.array([1.0, 1.0])
    every = round(interval / dt)
    for k in range(n):
        if k and k % every == 0 and k // every <= moves:
            th, length = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 0.5)
            pos = pos + length * np.array([math.cos(th), math.sin(th)])
        r[k] = pos
    return r


def multisine(n: int, dt: float, seed: int, amplitude: float = 0.02) -> FloatArray:
    """q_r (n, 2), m: (1, 1) plus sines every 0.05 Hz from 0.05 to 1.5 Hz, random phases
    (closer than Welch's frequency step, so that the coherent bins join into one band)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    r = np.ones((n, 2))
    for f in np.arange(1, 31) * 0.05:
        r += amplitude * np.sin(2 * math.pi * f * t[:, None] + rng.uniform(0, 2 * math.pi, 2))
    return r


def proportional_loop(
    r: FloatArray,
    dt: float,
    gain: float = 0.8,
    delay: float = 0.3,
    lag: float = 0.2,
    noise: float = 0.005,
    seed: int = 1,
    moving: bool = True,
) -> Signals:
    """The proportional operator u[k] = (1 - a) u[k-1] + a (K e[k-d] + noise) (a = 1 -
    exp(-h/T), e held at e[0] before the start) closing the loop z[k+1] = z[k] + h u[k]
    from z = (1, 1) - (0.4, 0.3)."""
    rng = np.random.default_rng(seed)
    n, d = len(r), round(delay / dt)
    alpha = 1.0 - math.exp(-dt / lag) if lag > 0 else 1.0
    e, u = np.empty((n, 2)), np.empty((n, 2))
    z, uc = np.array([0.6, 0.7]), np.zeros(2)
    for k in range(n):
        e[k] = r[k] - z
        v = gain * e[max(0, k - d)] + rng.normal(0.0, noise, 2)
        uc = uc + alpha * (v - uc)
        u[k] = uc
        z = z + dt * uc
    return Signals(np.arange(n) * dt, e, u, r if moving else None, dt)
