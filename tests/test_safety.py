"""The safety filter's gate (server.drivers.safety): a command is checked before it is
limited, and every refusal says what was expected and what arrived. The limits themselves
(speed, acceleration) are tested with the drivers, in tests/test_drivers.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.drivers.safety import SafetyFilter, check_command


def test_check_command_refuses_what_is_not_an_array() -> None:
    with pytest.raises(TypeError, match=r"numpy array with shape \(3, 2\) \(m/s\), got list"):
        check_command([[0.0, 0.0]] * 3, 3)


def test_check_command_names_the_shape_expected_and_given() -> None:
    with pytest.raises(ValueError, match=r"shape \(3, 2\) .* got \(2, 2\)"):
        check_command(np.zeros((2, 2)), 3)


def test_check_command_names_the_first_robot_with_a_non_finite_velocity() -> None:
    v = np.zeros((3, 2))
    v[1, 0] = math.nan
    v[2, 1] = math.inf
    with pytest.raises(ValueError, match=r"robot 2 got \[nan, 0\.0\]"):
        check_command(v, 3)


def test_check_command_gives_float64() -> None:
    out = check_command(np.ones((2, 2), dtype=np.int64), 2)
    assert out.dtype == np.float64
    assert out.tolist() == [[1.0, 1.0], [1.0, 1.0]]


@pytest.mark.parametrize("dt", [0.0, -0.02, math.nan, math.inf])
def test_filter_refuses_a_tick_that_is_not_a_positive_time(dt: float) -> None:
    f = SafetyFilter(1, max_speed=0.3, max_accel=1.0)
    with pytest.raises(ValueError, match=r"dt must be a finite number > 0 \(s\), got"):
        f.apply(np.zeros((1, 2)), dt)


def test_reset_starts_the_acceleration_limit_from_rest() -> None:
    f = SafetyFilter(1, max_speed=0.3, max_accel=1.0)
    for _ in range(20):
        f.apply(np.array([[0.3, 0.0]]), 0.02)
    assert f.last[0, 0] == pytest.approx(0.3)
    f.reset()
    assert f.last.tolist() == [[0.0, 0.0]]
    # From rest, one tick of 0.02 s allows 1.0 m/s^2 * 0.02 s = 0.02 m/s.
    assert f.apply(np.array([[0.3, 0.0]]), 0.02)[0, 0] == pytest.approx(0.02)


def test_filter_refuses_a_zero_acceleration_limit() -> None:
    with pytest.raises(ValueError, match=r"max_accel must be a finite number > 0 \(m/s\^2\)"):
        SafetyFilter(1, max_speed=0.3, max_accel=0.0)


def test_apply_caps_whole_numbers_and_leaves_the_callers_array_alone() -> None:
    f = SafetyFilter(2, max_speed=0.3, max_accel=1e6)
    wanted = np.array([[3, 4], [0, 0]])  # integers, 5 m/s for robot 1
    out = f.apply(wanted, 0.02)
    np.testing.assert_allclose(out, [[0.18, 0.24], [0.0, 0.0]])
    assert wanted.tolist() == [[3, 4], [0, 0]]
