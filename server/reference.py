"""The reference q_r(t) of a scenario: constant, steps, a multisine or a path (issue 12).

In: a validated :class:`~server.scenario.Scenario` (its ``[reference]`` table, ``sim.dt``,
``sim.seed``, the field and ``robots.radius``). Out: :class:`Motion`, q_r sampled at tick
times, q_r[k] = q_r(k h), one tick (:meth:`Motion.at`) or a block of ticks
(:meth:`Motion.block`). The equations are in docs/model.md, "A moving reference".

The random draws (the steps' lengths and directions, the multisine's phases) come from the
reference's own numpy stream, ``default_rng([sim.seed, STREAM])``, so that adding a moving
reference does not shift the links' or the operator's draws, nor they its. Everything is
drawn when the motion is made; a tick only looks up or sums what was drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from server.scenario import Reference, Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["STEP_SLACK", "STREAM", "TRIES", "FloatArray", "Motion", "rest_of"]

#: The reference's numpy stream key, beside sim.seed (``default_rng([seed, STREAM])``).
STREAM = 0x5EF
#: How many directions a steps jump draws before it points at the field's centre.
TRIES = 64
#: A step at t applies from the first tick k with k h >= t - STEP_SLACK (s), so that a step
#: time that is a whole number of ticks is not pushed one tick late by rounding.
STEP_SLACK = 1e-9
#: Ticks past any trial (sim's MAX_TICKS is far below): where a step time beyond reach lands.
_NEVER = 2**62


@dataclass(frozen=True)
class Motion:
    """q_r(t) of one scenario, sampled at tick times.

    Attributes
    ----------
    moving : bool
        False for ``motion = "none"`` (q_r is ``reference.position`` at every tick).
    rest : float
        Time (s) after which q_r is constant: 0 for none, ``moves * interval`` for steps,
        ``times[-1]`` for path, ``math.inf`` for multisine.
    kind : the motion's name (``reference.motion``).
    dt : the tick period h (s).
    """

    moving: bool
    rest: float
    kind: str
    dt: float
    # steps: the tick of each jump, shape (moves,), increasing, and the position held from
    # each, shape (moves + 1, 2) (m): row 0 before the first jump. path: the knots' times
    # (s), shape (K + 1,), and positions, shape (K + 1, 2). multisine: the centre, shape
    # (2,), the amplitudes per axis, shape (2,), angular frequencies (rad/s), shape (F,),
    # and phases, shape (2, F).
    _ticks: IntArray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    _points: FloatArray = field(default_factory=lambda: np.zeros((1, 2)), repr=False)
    _times: FloatArray = field(default_factory=lambda: np.zeros(1), repr=False)
    _omega: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)
    _phase: FloatArray = field(default_factory=lambda: np.zeros((2, 0)), repr=False)
    _amp: FloatArray = field(default_factory=lambda: np.zeros(2), repr=False)

    @classmethod
    def of(cls, scenario: Scenario) -> Motion:
        """The motion of a validated scenario's ``[reference]``."""
        r, dt = scenario.reference, scenario.sim.dt
        start = np.array([r.position], dtype=np.float64)
        if r.motion == "none":
            return cls(False, rest_of(r), "none", dt, _points=start)
        rng = np.random.default_rng([scenario.sim.seed, STREAM])
        if r.motion == "steps":
            return cls._steps(scenario, rng, start[0])
        if r.motion == "multisine":
            f = np.array(r.frequencies, dtype=np.float64)
            amp = r.amplitude if isinstance(r.amplitude, tuple) else (r.amplitude, r.amplitude)
            phase = rng.uniform(0.0, 2.0 * math.pi, size=(2, len(f)))
            return cls(
                True,
                rest_of(r),
                "multisine",
                dt,
                _points=start,
                _omega=2.0 * math.pi * f,
                _phase=phase,
                _amp=np.array(amp, dtype=np.float64),
            )
        times = np.concatenate([[0.0], np.array(r.times, dtype=np.float64)])
        points = np.concatenate([start, np.array(r.points, dtype=np.float64).reshape(-1, 2)])
        return cls(True, rest_of(r), "path", dt, _points=points, _times=times)

    @classmethod
    def _steps(cls, scenario: Scenario, rng: np.random.Generator, start: FloatArray) -> Motion:
        """Draw every jump: a length ~ U(jump), then directions ~ U(0, 2 pi) until the target
        lies in the field shrunk by robots.radius (at most TRIES); else toward the centre,
        by the length or the distance to the centre, whichever is shorter."""
        r, dt = scenario.reference, scenario.sim.dt
        pad = scenario.robots.radius
        lo_x, hi_x = pad, scenario.field.width - pad
        lo_y, hi_y = pad, scenario.field.height - pad
        centre = (0.5 * scenario.field.width, 0.5 * scenario.field.height)
        points = np.empty((r.moves + 1, 2))
        points[0] = start
        x, y = float(start[0]), float(start[1])
        uniform = rng.uniform
        for i in range(1, r.moves + 1):
            length = float(uniform(r.jump[0], r.jump[1]))
            for _ in range(TRIES):
                angle = float(uniform(0.0, 2.0 * math.pi))
                nx, ny = x + length * math.cos(angle), y + length * math.sin(angle)
                if lo_x <= nx <= hi_x and lo_y <= ny <= hi_y:
                    break
            else:
                dx, dy = centre[0] - x, centre[1] - y
                dist = math.hypot(dx, dy)
                step = min(length, dist) / dist if dist > 0 else 0.0
                nx, ny = x + step * dx, y + step * dy
            points[i] = x, y = nx, ny
        when = r.interval * np.arange(1, r.moves + 1, dtype=np.float64) - STEP_SLACK
        return cls(
            True,
            rest_of(r),
            "steps",
            dt,
            _ticks=_first_ticks(when, dt),
            _points=points,
        )

    def at(self, k: int) -> tuple[float, float]:
        """q_r at tick k (m)."""
        if self.kind == "none":
            return float(self._points[0, 0]), float(self._points[0, 1])
        row = self.block(k, 1)[0]
        return float(row[0]), float(row[1])

    def block(self, k0: int, count: int) -> FloatArray:
        """q_r at ticks k0 .. k0 + count - 1, shape (count, 2) (m), a new array."""
        if self.kind == "none" or count <= 0:
            return np.repeat(self._points[:1], max(count, 0), axis=0)
        k = np.arange(k0, k0 + count, dtype=np.int64)
        if self.kind == "steps":
            return self._points[np.searchsorted(self._ticks, k, side="right")]
        t = k * self.dt  # as the sample's t column: k h, one product
        if self.kind == "path":
            p = self._points
            return np.stack(
                [np.interp(t, self._times, p[:, 0]), np.interp(t, self._times, p[:, 1])], axis=1
            )
        angle = t[:, None, None] * self._omega[None, None, :] + self._phase[None]  # (c, 2, F)
        out: FloatArray = self._points[0] + self._amp * np.sin(angle).sum(axis=2)
        return out


def rest_of(r: Reference) -> float:
    """When q_r comes to its final rest (s): 0 for none, ``moves * interval`` for steps,
    ``times[-1]`` for path, ``math.inf`` for multisine (it never rests)."""
    if r.motion == "steps":
        return r.moves * r.interval
    if r.motion == "path":
        return float(r.times[-1]) if r.times else 0.0
    return math.inf if r.motion == "multisine" else 0.0


def _first_ticks(when: FloatArray, dt: float) -> IntArray:
    """For each time t (s), the first tick k with k dt >= t, computing k dt as the sample's
    t column does (so the comparison holds for the rows' own times)."""
    guess = np.ceil(np.minimum(when / dt, float(_NEVER)))
    k = np.maximum(guess, 0.0).astype(np.int64)
    # The division may round either way; one tick's correction either side suffices.
    k = np.where((k > 0) & ((k - 1) * dt >= when), k - 1, k)
    k = np.where(k * dt < when, k + 1, k)
    return k
