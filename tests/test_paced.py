"""Real-time pacing (server.drivers.paced): each step sleeps until the tick's deadline, a late
tick is counted and starts its deadline afresh. The clock is a fake one: no real waiting, no
timed assertion."""

from __future__ import annotations

import numpy as np
import pytest

from server.drivers import paced
from server.drivers.paced import Paced
from server.plant import KinematicPlant


class FakeTime:
    """``time.monotonic`` and ``time.sleep`` on a clock that only moves when told to."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeTime:
    fake = FakeTime()
    monkeypatch.setattr(paced, "time", fake)
    return fake


def test_step_sleeps_until_the_deadline_and_returns_the_poses_then(clock: FakeTime) -> None:
    plant = Paced(KinematicPlant(np.zeros((2, 2))))
    v = np.array([[0.1, 0.0], [0.0, -0.2]])
    for _ in range(3):
        clock.now += 0.005  # the tick's own work
        eta = plant.step(v, 0.02)
    # The first tick's deadline starts when it is sent; the next ones follow on from it.
    assert clock.sleeps == pytest.approx([0.02, 0.015, 0.015])
    np.testing.assert_allclose(eta, [[0.006, 0.0], [0.0, -0.012]], atol=1e-12)
    assert plant.late_ticks == 0


def test_a_late_tick_is_counted_and_starts_afresh(clock: FakeTime) -> None:
    plant = Paced(KinematicPlant(np.zeros((1, 2))))
    v = np.zeros((1, 2))
    plant.step(v, 0.02)
    clock.now += 0.5  # the caller stalled for many ticks
    plant.step(v, 0.02)
    assert plant.late_ticks == 1
    assert clock.sleeps[-1] == pytest.approx(0.02)  # a whole tick again, no catching up
    plant.close()
    clock.now += 0.5
    plant.step(v, 0.02)  # after close the next step starts afresh: not late
    assert plant.late_ticks == 1


def test_every_late_tick_is_counted(clock: FakeTime) -> None:
    plant = Paced(KinematicPlant(np.zeros((1, 2))))
    v = np.zeros((1, 2))
    plant.step(v, 0.02)
    for _ in range(3):
        clock.now += 0.5
        plant.step(v, 0.02)
    assert plant.late_ticks == 3


def test_a_tick_whose_work_fills_its_period_does_not_sleep(clock: FakeTime) -> None:
    class Busy(KinematicPlant):
        def step(self, velocity: np.ndarray, dt: float) -> np.ndarray:  # type: ignore[type-arg]
            clock.now += dt  # sending takes the whole tick
            return super().step(velocity, dt)

    plant = Paced(Busy(np.zeros((1, 2))))
    plant.step(np.zeros((1, 2)), 0.25)
    assert clock.sleeps == []
