"""Real-time pacing: a plant's ``step(v, dt)`` that takes ``dt`` seconds of wall time.

Each tick's command flows to the wrapped plant (a driver, a :class:`MirrorPlant` or a
simulated plant), then :class:`Paced` sleeps until the tick's deadline and returns the poses
measured then. For headless runs and tests on real robots; the live server's runner paces
its own ticks.
"""

from __future__ import annotations

import time

from server.plant import Contacts, FloatArray, Plant


class Paced:
    """A plant stepped no faster than real time: ``step(v, dt)`` sends ``v`` (to a driver,
    or a simulated plant), waits until ``dt`` seconds of wall time have passed since the
    previous tick's deadline (sleeping on ``time.monotonic`` deadlines, no busy wait; a late
    tick starts its deadline afresh), and returns the poses measured then.

    For a headless run or a test on real robots, which has no real-time runner: with it
    ``step`` moves the bodies for ``dt`` seconds, as the ``Plant`` contract says. The live
    server's runner paces its own ticks and must not use it.

    Parameters
    ----------
    plant : Plant
        Usually a :class:`Driver` or :class:`MirrorPlant`. Owned: ``close()`` closes it.
    """

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self._deadline: float | None = None
        self.late_ticks = 0

    @property
    def count(self) -> int:
        return self.plant.count

    def poses(self) -> FloatArray:
        return self.plant.poses()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        """Send ``velocity`` (shape (n, 2), m/s), let ``dt`` s pass, return the poses
        (shape (n, 2), m)."""
        now = time.monotonic()
        if self._deadline is None or now > self._deadline + dt:
            if self._deadline is not None:
                self.late_ticks += 1
            self._deadline = now
        self.plant.step(velocity, dt)
        self._deadline += dt
        left = self._deadline - time.monotonic()
        if left > 0:
            time.sleep(left)
        return self.plant.poses()

    def contacts(self) -> Contacts:
        return self.plant.contacts()

    def halt(self) -> None:
        self.plant.halt()

    def close(self) -> None:
        self._deadline = None
        self.plant.close()
