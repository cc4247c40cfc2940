"""The one speed cap (server/speed.py): the Euclidean norm, the direction kept, a speed at
the limit left alone, and the rows of a plant capped each on its own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.speed import cap, cap_rows


def test_a_command_over_the_limit_keeps_its_direction() -> None:
    for vx, vy in [(3.0, 4.0), (-1.0, 1.0), (0.0, -2.0), (1e6, -1e-6)]:
        ux, uy = cap(vx, vy, 0.5)
        assert math.hypot(ux, uy) == pytest.approx(0.5, rel=1e-15)
        assert math.atan2(uy, ux) == pytest.approx(math.atan2(vy, vx), rel=1e-15)


def test_a_speed_at_or_under_the_limit_is_left_alone() -> None:
    assert cap(3.0, 4.0, 5.0) == (3.0, 4.0)  # exactly the limit
    assert cap(-0.1, 0.05, 0.2) == (-0.1, 0.05)
    assert cap(0.0, 0.0, 0.2) == (0.0, 0.0)


def test_each_row_is_capped_on_its_own_and_the_input_is_kept() -> None:
    u = np.array([[3.0, 4.0], [0.3, 0.4], [-6.0, 8.0], [0.0, 0.0]])
    before = u.copy()
    out = cap_rows(u, 0.5)
    assert np.array_equal(u, before)  # a copy: the caller's velocities are not changed
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, [[0.3, 0.4], [0.3, 0.4], [-0.3, 0.4], [0.0, 0.0]])
    for row, capped in zip(u, out, strict=True):
        assert tuple(capped) == pytest.approx(cap(float(row[0]), float(row[1]), 0.5))


def test_rows_at_the_limit_are_not_over_it() -> None:
    u = np.array([[3.0, 4.0], [-4.0, 3.0], [0.0, 5.0]])  # every speed exactly 5
    assert cap_rows(u, 5.0) is u  # nothing over: the same array, no copy


def test_whole_number_velocities_are_capped_to_floats() -> None:
    """Rows given as integers (a driver's or a test's literal) are capped, not truncated."""
    out = cap_rows(np.array([[3, 4], [0, 1]]), 1.0)  # type: ignore[arg-type]
    assert out.dtype == np.float64
    np.testing.assert_allclose(out, [[0.6, 0.8], [0.0, 1.0]], rtol=1e-15)
