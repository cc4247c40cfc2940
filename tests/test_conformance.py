"""The plant conformance check (server.conformance) rule by rule: what each rule reports
when a plant keeps it, and the whole message when a plant breaks it, so that a lab reading
``hrn check-driver`` learns what was expected and what arrived. The plants are the kinematic
plant with one member replaced. tests/test_plant_conformance.py runs the check on every
plant of the testbed."""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from server.conformance import RULES, PlantCheckError, PlantCheckWarning, check_plant
from server.drivers.paced import Paced
from server.plant import Contacts, FloatArray, KinematicPlant

N = 3
INITIAL = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])


class Plant(KinematicPlant):
    """The kinematic plant; a test replaces one member on the instance."""

    def __init__(self, n_obstacles: int = 2) -> None:
        super().__init__(INITIAL.copy(), n_obstacles=n_obstacles)
        self.halts = 0

    def halt(self) -> None:
        self.halts += 1


def broken(plant: Any, rule: str, **kw: Any) -> str:
    """The reason check_plant gives for ``plant``, which must break ``rule``."""
    with pytest.raises(PlantCheckError) as err:
        check_plant(plant, **kw)
    assert err.value.rule == rule, err.value
    assert str(err.value) == f"plant check: rule {rule!r} broken: {err.value.reason}"
    return err.value.reason


# -- what each rule reports when it passes -------------------------------------------------------


def test_every_rule_says_what_it_saw() -> None:
    outcomes = check_plant(Plant(), count=N, initial=INITIAL, n_obstacles=2)
    detail = {o.rule: o.detail for o in outcomes}
    assert list(detail) == list(RULES)
    assert detail["protocol"] == "Plant has every member of Plant"
    assert detail["count"] == "3 robots"
    assert detail["poses"] == "3 x 2 float64 positions, fresh on every call"
    assert detail["contacts"] == "3 robots, 2 obstacles"
    assert detail["zero-step"] == "20 ticks of zero velocity at dt = 0.01 s moved nothing"
    assert detail["wrong-shape"] == (
        "6 wrong shapes refused, each message naming (3, 2) and the shape sent"
    )
    assert detail["non-finite"] == "NaN, inf and -inf refused; the plant stepped on"
    assert detail["command-untouched"] == "the velocity array was left as it was"
    assert re.fullmatch(
        r"100 ticks \(dt = 0\.01 s, then 0\.005 s\) followed eta \+ dt v within \S+ m "
        r"\(tolerance 1e-09 m\)",
        detail["free-motion"],
    ), detail["free-motion"]
    assert detail["halt"] == "stopped after 30 ticks of motion, and stayed still"
    assert detail["no-contact"] == "no contact counted"
    assert detail["close"] == "closed twice without error"


def test_a_wrapper_is_named_with_what_it_wraps() -> None:
    (protocol, *_) = check_plant(Paced(Plant()), skip=set(RULES) - {"protocol"})
    assert protocol.detail == "Paced(Plant) has every member of Plant"


def test_a_single_robot_plant_keeps_the_contract() -> None:
    outcomes = check_plant(KinematicPlant(np.array([[1.0, 1.0]])), count=1)
    assert {o.rule: o.detail for o in outcomes}["count"] == "1 robots"


def test_two_robots_have_five_wrong_shapes() -> None:
    plant = KinematicPlant(np.array([[1.0, 1.0], [2.0, 1.0]]))
    outcomes = {o.rule: o.detail for o in check_plant(plant)}
    assert outcomes["wrong-shape"].startswith("5 wrong shapes refused")  # (2, n) is right


def test_the_free_motion_changes_tick_length_and_follows_dt_v() -> None:
    seen: list[float] = []

    class Recording(Plant):
        def step(self, velocity: FloatArray, dt: float) -> FloatArray:
            if np.isfinite(velocity).all() and velocity.shape == (N, 2) and velocity.any():
                seen.append(dt)
            return super().step(velocity, dt)

    check_plant(Recording(), dt=0.02, skip={"halt", "command-untouched"})
    assert seen == [0.02] * 60 + [0.01] * 40


def test_the_check_is_the_same_for_the_same_seed_and_differs_for_another() -> None:
    def commands(seed: int | None = None) -> list[list[list[float]]]:
        got: list[list[list[float]]] = []

        class Recording(Plant):
            def step(self, velocity: FloatArray, dt: float) -> FloatArray:
                if velocity.shape == (N, 2) and np.isfinite(velocity).all() and velocity.any():
                    got.append(velocity.tolist())
                return super().step(velocity, dt)

        if seed is None:
            check_plant(Recording())
        else:
            check_plant(Recording(), seed=seed)
        return got

    def commands_default() -> list[list[list[float]]]:
        return commands(None)

    assert commands(3) == commands(3) != commands(4)
    assert commands(0) == commands_default()
    v = np.array(commands(0))
    s = 0.05 / math.sqrt(2)
    assert np.abs(v).max() <= s and np.abs(v).max() > 0.9 * s  # each axis uniform in [-s, s]


# -- count, poses, contacts -------------------------------------------------------------------


def _with_count(value: Any) -> Plant:
    class Counted(Plant):
        @property
        def count(self) -> Any:
            return value

    return Counted()


@pytest.mark.parametrize(
    ("value", "want", "message"),
    [
        (3.0, None, "count is a float (3.0), expected an int"),
        (True, None, "count is a bool (True), expected an int"),
        (0, None, "count is 0, expected at least 1 robot"),
        (3, 4, "count is 3, expected 4 (the scenario's robots)"),
    ],
)
def test_a_bad_count_is_named(value: Any, want: int | None, message: str) -> None:
    assert broken(_with_count(value), "count", count=want) == message


@pytest.mark.parametrize(
    ("poses", "message"),
    [
        (lambda: INITIAL.tolist(), "poses() returned a list, expected a numpy array (3, 2) (m)"),
        (
            lambda: np.zeros((3, 3)),
            "poses() returned shape (3, 3), expected (3, 2) (one (x, y) row per robot, m)",
        ),
        (lambda: INITIAL.astype(np.float32), "poses() returned dtype float32, expected float64"),
        (
            lambda: np.array([[1.0, math.nan], [2.0, 1.0], [3.0, 1.0]]),
            "poses() returned non-finite positions: [[1.0, nan], [2.0, 1.0], [3.0, 1.0]]",
        ),
        (lambda: np.asfortranarray(INITIAL), "poses() returned an array that is not C-contiguous"),
    ],
    ids=["list", "shape", "dtype", "nan", "fortran"],
)
def test_bad_poses_are_named(poses: Callable[[], Any], message: str) -> None:
    plant = Plant()
    plant.poses = poses  # type: ignore[method-assign]
    assert broken(plant, "poses") == message


def test_poses_that_raise_are_named() -> None:
    plant = Plant()

    def fail() -> FloatArray:
        raise OSError("no fix")

    plant.poses = fail  # type: ignore[method-assign]
    assert broken(plant, "poses") == "poses() raised OSError('no fix')"


def test_the_plants_own_array_is_not_fresh() -> None:
    plant = Plant()
    plant.poses = lambda: plant._eta  # type: ignore[method-assign]
    assert broken(plant, "poses") == (
        "poses() returned the plant's own array: writing into it changed the plant; expected "
        "a fresh array the caller may keep"
    )


def test_the_same_array_twice_is_not_fresh() -> None:
    plant = Plant()
    same = INITIAL.copy()
    calls = [0]

    def poses() -> FloatArray:
        calls[0] += 1
        return INITIAL.copy() if calls[0] <= 2 else same

    plant.poses = poses  # type: ignore[method-assign]
    assert broken(plant, "poses") == "poses() returned the same array twice, expected a fresh one"


def _drifting(step: float) -> Plant:
    plant = Plant()
    calls = [0]

    def poses() -> FloatArray:
        calls[0] += 1
        return INITIAL + (step if calls[0] >= 2 else 0.0)

    plant.poses = poses  # type: ignore[method-assign]
    return plant


def test_poses_that_move_between_two_reads_break_the_rule() -> None:
    assert broken(_drifting(0.25), "poses") == (
        "poses() read twice: robot 1 moved 0.25 m, expected no change at all"
    )
    assert broken(_drifting(0.25), "poses", tolerance=0.1) == (
        "poses() read twice: robot 1 moved 0.25 m, expected at most 0.1 m"
    )
    check_plant(_drifting(1e-7), tolerance=0.1, skip=set(RULES) - {"protocol", "count", "poses"})


def test_a_start_away_from_initial_fails_a_simulated_plant_and_warns_for_a_real_one() -> None:
    start = INITIAL + 2e-6
    assert broken(KinematicPlant(start), "poses", initial=INITIAL, tolerance=1e-6) == (
        "poses() is 2e-06 m from the initial positions it was given (tolerance 1e-06 m): a "
        "simulated plant starts there"
    )
    with pytest.warns(PlantCheckWarning) as got:
        check_plant(
            KinematicPlant(INITIAL + 3e-6), initial=INITIAL, tolerance=2e-6, skip={"free-motion"}
        )
    assert [str(w.message) for w in got] == [
        "the robots stand up to 3e-06 m from the scenario's initial positions (tolerance 2e-06 m)"
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Exactly at the tolerance is within it (powers of two: no rounding in the offset).
        exact, real = 2.0**-20, 2.0**-19  # below and above EXACT = 1e-6
        check_plant(KinematicPlant(INITIAL + exact), initial=INITIAL, tolerance=exact)
        check_plant(KinematicPlant(INITIAL + real), initial=INITIAL, tolerance=real)
        check_plant(KinematicPlant(INITIAL.ravel()), initial=INITIAL.ravel())


@pytest.mark.parametrize(
    ("contacts", "n_obstacles", "message"),
    [
        (lambda: {"robot_events": []}, None, "contacts() returned a dict, expected Contacts"),
        (
            lambda: Contacts(
                np.zeros((3, 1), dtype=np.int64),
                np.zeros(3),
                np.zeros(0, dtype=np.int64),
                np.zeros(0),
            ),
            None,
            "contacts().robot_events is array([[0],\n       [0],\n       [0]]), expected a 1-D "
            "numpy array",
        ),
        (
            lambda: Contacts([0, 0, 0], np.zeros(3), np.zeros(0, dtype=np.int64), np.zeros(0)),  # type: ignore[arg-type]
            None,
            "contacts().robot_events is [0, 0, 0], expected a 1-D numpy array",
        ),
        (
            lambda: Contacts(np.zeros(3), np.zeros(3), np.zeros(0, dtype=np.int64), np.zeros(0)),
            None,
            "contacts().robot_events has dtype float64, expected integer",
        ),
        (
            lambda: Contacts(
                np.zeros(3, dtype=np.int64),
                np.zeros(3, dtype=np.int64),
                np.zeros(0, dtype=np.int64),
                np.zeros(0),
            ),
            None,
            "contacts().robot_time has dtype int64, expected floating",
        ),
        (
            lambda: Contacts(
                np.zeros(3, dtype=np.int64), np.zeros(2), np.zeros(0, dtype=np.int64), np.zeros(0)
            ),
            None,
            "contacts().robot_time has shape (2,), expected (3,)",
        ),
        (
            lambda: Contacts.zeros(3, 1),
            2,
            "contacts().obstacle_events has shape (1,), expected (2,)",
        ),
        (
            lambda: Contacts(
                np.zeros(3, dtype=np.int64), np.zeros(3), np.zeros(2, dtype=np.int64), np.zeros(1)
            ),
            2,
            "contacts().obstacle_time has shape (1,), expected (2,)",
        ),
        (
            lambda: Contacts(np.zeros(3, dtype=np.int64), np.zeros(3), np.zeros(2), np.zeros(2)),
            None,
            "contacts().obstacle_events has dtype float64, expected integer",
        ),
        (
            lambda: Contacts(
                np.zeros(3, dtype=np.int64),
                np.zeros(3),
                np.zeros(2, dtype=np.int64),
                np.zeros(2, dtype=np.int64),
            ),
            None,
            "contacts().obstacle_time has dtype int64, expected floating",
        ),
        (
            lambda: Contacts(
                np.zeros(3, dtype=np.int64), np.zeros(3), np.zeros(2, dtype=np.int64), np.zeros(1)
            ),
            None,
            "contacts().obstacle_events has shape (2,) but obstacle_time (1,): one entry per "
            "obstacle in both",
        ),
    ],
    ids=[
        "not-contacts",
        "2-d",
        "a-list",
        "float-events",
        "int-time",
        "short-time",
        "obstacles",
        "obstacle-time",
        "float-obstacle-events",
        "int-obstacle-time",
        "obstacle-lengths",
    ],
)
def test_bad_contacts_are_named(
    contacts: Callable[[], Any], n_obstacles: int | None, message: str
) -> None:
    plant = Plant()
    plant.contacts = contacts  # type: ignore[method-assign]
    assert broken(plant, "contacts", n_obstacles=n_obstacles) == message


def test_any_obstacle_count_passes_when_none_is_asked_for() -> None:
    outcomes = check_plant(Plant(n_obstacles=5), skip={"free-motion"})
    assert {o.rule: o.detail for o in outcomes}["contacts"] == "3 robots, 5 obstacles"


# -- steps -------------------------------------------------------------------------------------


def _stepping(step: Callable[[Plant, FloatArray, float], Any], **kw: Any) -> Plant:
    class Stepping(Plant):
        def step(self, velocity: FloatArray, dt: float) -> FloatArray:
            return step(self, velocity, dt)  # type: ignore[no-any-return]

    return Stepping(**kw)


def test_zero_steps_that_move_break_the_rule() -> None:
    def creep(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        out = KinematicPlant.step(p, v, dt)
        out[2, 0] += 0.001
        return out

    assert broken(_stepping(creep), "zero-step") == (
        "20 steps of zero velocity: robot 3 moved 0.02 m, expected at most 1e-09 m"
    )


def test_a_step_that_raises_or_returns_garbage_is_named() -> None:
    def fail(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        raise RuntimeError("motor fault")

    assert (
        broken(_stepping(fail), "zero-step")
        == "step(velocity, 0.01) raised RuntimeError('motor fault')"
    )

    def garbage(p: Plant, v: FloatArray, dt: float) -> Any:
        return [0.0]

    assert broken(_stepping(garbage), "zero-step", dt=0.02) == (
        "step(velocity, 0.02) returned a list, expected a numpy array (3, 2) (m)"
    )


def test_the_poses_after_zero_steps_must_agree_with_what_step_returned() -> None:
    plant = Plant()
    calls = [0]
    real = plant.poses

    def poses() -> FloatArray:
        calls[0] += 1
        out = real()
        if calls[0] > 5:  # after the poses rule's reads and the zero-step rule's first
            out[0, 1] += 0.5
        return out

    plant.poses = poses  # type: ignore[method-assign]
    assert broken(plant, "zero-step") == (
        "poses() after zero steps: robot 1 moved 0.5 m, expected at most 1e-09 m"
    )


def _refusing(refuse: Callable[[FloatArray], None]) -> Plant:
    def step(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        refuse(v)
        return KinematicPlant.step(p, v, dt)

    return _stepping(step)


def test_a_wrong_shape_accepted_or_refused_badly_is_named() -> None:
    def accept(v: FloatArray) -> None:
        if v.shape != (N, 2):
            raise _Accepted

    class _Accepted(Exception):
        pass

    def silently(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape != (N, 2):
            return p.poses()
        return KinematicPlant.step(p, v, dt)

    assert broken(_stepping(silently), "wrong-shape") == (
        "step with a velocity of shape (3, 3) was accepted, expected a ValueError"
    )

    def type_error(v: FloatArray) -> None:
        if v.shape != (N, 2):
            raise TypeError("no")

    assert broken(_refusing(type_error), "wrong-shape") == (
        "step with a velocity of shape (3, 3) raised TypeError('no'), expected a ValueError"
    )

    def vague(v: FloatArray) -> None:
        if v.shape != (N, 2):
            raise ValueError("bad velocity")

    assert broken(_refusing(vague), "wrong-shape") == (
        "a velocity of shape (3, 3) was refused with ValueError('bad velocity'), expected a "
        "message naming the shape expected (3, 2) and the shape that arrived (3, 3)"
    )

    def half(v: FloatArray) -> None:
        if v.shape != (N, 2):
            raise ValueError("expected (3, 2)")

    assert "the shape that arrived (3, 3)" in broken(_refusing(half), "wrong-shape")

    def other_half(v: FloatArray) -> None:
        if v.shape != (N, 2):
            raise ValueError(f"got {v.shape}")

    assert "the shape that arrived (3, 3)" in broken(_refusing(other_half), "wrong-shape")


def test_a_plant_that_moves_while_refusing_is_named() -> None:
    def move_then_refuse(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape != (N, 2):
            p._eta[0, 0] += 1e-12  # even a rounding's worth: a simulated plant is exact
            raise ValueError(f"velocity must have shape (3, 2), got {v.shape}")
        return KinematicPlant.step(p, v, dt)

    assert broken(_stepping(move_then_refuse), "wrong-shape") == (
        "after refusing a velocity of shape (3, 3): robot 1 moved 1e-12 m, expected no change "
        "at all"
    )
    check_plant(_stepping(move_then_refuse), tolerance=1e-3, skip={"free-motion"})


def test_a_non_finite_velocity_must_be_refused_saying_finite() -> None:
    def vague(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape == (N, 2) and not np.isfinite(v).all():
            raise ValueError("bad number")
        return KinematicPlant.step(p, v, dt)

    assert broken(_stepping(vague), "non-finite") == (
        "step with a velocity holding nan raised ValueError('bad number'), expected it to say "
        "'finite'"
    )

    def nan_ok_inf_not(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape == (N, 2) and np.isinf(v).any():
            raise ValueError("must be finite")
        return KinematicPlant.step(p, np.nan_to_num(v) if v.shape == (N, 2) else v, dt)

    assert broken(_stepping(nan_ok_inf_not), "non-finite") == (
        "step with a velocity holding nan was accepted, expected a ValueError"
    )


def test_the_bad_entry_is_in_the_middle_robots_y() -> None:
    seen: list[FloatArray] = []

    def record(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape == (N, 2) and not np.isfinite(v).all():
            seen.append(v.copy())
        return KinematicPlant.step(p, v, dt)

    check_plant(_stepping(record), skip={"free-motion"})
    assert [np.argwhere(~np.isfinite(v)).tolist() for v in seen] == [[[1, 1]]] * 3
    assert [float(v[1, 1]) for v in seen][1:] == [math.inf, -math.inf]


def test_a_plant_that_stops_after_a_refusal_breaks_the_rule() -> None:
    refused = [False]

    def sulk(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape == (N, 2) and not np.isfinite(v).all():
            refused[0] = True
            raise ValueError("must be finite")
        out = KinematicPlant.step(p, v, dt)
        if refused[0]:
            out[0, 0] += 0.01
        return out

    assert broken(_stepping(sulk), "non-finite") == (
        "a zero step after the refusal: robot 1 moved 0.01 m, expected at most 1e-09 m"
    )


def test_a_plant_that_alters_the_command_is_named_with_both() -> None:
    def clip(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        out = KinematicPlant.step(p, v, dt)
        if np.isfinite(v).all() and v.any():
            v[:] = 0.0
        return out

    reason = broken(_stepping(clip), "command-untouched", seed=1)
    assert re.fullmatch(
        r"step changed the velocity it was given: sent \[\[.+\]\], afterwards "
        r"\[\[0\.0, 0\.0\], \[0\.0, 0\.0\], \[0\.0, 0\.0\]\]; a plant must copy what it alters",
        reason,
    ), reason


def test_free_motion_off_course_names_the_tick_the_robot_and_both_positions() -> None:
    def slow(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        ok = v.shape == (N, 2) and np.isfinite(v).all()
        return KinematicPlant.step(p, 0.5 * v if ok else v, dt)

    reason = broken(_stepping(slow), "free-motion", tolerance=1e-4)
    m = re.fullmatch(
        r"tick (\d+) \(dt = 0\.01 s\): robot (\d) is at \((\d\.\d{4}), (\d\.\d{4})\) m, "
        r"(\S+) m from eta \+ dt v = \((\d\.\d{4}), (\d\.\d{4})\) m \(tolerance 0\.0001 m\)",
        reason,
    )
    assert m, reason
    at = np.array([float(m[3]), float(m[4])])
    want = np.array([float(m[6]), float(m[7])])
    assert float(m[5]) == pytest.approx(np.hypot(*(at - want)), abs=2e-4)
    assert float(m[5]) > 1e-4


def test_free_motion_names_the_robot_that_is_off_and_where_it_is() -> None:
    def robot2_slips(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape == (N, 2) and np.isfinite(v).all():
            v = v.copy()
            v[1] *= 0.5
        return KinematicPlant.step(p, v, dt)

    plant = _stepping(robot2_slips)
    reason = broken(plant, "free-motion", tolerance=1e-4)
    m = re.match(r"tick \d+ \(dt = 0\.01 s\): robot 2 is at \((\S+), (\S+)\) m, ", reason)
    assert m, reason
    x, y = plant.poses()[1]  # halted where it was
    assert (m[1], m[2]) == (f"{x:.4f}", f"{y:.4f}")


def test_free_motion_judges_each_robot_by_its_own_error() -> None:
    # Every robot 0.6 x tolerance off its course: within the tolerance each, not in sum.
    def biased(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        out = KinematicPlant.step(p, v, dt)
        if v.shape == (N, 2) and np.isfinite(v).all() and v.any() and not hasattr(p, "biased"):
            p._eta += 0.6e-3 / math.sqrt(2)
            p.biased = True  # type: ignore[attr-defined]
        return out

    outcomes = check_plant(_stepping(biased), tolerance=1e-3, skip={"command-untouched"})
    detail = {o.rule: o.detail for o in outcomes}["free-motion"]
    assert "within 0.0006 m" in detail, detail


def test_an_exact_plant_reports_a_tiny_worst_error() -> None:
    detail = {o.rule: o.detail for o in check_plant(Plant())}["free-motion"]
    worst = float(re.search(r"within (\S+) m", detail)[1])  # type: ignore[index]
    assert worst < 1e-12


def test_a_plant_that_ignores_the_tick_length_fails_when_it_changes() -> None:
    def fixed_dt(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        return KinematicPlant.step(p, v, 0.01)

    reason = broken(_stepping(fixed_dt), "free-motion")
    assert reason.startswith("tick 60 (dt = 0.005 s): robot ")


def test_poses_after_the_motion_must_agree_with_the_last_step() -> None:
    plant = Plant()
    real = plant.poses
    moved = [False]

    def step(v: FloatArray, dt: float) -> FloatArray:
        out = KinematicPlant.step(plant, v, dt)
        moved[0] = moved[0] or bool(np.isfinite(v).all() and v.shape == (N, 2) and v.any())
        return out

    def poses() -> FloatArray:
        out = real()
        if moved[0]:
            out[1, 0] += 0.5
        return out

    plant.step = step  # type: ignore[method-assign]
    plant.poses = poses  # type: ignore[method-assign]
    assert broken(plant, "free-motion", skip={"command-untouched"}) == (
        "poses() after the last step: robot 2 moved 0.5 m, expected no change at all"
    )


def test_a_short_motion_warns_that_it_proves_nothing() -> None:
    with pytest.warns(PlantCheckWarning) as got:
        check_plant(Plant(), tolerance=1.0, speed=0.01)
    (w,) = got
    assert re.fullmatch(
        r"the free motion took the bodies at most \S+ m, no more than the tolerance 1 m: a "
        r"plant that never moves would pass too \(raise speed or lower the tolerance\)",
        str(w.message),
    ), w.message
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_plant(Plant(), tolerance=0.005, speed=0.01)  # 0.01 m/s for 0.8 s: 5.7 mm
    # The travel is the fastest robot's per tick, not the robots' sum: 7 mm would warn.
    with pytest.warns(PlantCheckWarning):
        check_plant(Plant(), tolerance=0.007, speed=0.01)


# -- halt, contact, close -----------------------------------------------------------------------


def test_a_halt_that_raises_or_does_not_stop_is_named() -> None:
    plant = Plant()

    def fail() -> None:
        raise OSError("port vanished")

    plant.halt = fail  # type: ignore[method-assign]
    assert broken(plant, "halt") == "halt() raised OSError('port vanished')"

    coasting = Plant()
    real = coasting.poses
    halted = [False]

    def poses() -> FloatArray:
        out = real()
        return out + 0.25 if halted[0] else out

    def halt() -> None:
        halted[0] = True

    coasting.poses = poses  # type: ignore[method-assign]
    coasting.halt = halt  # type: ignore[method-assign]
    assert broken(coasting, "halt") == "halt(): robot 1 moved 0.25 m, expected at most 1e-09 m"


def test_a_plant_that_drifts_after_halt_is_named() -> None:
    halted = [False]

    def drift(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        out = KinematicPlant.step(p, v, dt)
        if halted[0]:
            out[0, 0] += 0.001
        return out

    plant = _stepping(drift)

    def halt() -> None:
        halted[0] = True

    plant.halt = halt  # type: ignore[method-assign]
    assert broken(plant, "halt") == (
        "20 zero steps after halt(): robot 1 moved 0.02 m, expected at most 1e-09 m"
    )


@pytest.mark.parametrize(
    ("touch", "says"),
    [
        (
            {"wall_events": 1},
            "{'robot_events': 0, 'wall_events': 1, 'robot_robot_events': 0} (wall_time 0 s)",
        ),
        ({"robot_robot_events": 2}, "'robot_robot_events': 2} (wall_time 0 s)"),
        ({"wall_time": 0.5}, "(wall_time 0.5 s)"),
        ({"robot_time": 0.25}, "{'robot_events': 0, 'wall_events': 0, 'robot_robot_events': 0}"),
        ({"robot_events": 1}, "{'robot_events': 1, 'wall_events': 0,"),
    ],
)
def test_any_contact_counted_breaks_the_rule(touch: dict[str, float], says: str) -> None:
    plant = Plant()
    c = Contacts.zeros(N, 2)
    for name, value in touch.items():
        if name in ("robot_events", "robot_time"):
            getattr(c, name)[1] = value
        else:
            setattr(c, name, value)
    calls = [0]

    def contacts() -> Contacts:
        calls[0] += 1
        return Contacts.zeros(N, 2) if calls[0] == 1 else c

    plant.contacts = contacts  # type: ignore[method-assign]
    reason = broken(plant, "no-contact")
    assert reason.startswith("contacts() counted {") and says in reason, reason
    assert reason.endswith("after motions of a few mm in free space, expected none")


def test_a_contact_record_that_disagrees_with_itself_is_named() -> None:
    class Odd(Contacts):
        def as_dict(self) -> dict[str, object]:
            return {**super().as_dict(), "total_events": 1}

    class Short(Contacts):
        def as_dict(self) -> dict[str, object]:
            return {**super().as_dict(), "robot_events": [0]}

    class NotAList(Contacts):
        def as_dict(self) -> dict[str, object]:
            return {**super().as_dict(), "robot_events": (0, 0, 0)}

    for kind in (Odd, Short, NotAList):
        plant = Plant()

        def contacts(kind: type[Contacts] = kind, calls: list[int] = [0]) -> Contacts:  # noqa: B006
            calls[0] += 1
            z = Contacts.zeros(N, 2)
            return z if calls[0] == 1 else kind(**vars(z))

        plant.contacts = contacts  # type: ignore[method-assign]
        reason = broken(plant, "no-contact")
        assert reason.startswith("contacts().as_dict() is {") and reason.endswith(
            "}, expected no events, 3 robots"
        ), reason


@pytest.mark.parametrize("which", [1, 2])
def test_close_must_be_idempotent(which: int) -> None:
    plant = Plant()
    calls = [0]

    def close() -> None:
        calls[0] += 1
        if calls[0] == which:
            raise RuntimeError("already closed")

    plant.close = close  # type: ignore[method-assign]
    attempt = "close()" if which == 1 else "a second close()"
    assert broken(plant, "close") == (
        f"{attempt} raised RuntimeError('already closed'); close must be idempotent"
    )


# -- the check itself -----------------------------------------------------------------------------


class Bare:
    count = N

    def poses(self) -> FloatArray:
        return INITIAL.copy()


def test_missing_and_uncallable_members_are_named_together() -> None:
    plant = Bare()
    plant.step = 5  # type: ignore[attr-defined]
    reason = broken(plant, "protocol")
    assert reason == (
        "Bare lacks contacts, halt, close, step: a Plant has count, poses(), step(velocity, dt), "
        "contacts(), halt() and close()"
    )


def test_a_plant_whose_poses_is_not_callable_lacks_poses() -> None:
    plant = Plant()
    plant.poses = 5  # type: ignore[assignment]
    assert broken(plant, "protocol").startswith("Plant lacks poses: a Plant has count")


def test_a_plant_that_is_not_a_plant_is_not_halted() -> None:
    halted: list[int] = []

    class NoClose(Plant):
        close = None  # type: ignore[assignment]

        def halt(self) -> None:
            halted.append(1)

    assert "NoClose lacks close" in broken(NoClose(), "protocol")
    assert halted == []


def test_a_failure_halts_the_plant_and_reports_the_rule() -> None:
    plant = _with_count(0)
    seen: list[Any] = []
    with pytest.raises(PlantCheckError) as err:
        check_plant(plant, on_outcome=seen.append)
    assert [(o.rule, o.status) for o in seen] == [("protocol", "pass"), ("count", "fail")]
    assert seen[-1].detail == err.value.reason == "count is 0, expected at least 1 robot"
    assert [o.rule for o in err.value.outcomes] == ["protocol"]
    assert plant.halts == 1


def test_an_unexpected_error_in_a_rule_is_reported_as_raised() -> None:
    plant = Plant()

    def contacts() -> Contacts:
        raise KeyError("boom")

    plant.contacts = contacts  # type: ignore[method-assign]
    assert broken(plant, "contacts") == "raised KeyError('boom')"
    assert plant.halts == 1


def test_a_warning_made_an_error_halts_the_plant_and_propagates() -> None:
    plant = Plant()
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlantCheckWarning)
        with pytest.raises(PlantCheckWarning):
            check_plant(plant, tolerance=1.0)
    assert plant.halts == 1


def test_a_halt_that_fails_after_a_failure_does_not_hide_it() -> None:
    plant = _with_count(0)

    def fail() -> None:
        raise OSError("gone")

    plant.halt = fail  # type: ignore[method-assign]
    assert broken(plant, "count") == "count is 0, expected at least 1 robot"


def test_skipped_rules_are_reported_as_such() -> None:
    seen: list[Any] = []
    outcomes = check_plant(Plant(), skip=["halt"], on_outcome=seen.append)
    assert seen == outcomes
    (halt,) = [o for o in outcomes if o.rule == "halt"]
    assert (halt.status, halt.detail) == ("skip", "skipped by the caller")


def test_unknown_rules_and_bad_numbers_are_refused_naming_them() -> None:
    with pytest.raises(ValueError) as err:
        check_plant(Plant(), skip={"fly", "halt", "swim"})
    assert str(err.value) == f"skip: unknown rules ['fly', 'swim']; the rules are {list(RULES)}"
    for name in ("dt", "tolerance", "speed"):
        for bad in (0.0, -1.0, math.inf, math.nan):
            with pytest.raises(ValueError) as err:
                check_plant(Plant(), **{name: bad})
            assert str(err.value) == f"{name} must be a positive finite number, got {bad!r}"
    for bad in (0.0, math.inf):
        with pytest.raises(ValueError) as err:
            check_plant(Plant(), accel=bad)
        assert str(err.value) == f"accel must be a positive finite number (m/s^2), got {bad!r}"


def test_with_an_acceleration_limit_the_motion_ramps_from_rest() -> None:
    sent: list[FloatArray] = []

    def record(p: Plant, v: FloatArray, dt: float) -> FloatArray:
        if v.shape == (N, 2) and np.isfinite(v).all():
            sent.append(v.copy())
        return KinematicPlant.step(p, v, dt)

    check_plant(_stepping(record), dt=0.01, speed=0.1, accel=0.5)
    first = next(v for v in sent if v.any())
    # From rest, one tick may reach accel * dt = 5 mm/s, 3.5 mm/s per axis.
    per_axis = 0.5 * 0.01 / math.sqrt(2)
    assert 0.0 < np.abs(first).max() <= per_axis + 1e-15
    v = np.array(sent)
    moving = v.any(axis=(1, 2))
    both = moving[1:] & moving[:-1]  # two commands in a row, neither of them a stop
    steps = np.abs(np.diff(v, axis=0))[both]
    assert steps.max() == pytest.approx(per_axis, rel=1e-9)  # the limit is reached, not passed
