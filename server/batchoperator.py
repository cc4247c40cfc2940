"""The operator models of K variants at once: what ``BatchSimulation`` is driven by.

``BatchOperator.of(scenarios)`` reads each scenario's ``[operator]`` table as
``server.operator.make_operator`` does; ``command(t, z, q_r)`` takes the K variants' z and
q_r(t) as (K, 2) arrays (m) and returns their u_h, (K, 2) (m/s), equal per variant to the
single model's command to 1e-12 over a whole run.

``proportional`` and ``precision`` run as arrays over their variants, each with its own
gain, vmax, reaction delay (a ring of perceived errors read at each variant's own delay),
lag, filter coefficients (``server.transfer``'s discrete form, padded with zeros to the
longest) and noise or remnant. The noise comes from each variant's own
``np.random.default_rng(sim.seed)``, drawn ``DRAW_BLOCK`` ticks at a time: numpy's normal
draws are the same numbers in a block as one tick at a time (tests check it), so a variant
sees exactly its single model's noise. ``waypoints``, ``replay`` and ``none`` are the single
models, one per variant: they branch per variant and are rare in sweeps.

The arithmetic is the single models' own, in their order, so results agree to the last bit
but for the speed: the cap (``server.speed.cap``'s rule, speed > vmax scales to vmax, its
direction kept) takes the speed from ``np.hypot``, which may differ from ``math.hypot`` in
the last bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server import batchkernel
from server.operator import OperatorModel, make_operator
from server.scenario import Scenario
from server.transfer import transfer

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: Ticks of noise drawn at once per variant (a block costs one numpy call per variant).
DRAW_BLOCK = 512

#: The models computed as arrays; the others run as one single model per variant.
BATCHED = ("proportional", "precision")


def cap(v: FloatArray, vmax: FloatArray) -> FloatArray:
    """The velocities v (K, 2) (m/s) with each row's speed capped at its vmax (K,) (m/s),
    directions kept: ``server.speed.cap`` per row (a copy)."""
    speed = np.hypot(v[:, 0], v[:, 1])
    over = speed > vmax
    f = np.divide(vmax, speed, out=np.ones_like(speed), where=over)
    out: FloatArray = v * f[:, None]
    return out


class Delay:
    """The perceived error of K variants, each ``delays[i]`` ticks old (the first one before
    that), as ``Proportional.perceived`` keeps it.

    Parameters
    ----------
    delays : array with shape (K,)
        Each variant's reaction delay in ticks (>= 0).
    """

    def __init__(self, delays: Sequence[int]) -> None:
        d = np.asarray(delays, dtype=np.intp)
        self.delays = d
        self.length = int(d.max()) + 1 if len(d) else 1
        self._ring: FloatArray = np.zeros((self.length, len(d), 2))
        self._j = 0  # samples pushed so far
        self._cols = np.arange(len(d))
        # Once every delay is full, the slot variant i reads at phase p is (p - d_i) mod L.
        phases = np.arange(self.length)[:, None]
        self._table: IntArray = (phases - d[None, :]) % self.length
        self._equal = bool(len(d) == 0 or (d == d[0]).all())

    def push(self, e: FloatArray) -> FloatArray:
        """Take this tick's error e (K, 2) (m); return the error each variant perceives."""
        if self.length == 1:
            return e
        j, L = self._j, self.length
        self._ring[j % L] = e
        self._j = j + 1
        if self._equal:
            same: FloatArray = self._ring[(j - min(j, int(self.delays[0]))) % L]
            return same
        # Before the longest delay has filled, the first sample stands in for older ones.
        rows = self._table[j % L] if j >= L - 1 else (j - np.minimum(j, self.delays)) % L
        out: FloatArray = self._ring[rows, self._cols]
        return out


class Draws:
    """Normal draws per variant from its own generator, ``DRAW_BLOCK`` ticks at a time:
    ``next()`` gives (K, 2), variant i's row what ``rngs[i].normal(0.0, scales[i], 2)``
    would give at this tick."""

    def __init__(self, rngs: Sequence[np.random.Generator], scales: Sequence[float]) -> None:
        self._pairs = [(rng, float(s)) for rng, s in zip(rngs, scales, strict=True)]
        self._block = np.zeros((DRAW_BLOCK, len(self._pairs), 2))
        self._j = DRAW_BLOCK

    def next(self) -> FloatArray:
        if self._j == DRAW_BLOCK:
            for i, (rng, s) in enumerate(self._pairs):
                self._block[:, i, :] = rng.normal(0.0, s, (DRAW_BLOCK, 2))
            self._j = 0
        out: FloatArray = self._block[self._j]
        self._j += 1
        return out


def _subset(mask: Sequence[bool]) -> IntArray | slice | None:
    """Index of the True entries: None for none, a whole slice for all, else an array."""
    m = np.asarray(mask)
    if not m.any():
        return None
    if m.all():
        return slice(None)
    return np.flatnonzero(m)


class Proportionals:
    """``server.operator.Proportional`` of K variants: u = lag(cap(K e(t - tau) + noise)).
    With ``loops`` (the compiled kernel's) and no noise, the gain, the cap and the lag are
    one compiled pass (``batchkernel.proportional``) instead of about ten numpy calls."""

    def __init__(
        self, scenarios: Sequence[Scenario], loops: dict[str, Callable[..., Any]] | None = None
    ) -> None:
        ops = [s.operator for s in scenarios]
        pairs = [(s.operator, s) for s in scenarios]
        self.gain = np.array([[o.gain] for o in ops])
        self.vmax = np.array([o.vmax for o in ops])
        self.delay = Delay([round(o.reaction_delay / s.sim.dt) for o, s in pairs])
        alpha = [1.0 if o.lag <= 0 else 1.0 - math.exp(-s.sim.dt / o.lag) for o, s in pairs]
        self.alpha = np.array(alpha)[:, None]
        self.u = np.zeros((len(ops), 2))
        self.noisy = _subset([o.noise > 0 for o in ops])
        keep = [i for i, o in enumerate(ops) if o.noise > 0]
        self.draws = Draws(
            [np.random.default_rng(scenarios[i].sim.seed) for i in keep],
            [ops[i].noise for i in keep],
        )
        self._loop = loops["proportional"] if loops is not None and not keep else None

    def command(self, e: FloatArray) -> FloatArray:
        if self._loop is not None:
            self._loop(self.delay.push(e), self.gain, self.vmax, self.alpha, self.u)
            return self.u
        v = self.gain * self.delay.push(e)
        if self.noisy is not None:
            v[self.noisy] += self.draws.next()
        v = cap(v, self.vmax)
        self.u += self.alpha * (v - self.u)
        return self.u


class Precisions:
    """``server.operator.Precision`` of K variants: u = cap(K G(e(t - tau)) + r), G the unit
    discrete filter of ``server.transfer``, coefficients padded with zeros to the longest."""

    def __init__(self, scenarios: Sequence[Scenario]) -> None:
        ops = [s.operator for s in scenarios]
        pairs = [(s.operator, s) for s in scenarios]
        K = len(ops)
        units = [
            transfer("precision", s.sim.dt, 1.0, o.reaction_delay, o.lag, o.lead, o.neuromuscular)
            for o, s in pairs
        ]
        self.gain = np.array([[o.gain] for o in ops])
        self.vmax = np.array([o.vmax for o in ops])
        self.delay = Delay([round(o.reaction_delay / s.sim.dt) for o, s in pairs])
        nb = max(len(u.b) for u in units)
        na = max(len(u.a) for u in units) - 1
        self.b = np.zeros((nb, K, 1))
        self.a = np.zeros((na, K, 1))
        for i, u in enumerate(units):
            self.b[: len(u.b), i, 0] = u.b
            self.a[: len(u.a) - 1, i, 0] = u.a[1:]
        # Rings of the last errors (newest at _eh) and outputs (newest at _yh).
        self._e = np.zeros((nb, K, 2))
        self._y = np.zeros((max(na, 1), K, 2))
        self._eh = self._yh = 0
        self._started = False
        # Each generator draws the stationary start r[0] first, as the single model does.
        rngs = [np.random.default_rng(s.sim.seed) for s in scenarios]
        self.r = np.zeros((K, 2))
        keep = [i for i, o in enumerate(ops) if o.remnant > 0]
        for i in keep:
            self.r[i] = rngs[i].normal(0.0, ops[i].remnant, 2)
        beta = [
            math.exp(-s.sim.dt / o.neuromuscular) if o.neuromuscular > 0 else 0.0 for o, s in pairs
        ]
        self.beta = np.array(beta)[:, None]
        self.noisy = _subset([o.remnant > 0 for o in ops])
        self.draws = Draws(
            [rngs[i] for i in keep],
            [ops[i].remnant * math.sqrt(1.0 - beta[i] ** 2) for i in keep],
        )

    def command(self, e: FloatArray) -> FloatArray:
        seen = self.delay.push(e)
        nb, na = len(self.b), len(self.a)
        if not self._started:  # before its first sample the operator has seen e[0]
            self._e[:] = seen
            self._started = True
        else:
            self._eh = (self._eh + 1) % nb
            self._e[self._eh] = seen
        y = self.b[0] * self._e[self._eh]
        for i in range(1, nb):
            y += self.b[i] * self._e[(self._eh - i) % nb]
        for i in range(na):
            y -= self.a[i] * self._y[(self._yh - i) % na]
        if na:
            self._yh = (self._yh + 1) % na
            self._y[self._yh] = y
        v = self.gain * y
        n = self.noisy
        if n is not None:
            self.r[n] = self.beta[n] * self.r[n] + self.draws.next()
            v[n] += self.r[n]
        return cap(v, self.vmax)


class BatchOperator:
    """The operator models of K variants, stepped together (see the module's docstring).

    ``K`` variants; ``models[i]`` the model name of variant i."""

    def __init__(self, scenarios: Sequence[Scenario], kernel: str = "numpy") -> None:
        if not scenarios:
            raise ValueError("BatchOperator: expected at least one scenario, got none")
        loops = batchkernel.loops() if batchkernel.check(kernel) == "numba" else None
        dts = {s.sim.dt for s in scenarios}
        if len(dts) > 1:
            raise ValueError(
                "BatchOperator: every variant needs the same sim.dt (t is one number for "
                f"all), got sim.dt = {sorted(dts)}"
            )
        self.K = len(scenarios)
        self.models = tuple(s.operator.model for s in scenarios)
        self._groups: list[tuple[IntArray | slice, Proportionals | Precisions]] = []
        for name in BATCHED:
            idx = _subset([m == name for m in self.models])
            if idx is not None:
                chosen = range(self.K) if isinstance(idx, slice) else idx.tolist()
                some = [scenarios[i] for i in chosen]
                group = Proportionals(some, loops) if name == "proportional" else Precisions(some)
                self._groups.append((idx, group))
        self._singles: list[tuple[int, OperatorModel]] = [
            (i, make_operator(s))
            for i, s in enumerate(scenarios)
            if s.operator.model not in BATCHED
        ]

    @classmethod
    def of(cls, scenarios: Sequence[Scenario], kernel: str = "numpy") -> BatchOperator:
        """The models each scenario's ``[operator]`` describes, as ``make_operator``;
        ``kernel="numba"``: the proportional ones by a compiled loop (server/batchkernel.py;
        equal to numpy's to 1e-12: its speed is ``math.hypot``'s)."""
        return cls(scenarios, kernel)

    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> FloatArray:
        """u_h (K, 2) (m/s) for the tick at time t (s), given each variant's z and q_r(t)
        (K, 2) (m). Read at once: the arguments may change after the call."""
        K = self.K
        if z.shape != (K, 2) or q_r.shape != (K, 2):
            raise ValueError(
                f"BatchOperator.command: z and q_r must have shape ({K}, 2), got z "
                f"{z.shape} and q_r {q_r.shape}"
            )
        e = q_r - z
        if len(self._groups) == 1 and not self._singles:
            return self._groups[0][1].command(e).copy()
        out = np.empty((K, 2))
        for idx, group in self._groups:
            out[idx] = group.command(e[idx])
        for i, model in self._singles:
            out[i] = model.command(t, z[i], q_r[i])
        return out


__all__ = ["BATCHED", "DRAW_BLOCK", "BatchOperator", "Delay", "Draws", "cap"]
