"""Robots on a fake clock, for in-process tests of what paces or checks a driver
(server.drivers.paced, server.drivers.check): no thread, no socket, no real wait.

:class:`FakeTime` stands in for the ``time`` module (``monotonic`` and ``sleep``): time moves
only when something sleeps, and every :class:`ClockRobots` on it integrates its latest
command over the sleep. :class:`ClockRobots` is a real :class:`server.drivers.base.Driver`
(the same safety filter, health, dead-man and zero on the way out) whose link is a method
call: a queued command is taken at once, as the I/O thread of a real driver would.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from server.drivers.base import Driver
from server.plant import FloatArray


class FakeTime:
    """``time.monotonic`` and ``time.sleep`` on a clock that moves only when slept on."""

    def __init__(self, now: float = 1000.0) -> None:
        self.now = now
        self.robots: list[ClockRobots] = []

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.now += seconds
            for r in self.robots:
                r.advance(seconds)


class ClockRobots(Driver):
    """n holonomic robots that move by ``slip * dt * v`` for every ``dt`` the clock sleeps,
    ``v`` the latest command they received; they publish a pose after each move when
    ``publish`` (else never).

    ``received`` lists every command that left the driver (shape (n, 2), m/s), and
    ``received_at`` when (on the fake clock)."""

    kind = "clocked"

    def __init__(
        self,
        initial: FloatArray,
        clock: FakeTime,
        *,
        slip: float = 1.0,
        publish: bool = True,
        **kw: Any,
    ) -> None:
        initial = np.array(initial, dtype=np.float64)
        super().__init__(len(initial), initial=initial, clock=clock.monotonic, **kw)
        self.eta = initial.copy()
        self.velocity = np.zeros_like(self.eta)
        self.slip = slip
        self.publish = publish
        self.received: list[FloatArray] = []
        self.received_at: list[float] = []
        self._now = clock.monotonic
        self.released = 0
        clock.robots.append(self)
        self._link_up("in memory")
        self._publish()

    def _publish(self) -> None:
        if self.publish:
            for i, (x, y) in enumerate(self.eta):
                self._store_pose(i, float(x), float(y), 0.0)

    def advance(self, dt: float) -> None:
        self.eta += self.slip * dt * self.velocity
        self._publish()

    def _wake(self) -> None:
        seq, cmd = self._take_command()
        self.velocity = cmd
        self.received.append(cmd.copy())
        self.received_at.append(self._now())
        self._mark_sent(seq)

    def _release(self) -> None:
        self.released += 1
