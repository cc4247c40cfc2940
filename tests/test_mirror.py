"""``mirror`` mode (server.drivers.mirror): the simulation is the plant, the robots get the
same limited velocities; closing it closes both, once. The driver here is a recording fake
with the members MirrorPlant uses; tests/test_drivers.py runs it with a real driver base."""

from __future__ import annotations

from typing import cast

import numpy as np
import pytest

from server.drivers.base import Driver
from server.drivers.health import Health
from server.drivers.mirror import MirrorPlant
from server.plant import FloatArray, KinematicPlant


class FakeDriver:
    """Records what MirrorPlant asks of a driver; ``limit`` halves every command."""

    def __init__(self, count: int) -> None:
        self.count = count
        self.sent: list[FloatArray] = []
        self.calls: list[str] = []

    def limit(self, velocity: FloatArray, dt: float) -> FloatArray:
        return np.asarray(velocity, dtype=np.float64) / 2

    def send(self, velocity: FloatArray) -> FloatArray:
        self.sent.append(velocity.copy())
        return velocity

    def halt(self) -> None:
        self.calls.append("halt")

    def close(self) -> None:
        self.calls.append("close")

    def health(self) -> Health:
        return Health(ok=False, reason="pose from robot 1 is 1 s old (limit 0.2 s)")


class CountingSim(KinematicPlant):
    def __init__(self, initial: FloatArray) -> None:
        super().__init__(initial)
        self.closes = 0
        self.halts = 0

    def close(self) -> None:
        self.closes += 1

    def halt(self) -> None:
        self.halts += 1


def _mirror(n: int = 2) -> tuple[MirrorPlant, FakeDriver, CountingSim]:
    fake = FakeDriver(n)
    sim = CountingSim(np.zeros((n, 2)))
    return MirrorPlant(sim, cast(Driver, fake)), fake, sim


def test_the_limited_command_drives_the_simulation_and_goes_to_the_robots() -> None:
    mirror, fake, _ = _mirror()
    eta = mirror.step(np.array([[0.2, 0.0], [0.0, -0.4]]), 0.5)
    np.testing.assert_array_equal(fake.sent[-1], [[0.1, 0.0], [0.0, -0.2]])
    np.testing.assert_array_equal(eta, [[0.05, 0.0], [0.0, -0.1]])  # the simulation's
    np.testing.assert_array_equal(mirror.poses(), eta)
    assert mirror.health().reason.startswith("pose from robot 1")


def test_an_error_in_the_simulation_zeroes_the_robots_before_it_propagates() -> None:
    mirror, fake, _ = _mirror()
    with pytest.raises(ValueError, match="shape"):
        mirror.step(np.zeros((3, 2)), 0.1)
    assert fake.calls == ["halt"] and fake.sent == []


def test_halt_stops_both_the_robots_and_the_simulation() -> None:
    mirror, fake, sim = _mirror()
    mirror.halt()
    assert fake.calls == ["halt"] and sim.halts == 1


def test_close_closes_the_driver_and_the_simulation_once() -> None:
    mirror, fake, sim = _mirror()
    mirror.close()
    mirror.close()
    assert fake.calls == ["close"] and sim.closes == 1


def test_counts_must_match() -> None:
    with pytest.raises(ValueError, match="the simulated plant has 3 robots, the driver 2"):
        MirrorPlant(CountingSim(np.zeros((3, 2))), cast(Driver, FakeDriver(2)))
