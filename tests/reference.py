"""A slow, obvious implementation of docs/model.md, written from the paper's equations, to check
the vectorised core against. One Python loop over edges per tick; the scattering loop is
solved from its implicit definitions (eqs. vij, s1, s2) with a linear solve, not from the
closed form the core uses.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from server.scenario import Scenario

FloatArray = NDArray[np.float64]


def run_reference(s: Scenario, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Simulate ``len(u)`` ticks of scenario ``s`` (kinematic plant, no speed cap) with the
    operator input ``u`` of shape (ticks, 2).

    Returns q, xi of shape (ticks + 1, n, 2) and S_ch of shape (ticks + 1,).
    """
    n, h = s.robots.count, s.sim.dt
    sigma = s.channel.sigma
    kappa = math.sqrt(2 * sigma)
    edges = [(min(a, b) - 1, max(a, b) - 1) for a, b in s.edge_list()]
    a_e, b_e = s.per_edge(s.graph.a), s.per_edge(s.graph.b)
    d_e = [0 if s.channel.kind == "direct" else round(t / h) for t in s.per_edge(s.channel.delay)]
    acc = [i - 1 for i in s.robots.accessible]
    m = len(acc)
    q_r = np.array(s.reference.position)
    s_q = np.array([math.sqrt(sigma / 2) * q_r, np.zeros(2)])  # (2 parts, 2 axes)
    x = np.zeros((n, 2, 2))  # robot, part (q, xi), axis
    x[:, 0, :] = s.initial_list()
    x0 = x.copy()
    steady = s.channel.history == "steady"
    ticks = len(u)
    # Emitted waves per edge and tick: splus[e][k] from side i, sminus[e][k] from side j.
    splus: list[dict[int, FloatArray]] = [{} for _ in edges]
    sminus: list[dict[int, FloatArray]] = [{} for _ in edges]
    states: list[FloatArray] = [x[:, 0].copy()]
    xis: list[FloatArray] = [x[:, 1].copy()]
    energy = np.zeros(ticks + 1)

    def before(e: int, k: int, plus: bool) -> FloatArray:
        i, j = edges[e]
        if not steady:
            return np.zeros((2, 2))
        return sigma * x0[i] / kappa if plus else -sigma * x0[j] / kappa

    def wave(e: int, k: int, plus: bool) -> FloatArray:
        store = splus[e] if plus else sminus[e]
        return store[k] if k >= 0 else before(e, k, plus)

    def channel_energy(k: int) -> float:
        total = 0.0
        for e in range(len(edges)):
            if s.channel.kind != "scattering" or d_e[e] == 0:
                continue
            for kk in range(k - d_e[e], k):
                total += float(((wave(e, kk, True) - s_q) ** 2).sum())
                total += float(((wave(e, kk, False) + s_q) ** 2).sum())
        return 0.5 * h * total / m

    energy[0] = channel_energy(0)
    history: list[FloatArray] = [x.copy()]
    for k in range(ticks):
        mu = np.zeros((n, 2, 2))
        for e, (i, j) in enumerate(edges):
            mm = np.array([[a_e[e], -b_e[e]], [b_e[e], 0.0]])
            d = d_e[e]
            if s.channel.kind == "scattering" and d > 0:
                eye = np.eye(2)
                # side i: s-_ij = (-p_ij - sigma r_ij)/kappa, p_ij = M (r_ij - x_i)
                s_in = wave(e, k - d, False)
                r_i = np.linalg.solve(mm + sigma * eye, mm @ x[i] - kappa * s_in)
                p_i = mm @ (r_i - x[i])
                splus[e][k] = (-p_i + sigma * r_i) / kappa
                # side j: s+_ji = (p_ji + sigma r_ji)/kappa, p_ji = M (r_ji - x_j)
                s_in = wave(e, k - d, True)
                r_j = np.linalg.solve(mm + sigma * eye, kappa * s_in + mm @ x[j])
                p_j = mm @ (r_j - x[j])
                sminus[e][k] = (p_j - sigma * r_j) / kappa
            elif s.channel.kind == "delayed" and d > 0:
                old = history[k - d] if k - d >= 0 else (x0 if steady else np.zeros_like(x0))
                p_i = mm @ (old[j] - x[i])
                p_j = mm @ (old[i] - x[j])
            else:
                gain = 0.5 if s.channel.kind == "scattering" else 1.0
                p_i = gain * mm @ (x[j] - x[i])
                p_j = gain * mm @ (x[i] - x[j])
            mu[i] += p_i
            mu[j] += p_j
        x = x + h * mu
        for i in acc:
            x[i, 0] += h * u[k]
        history.append(x.copy())
        states.append(x[:, 0].copy())
        xis.append(x[:, 1].copy())
        energy[k + 1] = channel_energy(k + 1)
    return np.array(states), np.array(xis), energy
