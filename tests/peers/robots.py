"""Simulated robots behind a peer: holonomic bodies integrating velocity commands in real
time, with the watchdog a real base has (no command for ``watchdog`` s: stop)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: A robot with no command for this long stops by itself (s), as real bases do.
WATCHDOG = 0.3


class SimRobots:
    """n robots at body positions ``eta0`` (shape (n, 2), m) with headings (shape (n,), rad).

    Commands are held until the next one; positions are integrated exactly for piecewise
    constant velocities. ``log`` records (t, robot index, vx, vy) in the world frame for every
    command received, t from ``clock`` (``time.monotonic``).
    """

    def __init__(
        self,
        eta0: FloatArray,
        headings: FloatArray | None = None,
        watchdog: float = WATCHDOG,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.eta = np.array(eta0, dtype=np.float64).reshape(-1, 2)
        n = len(self.eta)
        self.heading = np.zeros(n) if headings is None else np.array(headings, dtype=float)
        self.vel = np.zeros((n, 2))
        self.omega = np.zeros(n)
        self.watchdog = watchdog
        self.clock = clock
        self.lock = threading.Lock()
        self.t = clock()
        self.last_cmd = np.full(n, self.t)
        self.log: list[tuple[float, int, float, float]] = []

    @property
    def count(self) -> int:
        return len(self.eta)

    def _advance(self, now: float) -> None:
        # Integrate each robot up to now; a robot whose watchdog expires stops at that time.
        for i in range(self.count):
            t0 = self.t
            expiry = self.last_cmd[i] + self.watchdog
            t1 = min(now, max(t0, expiry))
            self.eta[i] += (t1 - t0) * self.vel[i]
            self.heading[i] += (t1 - t0) * self.omega[i]
            if now >= expiry:
                self.vel[i] = 0.0
                self.omega[i] = 0.0
        self.t = now

    def set_world(self, i: int, vx: float, vy: float) -> None:
        """Robot index i (0-based) now moves at (vx, vy) m/s in the world frame."""
        with self.lock:
            now = self.clock()
            self._advance(now)
            self.vel[i] = (vx, vy)
            self.last_cmd[i] = now
            self.log.append((now, i, vx, vy))

    def set_body(self, i: int, vx: float, vy: float, wz: float = 0.0) -> None:
        """Robot index i now moves at (vx, vy) m/s in its body frame, turning at wz rad/s."""
        with self.lock:
            now = self.clock()
            self._advance(now)
            c, s = math.cos(self.heading[i]), math.sin(self.heading[i])
            self.vel[i] = (c * vx - s * vy, s * vx + c * vy)
            self.omega[i] = wz
            self.last_cmd[i] = now
            self.log.append((now, i, float(self.vel[i, 0]), float(self.vel[i, 1])))

    def stop(self) -> None:
        with self.lock:
            self._advance(self.clock())
            self.vel[:] = 0.0
            self.omega[:] = 0.0

    def state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(eta (n, 2) m, heading (n,) rad, world velocity (n, 2) m/s), copies, now."""
        with self.lock:
            self._advance(self.clock())
            return self.eta.copy(), self.heading.copy(), self.vel.copy()

    def received(self, since: float = -math.inf) -> list[tuple[float, int, float, float]]:
        with self.lock:
            return [e for e in self.log if e[0] >= since]
