"""The safety filter: every velocity command passes through it before it leaves the process.

A command (shape (n, 2), m/s, world frame) is first checked (:func:`check_command`: numpy,
the right shape, finite), then :class:`SafetyFilter` caps each robot's speed (m/s) and the
change of its velocity between ticks (m/s^2). :class:`server.drivers.base.Driver` applies
both on the tick's side; what else keeps the robots safe is listed in that module.
"""

from __future__ import annotations

import math

import numpy as np

from server.plant import FloatArray

#: Speed limit applied before a command leaves the process (m/s).
DEFAULT_MAX_SPEED = 0.3
#: Acceleration limit: |v[k] - v[k-1]| <= max_accel * dt (m/s^2).
DEFAULT_MAX_ACCEL = 1.0


class SafetyFilter:
    """Per-robot speed and acceleration limits on world-frame velocity commands.

    The target is first capped to ``max_speed`` (direction kept), then the step from the
    previous output is capped to ``max_accel * dt``; the result stays within the speed disc
    because the disc is convex.

    Parameters
    ----------
    count : int
        Number of robots n.
    max_speed : float
        m/s, > 0.
    max_accel : float
        m/s^2, > 0.
    """

    def __init__(self, count: int, max_speed: float, max_accel: float) -> None:
        if not (max_speed > 0 and math.isfinite(max_speed)):
            raise ValueError(f"max_speed must be a finite number > 0 (m/s), got {max_speed!r}")
        if not (max_accel > 0 and math.isfinite(max_accel)):
            raise ValueError(f"max_accel must be a finite number > 0 (m/s^2), got {max_accel!r}")
        self.count = count
        self.max_speed = float(max_speed)
        self.max_accel = float(max_accel)
        self._last = np.zeros((count, 2))

    @property
    def last(self) -> FloatArray:
        """The previous output, shape (n, 2), m/s (a copy)."""
        return self._last.copy()

    def apply(self, velocity: FloatArray, dt: float) -> FloatArray:
        """The limited command for a tick of ``dt`` seconds.

        Parameters
        ----------
        velocity : array with shape (n, 2)
            Wanted world-frame velocities (m/s), finite.
        dt : float
            Tick period (s), > 0.

        Returns
        -------
        array with shape (n, 2)
            A new array (m/s); also the filter's new state.
        """
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a finite number > 0 (s), got {dt!r}")
        out = _cap_norm(np.array(velocity, dtype=np.float64), self.max_speed)
        step = _cap_norm(out - self._last, self.max_accel * dt)
        out = self._last + step
        self._last = out.copy()
        return out

    def reset(self) -> None:
        """Forget the previous output: the robots were stopped."""
        self._last[:] = 0.0


def _cap_norm(v: FloatArray, limit: float) -> FloatArray:
    """Scale each row of ``v`` (shape (n, 2)) down to length ``limit`` where longer."""
    norm = np.sqrt((v * v).sum(axis=1))
    over = norm > limit
    if over.any():
        v[over] *= (limit / norm[over])[:, None]
    return v


def check_command(velocity: object, count: int) -> FloatArray:
    """``velocity`` as a float64 array of shape (count, 2), m/s, or a ValueError/TypeError
    saying what arrived."""
    if not isinstance(velocity, np.ndarray):
        raise TypeError(
            f"velocity must be a numpy array with shape ({count}, 2) (m/s), "
            f"got {type(velocity).__name__}"
        )
    if velocity.shape != (count, 2):
        raise ValueError(
            f"velocity must have shape ({count}, 2) (one (vx, vy) row per robot, m/s), "
            f"got {velocity.shape}"
        )
    v = np.asarray(velocity, dtype=np.float64)
    if not np.isfinite(v).all():
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0]) + 1
        raise ValueError(f"velocity must be finite (m/s): robot {bad} got {v[bad - 1].tolist()}")
    return v
