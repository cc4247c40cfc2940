"""One contract for every plant: ``server.plant.check_plant`` on each (as Gymnasium's
``check_env``), and deliberately broken plants that it must catch, naming the rule.

Every implementation of ``server.plant.Plant`` is listed in ``CASES`` and checked the same way.

Adding a plant (a real-robot driver, say)
-----------------------------------------
Append a ``PlantCase`` to ``CASES``::

    PlantCase("my-robots", make_my_robots, tolerance=2e-3, marks=(pytest.mark.hardware,))

``make`` receives the initial body positions (shape (n, 2), m) and the obstacles of the test
field and returns a fresh plant with ``count == n``. A hardware plant may ignore both (its
robots are where they are, its obstacles are physical). ``tolerance`` (m) is how closely free
motion must follow eta + dt v: 1e-9 for simulated plants, the tracking error of real robots.
``marks`` lets a case be skipped where its hardware is absent. The test field is the paper's:
3.5 m x 2.5 m, six robots of radius 0.06 m at their formation offsets, speeds of at most
0.05 m/s, so the check drives no body into anything. A lab checks its own robots without
editing this file: ``hrn check-driver SCENARIO`` (docs/robots.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from server.conformance import RULES, Outcome, PlantCheckError, PlantCheckWarning
from server.physics import PymunkPlant
from server.plant import Contacts, FloatArray, KinematicPlant, Plant, check_plant
from server.scenario import PAPER_OFFSETS, Box, Circle, Polygon, Segment
from tests.peers.plants import FACTORIES as DRIVER_FACTORIES

Obstacle = Box | Circle | Segment | Polygon
PlantFactory = Callable[[FloatArray, Sequence[Obstacle]], Plant]

WIDTH, HEIGHT, RADIUS = 3.5, 2.5, 0.06
DT = 0.01
INITIAL = np.add(PAPER_OFFSETS, [1.75, 1.25])
N = len(INITIAL)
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
    # real time; the tolerance is the peers' pose lag at the suite's speeds (m): 0.6 s of
    # lag at 0.05 m/s, since a busy machine delays a pose by several ticks (seen: 5.8 mm on
    # a quiet machine, 10.9 mm in a loaded CI run, 21.4 mm at load 6). The check's random
    # free motion moves a body only a few mm, so here it bounds the lag; that the peers'
    # robots really move is tests/test_drivers.py's closed trial reaching the reference.
    *(PlantCase(f"driver-{name}", make, tolerance=3e-2) for name, make in DRIVER_FACTORIES.items()),
]


@pytest.mark.parametrize("case", [pytest.param(c, id=c.name, marks=c.marks) for c in CASES])
def test_every_plant_keeps_the_contract(case: PlantCase) -> None:
    plant = case.make(INITIAL.copy(), OBSTACLES)
    seen: list[Outcome] = []
    try:
        outcomes = check_plant(
            plant,
            dt=DT,
            tolerance=case.tolerance,
            count=N,
            initial=INITIAL,
            n_obstacles=len(OBSTACLES),
            on_outcome=seen.append,
        )
    finally:
        plant.close()
    assert [o.rule for o in outcomes] == list(RULES)
    assert all(o.status == "pass" for o in outcomes), outcomes
    assert seen == outcomes
    print(*(f"{o.rule}: {o.detail}" for o in outcomes), sep="\n")


# -- broken plants: the check must catch each, naming the rule ---------------------------------


class Broken(KinematicPlant):
    """A kinematic plant with one fault, switched on by name."""

    def __init__(self, fault: str) -> None:
        super().__init__(INITIAL.copy(), n_obstacles=len(OBSTACLES))
        self.fault = fault
        self.halts = 0
        self._coast = np.zeros((N, 2))
        self._closed = False

    @property
    def count(self) -> int:
        return N + 1 if self.fault == "count" else N

    def poses(self) -> FloatArray:
        if self.fault == "poses-shape":
            return np.zeros((N, 3))
        if self.fault == "poses-shared":
            return self._eta  # not a fresh array
        return super().poses()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        if self.fault == "accepts-any-shape":
            velocity = np.broadcast_to(velocity, (N, 2)) if velocity.size in (1, 2) else velocity
            if velocity.shape != (N, 2):
                return self._eta  # silently ignores it
        if self.fault == "accepts-nan" and velocity.shape == (N, 2):
            velocity = np.nan_to_num(velocity, nan=0.0, posinf=0.0, neginf=0.0)
        if self.fault == "alters-command" and np.isfinite(velocity).all():
            np.clip(velocity, -0.01, 0.01, out=velocity)
        if self.fault == "slow" and velocity.shape == (N, 2):
            velocity = 0.9 * velocity  # a robot that slips: 90 % of the commanded motion
        if self.fault == "ignores-halt":
            # A robot that holds its last command through zero commands and halt.
            check = np.asarray(velocity)
            if check.shape == (N, 2) and np.isfinite(check).all() and check.any():
                self._coast = check.copy()
            elif check.shape == (N, 2) and np.isfinite(check).all():
                velocity = self._coast
        return super().step(velocity, dt)

    def contacts(self) -> Contacts:
        if self.fault == "contacts-shape":
            return Contacts.zeros(N - 1, len(OBSTACLES))
        if self.fault == "touches":
            c = Contacts.zeros(N, len(OBSTACLES))
            c.wall_events = 1
            return c
        return super().contacts()

    def halt(self) -> None:
        self.halts += 1

    def close(self) -> None:
        if self.fault == "close-twice" and self._closed:
            raise RuntimeError("already closed")
        self._closed = True


class NoHalt:
    """Every member of Plant but halt."""

    count = N

    def poses(self) -> FloatArray:
        return INITIAL.copy()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        return INITIAL.copy()

    def contacts(self) -> Contacts:
        return Contacts.zeros(N, 0)

    def close(self) -> None:
        pass


@pytest.mark.parametrize(
    ("fault", "rule", "says"),
    [
        ("count", "count", f"count is {N + 1}, expected {N}"),
        ("poses-shape", "poses", f"shape ({N}, 3), expected ({N}, 2)"),
        ("poses-shared", "poses", "returned the plant's own array"),
        ("contacts-shape", "contacts", f"robot_events has shape ({N - 1},), expected ({N},)"),
        ("accepts-any-shape", "wrong-shape", "was accepted, expected a ValueError"),
        ("accepts-nan", "non-finite", "holding nan was accepted"),
        ("alters-command", "command-untouched", "step changed the velocity it was given"),
        ("slow", "free-motion", "m from eta + dt v"),
        ("ignores-halt", "halt", "zero steps after halt(): robot"),
        ("touches", "no-contact", "'wall_events': 1"),
        ("close-twice", "close", "a second close() raised RuntimeError"),
    ],
)
def test_a_broken_plant_is_caught_naming_the_rule(fault: str, rule: str, says: str) -> None:
    plant = Broken(fault)
    seen: list[Outcome] = []
    with pytest.raises(PlantCheckError) as err:
        check_plant(
            plant, count=N, initial=INITIAL, n_obstacles=len(OBSTACLES), on_outcome=seen.append
        )
    assert err.value.rule == rule
    assert f"rule {rule!r} broken" in str(err.value)
    assert says in str(err.value), str(err.value)
    assert err.value.status == 422  # an Invalid: a rule broken, like a bad scenario value
    # The rules before it passed, in order; the failure was reported too.
    before = list(RULES)[: list(RULES).index(rule)]
    assert [o.rule for o in err.value.outcomes] == before
    assert [o.status for o in seen] == ["pass"] * len(before) + ["fail"]
    # Zero on every way out: the plant was halted before the error propagated.
    assert plant.halts >= 1


def test_a_plant_missing_a_method_is_caught_by_the_protocol_rule() -> None:
    with pytest.raises(PlantCheckError, match="rule 'protocol' broken: NoHalt lacks halt"):
        check_plant(NoHalt())  # type: ignore[arg-type]


def test_an_error_inside_the_plant_is_reported_under_its_rule() -> None:
    class Failing(KinematicPlant):
        def halt(self) -> None:
            raise OSError("serial port vanished")

    with pytest.raises(PlantCheckError, match=r"rule 'halt' broken: halt\(\) raised OSError"):
        check_plant(Failing(INITIAL.copy()))


def test_a_simulated_plant_must_start_where_it_was_told() -> None:
    with pytest.raises(PlantCheckError, match=r"rule 'poses' broken: poses\(\) is 0.1 m from"):
        check_plant(KinematicPlant(INITIAL + 0.1), initial=INITIAL)


def test_soft_issues_warn_without_failing() -> None:
    # Real robots away from the scenario's start: a warning, not a failure.
    with pytest.warns(PlantCheckWarning, match="the robots stand up to 0.1 m from"):
        check_plant(KinematicPlant(INITIAL + 0.1), initial=INITIAL, tolerance=0.01)
    # A tolerance larger than the whole motion cannot tell a plant that never moves.
    with pytest.warns(PlantCheckWarning, match="a plant that never moves would pass"):
        outcomes = check_plant(KinematicPlant(INITIAL.copy()), tolerance=0.5)
    assert all(o.status == "pass" for o in outcomes)


def test_skipped_rules_are_reported_and_unknown_ones_refused() -> None:
    outcomes = check_plant(KinematicPlant(INITIAL.copy()), skip={"free-motion", "close"})
    status = {o.rule: o.status for o in outcomes}
    assert status["free-motion"] == status["close"] == "skip"
    assert status["halt"] == "pass"
    with pytest.raises(ValueError, match=r"skip: unknown rules \['fly'\]"):
        check_plant(KinematicPlant(INITIAL.copy()), skip={"fly"})


@pytest.mark.parametrize(("name", "value"), [("dt", 0.0), ("tolerance", -1.0), ("speed", math.inf)])
def test_bad_parameters_are_refused_naming_them(name: str, value: float) -> None:
    kwargs: dict[str, Any] = {name: value}
    with pytest.raises(ValueError, match=f"{name} must be a positive finite number"):
        check_plant(KinematicPlant(INITIAL.copy()), **kwargs)


def test_with_an_acceleration_limit_the_commands_respect_it() -> None:
    sent: list[tuple[FloatArray, float]] = []

    class Recording(KinematicPlant):
        def step(self, velocity: FloatArray, dt: float) -> FloatArray:
            if velocity.shape == (N, 2) and np.isfinite(velocity).all():
                sent.append((velocity.copy(), dt))
            return super().step(velocity, dt)

    check_plant(Recording(INITIAL.copy()), dt=0.02, speed=0.1, accel=1.0)
    v = np.array([s for s, _ in sent])
    assert v.any()
    assert np.sqrt((v**2).sum(axis=2)).max() <= 0.1 + 1e-12  # speed, a Euclidean norm
    for k in range(1, len(sent)):
        (before, _), (after, dt) = sent[k - 1], sent[k]
        if after.any():  # every ramp up or change of a moving command: at most accel * dt
            jump = np.sqrt(((after - before) ** 2).sum(axis=1)).max()
            assert jump <= 1.0 * dt + 1e-12, (k, jump, dt)
