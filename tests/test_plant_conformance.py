"""One contract for every plant, checked the same way for each (as Gymnasium's ``check_env``).

Every implementation of ``server.plant.Plant`` is listed in ``CASES``, and every test below
runs against each of them.

Adding a plant (a real-robot driver, say)
-----------------------------------------
Append a ``PlantCase`` to ``CASES``::

    PlantCase("my-robots", make_my_robots, tolerance=2e-3, marks=(pytest.mark.hardware,))

``make`` receives the initial body positions (shape (n, 2), m) and the obstacles of the test
field and returns a fresh plant with ``count == n``. A hardware plant may ignore both (its
robots are where they are, its obstacles are physical); the tests only compare a plant's poses
with its own earlier poses. ``tolerance`` (m) is how closely free motion must follow
eta + dt v: 1e-9 for simulated plants, the tracking error of real robots. ``marks`` lets a case
be skipped where its hardware is absent (``pytest.mark.skipif(...)``). The test field is the
paper's: 3.5 m x 2.5 m, six robots of radius 0.06 m at their formation offsets, speeds of at
most 0.05 m/s, so no test drives a body into anything.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import pytest

from server.physics import PymunkPlant
from server.plant import Contacts, FloatArray, KinematicPlant, Plant
from server.scenario import PAPER_OFFSETS, Box, Circle, Polygon, Segment
from tests.peers.plants import FACTORIES as DRIVER_FACTORIES

Obstacle = Box | Circle | Segment | Polygon
PlantFactory = Callable[[FloatArray, Sequence[Obstacle]], Plant]

WIDTH, HEIGHT, RADIUS = 3.5, 2.5, 0.06
DT = 0.01
INITIAL = np.add(PAPER_OFFSETS, [1.75, 1.25])
OBSTACLES: list[Obstacle] = [
    Box(kind="box", min=(0.2, 0.2), max=(0.4, 0.4)),
    Segment(kind="segment", a=(3.0, 0.2), b=(3.0, 0.6)),
]


@dataclass(frozen=True)
class PlantCase:
    """One plant under test: a name, a factory, and how exact its free motion is (m)."""

    name: str
    make: PlantFactory
    tolerance: float = 1e-9
    marks: tuple[pytest.MarkDecorator, ...] = ()


def _kinematic(initial: FloatArray, obstacles: Sequence[Obstacle]) -> Plant:
    return KinematicPlant(initial, n_obstacles=len(obstacles))


def _pymunk(initial: FloatArray, obstacles: Sequence[Obstacle]) -> Plant:
    return PymunkPlant(initial, RADIUS, WIDTH, HEIGHT, obstacles)


def _pymunk_capped(initial: FloatArray, obstacles: Sequence[Obstacle]) -> Plant:
    # A speed cap above every test speed must change nothing.
    return PymunkPlant(initial, RADIUS, WIDTH, HEIGHT, obstacles, max_speed=0.5)


CASES: list[PlantCase] = [
    PlantCase("kinematic", _kinematic),
    PlantCase("pymunk", _pymunk),
    PlantCase("pymunk-capped", _pymunk_capped),
    # Each real-robot driver against its protocol peer on 127.0.0.1 (tests/peers), paced in
    # real time; the tolerance is the peers' pose lag at the suite's speeds (m).
    *(PlantCase(f"driver-{name}", make, tolerance=3e-3) for name, make in DRIVER_FACTORIES.items()),
]


@pytest.fixture(params=[pytest.param(c, id=c.name, marks=c.marks) for c in CASES])
def case(request: pytest.FixtureRequest) -> PlantCase:
    c: PlantCase = request.param
    return c


@pytest.fixture
def plant(case: PlantCase) -> Iterator[Plant]:
    p = case.make(INITIAL.copy(), OBSTACLES)
    yield p
    p.close()


N = len(INITIAL)


def _velocities(seed: int, ticks: int) -> FloatArray:
    """Commands of at most 0.05 m/s per axis: a few cm over a test, clear of everything."""
    return np.random.default_rng(seed).uniform(-0.05, 0.05, (ticks, N, 2))


def test_satisfies_the_protocol(plant: Plant) -> None:
    assert isinstance(plant, Plant)


def test_count_is_the_number_of_robots(plant: Plant) -> None:
    assert plant.count == N


def test_poses_are_a_fresh_n_by_2_float_array(plant: Plant, case: PlantCase) -> None:
    eta = plant.poses()
    assert isinstance(eta, np.ndarray)
    assert eta.shape == (N, 2)
    assert eta.dtype == np.float64
    assert eta.flags.c_contiguous
    assert np.isfinite(eta).all()
    if case.tolerance <= 1e-6:  # a simulated plant starts where it was told
        np.testing.assert_allclose(eta, INITIAL, rtol=0, atol=case.tolerance)
    eta[:] = -99.0  # the caller's copy: the plant must not care
    assert plant.poses() is not plant.poses()
    assert not np.any(plant.poses() == -99.0)


def test_step_with_zero_velocity_keeps_poses(plant: Plant, case: PlantCase) -> None:
    before = plant.poses()
    zero = np.zeros((N, 2))
    for _ in range(20):
        eta = plant.step(zero, DT)
    np.testing.assert_allclose(eta, before, rtol=0, atol=case.tolerance)
    np.testing.assert_allclose(plant.poses(), before, rtol=0, atol=case.tolerance)


def test_free_motion_moves_by_dt_times_velocity(plant: Plant, case: PlantCase) -> None:
    expected = plant.poses()
    for k, v in enumerate(_velocities(0, 100)):
        dt = DT if k < 60 else DT / 2  # a change of tick length must not matter
        eta = plant.step(v, dt)
        expected = expected + dt * v
        assert eta.shape == (N, 2)
        assert eta.dtype == np.float64
        np.testing.assert_allclose(eta, expected, rtol=0, atol=case.tolerance, err_msg=f"tick {k}")
    np.testing.assert_array_equal(plant.poses(), eta)


def test_step_leaves_the_command_alone(plant: Plant) -> None:
    v = _velocities(1, 1)[0]
    before = v.copy()
    plant.step(v, DT)
    np.testing.assert_array_equal(v, before)


@pytest.mark.parametrize("shape", [(N, 3), (N - 1, 2), (N + 1, 2), (2 * N,), (2, N), ()])
def test_wrong_shaped_velocity_is_refused_naming_both_shapes(
    plant: Plant, shape: tuple[int, ...]
) -> None:
    before = plant.poses()
    with pytest.raises(ValueError) as err:
        plant.step(np.zeros(shape), DT)
    message = str(err.value)
    assert str((N, 2)) in message, message
    assert str(shape) in message, message
    np.testing.assert_array_equal(plant.poses(), before)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_velocity_is_refused(plant: Plant, bad: float) -> None:
    before = plant.poses()
    v = np.full((N, 2), 0.01)
    v[N // 2, 1] = bad
    with pytest.raises(ValueError, match="finite"):
        plant.step(v, DT)
    np.testing.assert_array_equal(plant.poses(), before)
    plant.step(np.zeros((N, 2)), DT)  # and the plant still works
    np.testing.assert_array_equal(plant.poses(), before)


def test_halt_then_zero_velocity_keeps_still(plant: Plant, case: PlantCase) -> None:
    for v in _velocities(2, 30):
        plant.step(v, DT)
    moving = plant.poses()
    plant.halt()
    halted = plant.poses()
    np.testing.assert_allclose(halted, moving, rtol=0, atol=case.tolerance)
    zero = np.zeros((N, 2))
    for _ in range(20):
        plant.step(zero, DT)
    np.testing.assert_allclose(plant.poses(), halted, rtol=0, atol=case.tolerance)


def test_close_twice_is_fine(case: PlantCase) -> None:
    p = case.make(INITIAL.copy(), OBSTACLES)
    p.step(_velocities(3, 1)[0], DT)
    p.close()
    p.close()


def test_contacts_have_the_right_shapes(plant: Plant) -> None:
    c = plant.contacts()
    assert isinstance(c, Contacts)
    for name, length, kind in [
        ("robot_events", N, np.integer),
        ("robot_time", N, np.floating),
        ("obstacle_events", len(OBSTACLES), np.integer),
        ("obstacle_time", len(OBSTACLES), np.floating),
    ]:
        a = getattr(c, name)
        assert isinstance(a, np.ndarray), name
        assert a.shape == (length,), name
        assert np.issubdtype(a.dtype, kind), name
    for v in _velocities(4, 10):
        plant.step(v, DT)
    c = plant.contacts()
    assert c.robot_events.sum() == 0  # nothing was touched
    assert c.wall_events == 0 and c.robot_robot_events == 0
    assert c.wall_time == 0.0 and not c.robot_time.any()
    d = c.as_dict()
    assert d["total_events"] == 0
    assert len(d["robot_events"]) == N  # type: ignore[arg-type]
