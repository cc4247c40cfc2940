"""``mirror`` mode: each tick's velocities drive the simulated plant and go to the robots too.

A command flows through the driver's safety filter (:meth:`Driver.limit`), then steps the
simulation, then is sent to the robots (:meth:`Driver.send`, zero while unhealthy); the
positions returned are the simulation's. A dry run of real robots beside the simulation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from server.drivers.base import Driver
from server.drivers.health import DriverEvent, Health
from server.plant import Contacts, FloatArray, Plant


@dataclass
class MirrorPlant:
    """``mirror`` mode: the simulated plant stays the plant; each tick's velocities, limited
    by the driver's safety filter, drive the simulation and go to the robots too.

    Parameters
    ----------
    sim : Plant
        The simulated plant (kinematic or pymunk); its positions are the positions.
    driver : Driver
        Where the same velocities go. Owned: ``close()`` closes it.
    """

    sim: Plant
    driver: Driver
    _closed: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.sim.count != self.driver.count:
            raise ValueError(
                f"the simulated plant has {self.sim.count} robots, the driver "
                f"{self.driver.count}: they must match"
            )

    @property
    def count(self) -> int:
        return self.sim.count

    def poses(self) -> FloatArray:
        return self.sim.poses()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        """Limit ``velocity`` (shape (n, 2), m/s), step the simulation with it and send it
        to the robots (zero while the driver is unhealthy); return the simulated body
        positions (shape (n, 2), m). Zeroes the robots before any exception propagates."""
        try:
            command = self.driver.limit(velocity, dt)
            eta = self.sim.step(command, dt)
            self.driver.send(command)
        except BaseException:
            self.driver.halt()
            raise
        return eta

    def contacts(self) -> Contacts:
        return self.sim.contacts()

    def health(self) -> Health:
        return self.driver.health()

    @property
    def tick_health(self) -> Health:
        """The driver's health as the latest ``step`` saw it (:attr:`Driver.tick_health`)."""
        return self.driver.tick_health

    def events(self) -> list[DriverEvent]:
        return self.driver.events()

    def halt(self) -> None:
        self.driver.halt()
        self.sim.halt()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.driver.close()
        finally:
            self.sim.close()
