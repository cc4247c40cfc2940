"""A slow, obvious implementation of docs/model.md, written from the paper's equations, to check
the vectorised core against. One Python loop over edges per tick; the scattering loop is
solved from its implicit definitions (eqs. vij, s1, s2) with a linear solve, not from the
closed form the core uses.
"""

from __future__ import annotations

import math
from collections import deque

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


# -- whole runs, every column of samples.csv -------------------------------------------------
#
# The same equations again, written a second way: each half-edge's waves in flight are a
# FIFO queue (oldest first), not a ring buffer; the operator's law, the speed cap and the
# energy terms are computed here from their definitions in model.md, so that every column of
# a sample row (t, z, u_h, q, xi, S_rob, S_ch, W) is checked against something the core did
# not compute.


def sat(v: FloatArray, vmax: float) -> FloatArray:
    """Cap a vector's length at vmax, keeping its direction (model.md, sat_vmax)."""
    speed = math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2)
    return v * (vmax / speed) if speed > vmax else v


def run_rows(
    s: Scenario,
    ticks: int,
    u: FloatArray | None = None,
    retimes: dict[int, list[float]] | None = None,
) -> FloatArray:
    """The sample rows of ``ticks`` ticks of scenario ``s`` on the kinematic plant, shape
    (ticks, 8 + 4n), in the layout of samples.csv.

    ``u``: the operator input, shape (ticks, 2); by default the scenario's ``proportional``
    operator, u_h = sat_vmax(K (q_r - z)) (no reaction delay, lag or noise). ``retimes``:
    {tick k: per-edge delays (s)}, a live delay change made before tick k is applied; each
    half-edge keeps the waves already in flight to it, newest last: a shorter line drops the
    oldest, a longer one holds the oldest for the extra ticks, and an edge that had no delay
    starts from the channel's history at the current state (Channel.retime's documented
    semantics).
    """
    op = s.operator
    if u is None and (op.model != "proportional" or op.reaction_delay or op.lag or op.noise):
        raise ValueError("run_rows models only the plain proportional operator")
    n, h = s.robots.count, s.sim.dt
    kind, sigma = s.channel.kind, s.channel.sigma
    kappa = math.sqrt(2 * sigma)
    edges = [(min(a, b) - 1, max(a, b) - 1) for a, b in s.edge_list()]
    gains = list(zip(s.per_edge(s.graph.a), s.per_edge(s.graph.b), strict=True))
    acc = [i - 1 for i in s.robots.accessible]
    m = len(acc)
    q_r = np.array(s.reference.position, dtype=float)
    s_q = np.array([math.sqrt(sigma / 2) * q_r, np.zeros(2)])
    vcap = s.robots.max_speed
    x = np.zeros((n, 2, 2))  # robot, part (q, xi), axis
    x[:, 0, :] = s.initial_list()
    steady = s.channel.history == "steady"

    def ticks_of(delays: list[float]) -> list[int]:
        return [0 if kind == "direct" else round(t / h) for t in delays]

    def history(e: int, to_i: bool) -> FloatArray:
        """The message a half-edge would hear from a channel at rest at the current x."""
        i, j = edges[e]
        if not steady:
            return np.zeros((2, 2))
        if kind == "scattering":  # s-_ji = -sigma x_j / kappa to side i, s+_ij to side j
            return -sigma * x[j] / kappa if to_i else sigma * x[i] / kappa
        return x[j].copy() if to_i else x[i].copy()

    d = ticks_of(s.per_edge(s.channel.delay))
    # flight[e] = (waves to side i, waves to side j), oldest first
    flight = [
        (
            deque(history(e, True) for _ in range(d[e])),
            deque(history(e, False) for _ in range(d[e])),
        )
        for e in range(len(edges))
    ]

    def channel_storage() -> float:
        if kind != "scattering":
            return 0.0
        total = 0.0
        for to_i, to_j in flight:
            total += sum(float(((w + s_q) ** 2).sum()) for w in to_i)  # s- waves
            total += sum(float(((w - s_q) ** 2).sum()) for w in to_j)  # s+ waves
        return 0.5 * h * total / m

    rows = np.zeros((ticks, 8 + 4 * n))
    w_supply = 0.0
    for k in range(ticks):
        if retimes and k in retimes:
            new = ticks_of(retimes[k])
            for e, (to_i, to_j) in enumerate(flight):
                for line, side_i in ((to_i, True), (to_j, False)):
                    if d[e] == 0:
                        line.extend(history(e, side_i) for _ in range(new[e]))
                    while len(line) > new[e]:
                        line.popleft()  # the oldest leave first
                    while 0 < len(line) < new[e]:
                        line.appendleft(line[0].copy())  # the oldest is held longer
            d = new
        z = x[acc, 0].mean(axis=0)
        uk = sat(op.gain * (q_r - z), op.vmax) if u is None else np.asarray(u[k], dtype=float)
        qbar = x[:, 0] - q_r
        rows[k, 0] = k * h
        rows[k, 1:3] = z
        rows[k, 3:5] = uk
        rows[k, 5 : 5 + 2 * n] = x[:, 0].reshape(-1)
        rows[k, 5 + 2 * n : 5 + 4 * n] = x[:, 1].reshape(-1)
        rows[k, -3] = sum(float(qbar[i] @ qbar[i] + x[i, 1] @ x[i, 1]) / 2 for i in range(n)) / m
        rows[k, -2] = channel_storage()
        rows[k, -1] = w_supply
        w_supply += h * float((z - q_r) @ uk)

        mu = np.zeros((n, 2, 2))
        for e, (i, j) in enumerate(edges):
            a, b = gains[e]
            mm = np.array([[a, -b], [b, 0.0]])
            to_i, to_j = flight[e]
            if d[e] > 0 and kind == "scattering":
                eye = np.eye(2)
                r_i = np.linalg.solve(mm + sigma * eye, mm @ x[i] - kappa * to_i.popleft())
                p_i = mm @ (r_i - x[i])
                r_j = np.linalg.solve(mm + sigma * eye, kappa * to_j.popleft() + mm @ x[j])
                p_j = mm @ (r_j - x[j])
                to_j.append((-p_i + sigma * r_i) / kappa)  # s+_ij, heard by j in d ticks
                to_i.append((p_j - sigma * r_j) / kappa)  # s-_ji
            elif d[e] > 0:  # delayed: the neighbour's state, d ticks old
                p_i = mm @ (to_i.popleft() - x[i])
                p_j = mm @ (to_j.popleft() - x[j])
                to_i.append(x[j].copy())
                to_j.append(x[i].copy())
            else:
                gain = 0.5 if kind == "scattering" else 1.0
                p_i = gain * mm @ (x[j] - x[i])
                p_j = gain * mm @ (x[i] - x[j])
            mu[i] += p_i
            mu[j] += p_j
        vel = mu[:, 0].copy()
        for i in acc:
            vel[i] += uk
        if vcap is not None:
            vel = np.array([sat(v, vcap) for v in vel])
        x[:, 0] += h * vel
        x[:, 1] += h * mu[:, 1]
    return rows
