"""The plant interface (server.plant): the contact counts as a summary reports them, the
velocity gate every plant applies before it moves anything, and the paper's kinematic plant,
eta[k+1] = eta[k] + h v exactly (docs/model.md). tests/test_plant_conformance.py runs the
whole Plant contract on every plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.plant import Contacts, KinematicPlant, check_velocity


def test_zero_contacts_have_one_entry_per_robot_and_per_obstacle() -> None:
    c = Contacts.zeros(3, 2)
    assert c.robot_events.shape == (3,) and c.robot_events.dtype == np.int64
    assert c.robot_time.shape == (3,) and c.robot_time.dtype == np.float64
    assert c.obstacle_events.shape == (2,) and c.obstacle_events.dtype == np.int64
    assert c.obstacle_time.shape == (2,) and c.obstacle_time.dtype == np.float64
    assert not (c.robot_events.any() or c.robot_time.any() or c.obstacle_events.any())
    assert not c.obstacle_time.any()
    assert (c.wall_events, c.wall_time, c.robot_robot_events) == (0, 0.0, 0)


def test_contacts_as_dict_is_plain_json_with_the_total() -> None:
    c = Contacts(
        robot_events=np.array([2, 0, 1]),
        robot_time=np.array([0.5, 0.0, 0.25]),
        obstacle_events=np.array([1]),
        obstacle_time=np.array([0.125]),
        wall_events=np.int64(2),  # type: ignore[arg-type]
        wall_time=np.float64(0.375),  # type: ignore[arg-type]
        robot_robot_events=np.int64(1),  # type: ignore[arg-type]
    )
    d = c.as_dict()
    assert d == {
        "robot_events": [2, 0, 1],
        "robot_time": [0.5, 0.0, 0.25],
        "obstacle_events": [1],
        "obstacle_time": [0.125],
        "wall_events": 2,
        "wall_time": 0.375,
        "robot_robot_events": 1,
        "total_events": 3,
    }
    assert type(d["wall_events"]) is int and type(d["wall_time"]) is float
    assert type(d["robot_robot_events"]) is int and type(d["total_events"]) is int


def test_check_velocity_gives_the_sum_of_squares() -> None:
    assert check_velocity(np.array([[3.0, 4.0], [1.0, -2.0]]), (2, 2)) == 30.0
    assert check_velocity(np.zeros((1, 2)), (1, 2)) == 0.0


def test_check_velocity_refuses_what_is_not_an_array_naming_both() -> None:
    with pytest.raises(TypeError) as err:
        check_velocity([[0.0, 0.0]], (1, 2))  # type: ignore[arg-type]
    assert str(err.value) == "velocity must be a numpy array with shape (1, 2) (m/s), got list"


def test_check_velocity_refuses_a_wrong_shape_naming_both() -> None:
    with pytest.raises(ValueError) as err:
        check_velocity(np.zeros((2, 3)), (2, 2))
    assert str(err.value) == (
        "velocity must have shape (2, 2) (one (vx, vy) row per robot, m/s), got (2, 3)"
    )


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_check_velocity_refuses_a_non_finite_entry(bad: float) -> None:
    v = np.zeros((3, 2))
    v[1, 1] = bad
    with pytest.raises(ValueError) as err:
        check_velocity(v, (3, 2))
    assert str(err.value) == "velocity must be finite (m/s): got NaN or infinity"


def test_check_velocity_refuses_a_speed_too_large_to_square() -> None:
    with pytest.raises(ValueError) as err:
        check_velocity(np.array([[1e200, 0.0]]), (1, 2))
    assert str(err.value) == "velocity is too large to be a speed (|v| > 1e150 m/s)"


def test_the_kinematic_plant_moves_by_exactly_h_v() -> None:
    start = [[1.0, 2.0], [0.5, 0.25]]
    plant = KinematicPlant(np.array(start), n_obstacles=2)
    assert plant.count == 2
    v = np.array([[0.5, -0.25], [0.0, 1.0]])
    eta = plant.step(v, 0.5)
    assert eta.tolist() == [[1.25, 1.875], [0.5, 0.75]]
    assert plant.step(v, 0.25) is eta  # the array is reused: copy it to keep it
    assert eta.tolist() == [[1.375, 1.8125], [0.5, 1.0]]
    c = plant.contacts()
    assert c.robot_events.shape == (2,) and c.obstacle_events.shape == (2,)


def test_the_kinematic_plant_starts_from_its_own_copy_of_the_start() -> None:
    start = np.array([1.0, 2.0, 3.0, 0.5])  # flat: reshaped to one (x, y) row per robot
    plant = KinematicPlant(start)
    start[:] = 0.0
    poses = plant.poses()
    assert poses.tolist() == [[1.0, 2.0], [3.0, 0.5]]
    assert poses.dtype == np.float64 and poses.flags.c_contiguous
    poses[:] = 9.0  # a fresh array each time
    assert plant.poses().tolist() == [[1.0, 2.0], [3.0, 0.5]]


def test_the_kinematic_plant_takes_whole_numbers_as_floats() -> None:
    plant = KinematicPlant(np.array([[1, 2]]))
    assert plant.step(np.array([[0.5, 0.5]]), 0.5).tolist() == [[1.25, 2.25]]


def test_a_refused_command_moves_nothing() -> None:
    plant = KinematicPlant(np.array([[1.0, 1.0], [2.0, 2.0]]))
    bad = np.array([[0.1, 0.0], [math.nan, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        plant.step(bad, 0.1)
    with pytest.raises(ValueError, match="shape"):
        plant.step(np.zeros((3, 2)), 0.1)
    assert plant.poses().tolist() == [[1.0, 1.0], [2.0, 2.0]]
    plant.halt()
    plant.close()
    assert plant.poses().tolist() == [[1.0, 1.0], [2.0, 2.0]]


def test_the_kinematic_plant_keeps_c_order_whatever_the_starts_layout() -> None:
    start = np.asfortranarray([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    eta = KinematicPlant(start).step(np.zeros((3, 2)), 0.1)
    assert eta.flags.c_contiguous  # the convention of every plant (server.plant)
