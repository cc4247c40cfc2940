"""q_r(t) (server/reference.py): each motion's bounds, its seed, its step times, the field."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.reference import STEP_SLACK, STREAM, TRIES, Motion
from server.scenario import Scenario

SOME = settings(max_examples=25, deadline=None, derandomize=True, database=None)


def scenario(reference: dict[str, Any], **sim: Any) -> Scenario:
    return Scenario.parse({"reference": reference, "sim": {"plant": "kinematic", **sim}})


def steps(**keys: Any) -> Motion:
    seed = keys.pop("seed", 0)
    dt = keys.pop("dt", 0.01)
    return Motion.of(scenario({"motion": "steps", **keys}, seed=seed, dt=dt))


# -- none ------------------------------------------------------------------------------------


def test_no_motion_is_the_position_at_every_tick() -> None:
    m = Motion.of(scenario({"position": [1.25, 0.75]}))
    assert (m.moving, m.rest, m.kind) == (False, 0.0, "none")
    assert m.at(0) == m.at(10**9) == (1.25, 0.75)
    np.testing.assert_array_equal(m.block(7, 3), [[1.25, 0.75]] * 3)
    assert m.block(0, 0).shape == (0, 2)


# -- steps -----------------------------------------------------------------------------------


def test_steps_jump_at_each_interval_and_rest_after_the_last() -> None:
    m = steps(interval=2.0, moves=3)
    assert (m.moving, m.rest, m.kind) == (True, 6.0, "steps")
    q = m.block(0, 801)
    changes = np.flatnonzero(np.any(np.diff(q, axis=0) != 0, axis=1)) + 1
    assert changes.tolist() == [200, 400, 600]
    assert m.at(0) == (0.55, 0.60)
    assert m.at(199) == m.at(0) != m.at(200)
    assert m.at(600) == m.at(800) == m.at(10**12)


def test_a_step_applies_from_the_first_tick_at_or_after_its_time() -> None:
    # 0.3 / 0.1 is 2.9999999999999996 in floats: the step is at tick 3, not 4.
    m = steps(interval=0.3, moves=2, dt=0.1)
    assert m.at(2) == m.at(0) != m.at(3)
    assert m.at(5) == m.at(3) != m.at(6)
    # A time between ticks: the next tick.
    m = steps(interval=0.25, moves=1, dt=0.1)
    assert m.at(2) == m.at(0) != m.at(3)


def test_each_jump_length_lies_in_its_bounds() -> None:
    m = steps(moves=200, jump=[0.3, 0.5], interval=1.0)
    q = m.block(0, 100 * 201)[::100]
    lengths = np.hypot(*np.diff(q, axis=0).T)
    assert lengths.min() >= 0.3 and lengths.max() <= 0.5
    assert lengths.max() - lengths.min() > 0.15  # drawn, not one value


def test_an_exact_jump_length_is_every_jump() -> None:
    q = steps(moves=20, jump=[0.4, 0.4], interval=1.0).block(0, 2001)[::100]
    np.testing.assert_allclose(np.hypot(*np.diff(q, axis=0).T), 0.4, rtol=0, atol=1e-12)


def test_the_same_seed_draws_the_same_path_and_another_seed_another() -> None:
    a, b, c = steps(seed=7), steps(seed=7), steps(seed=8)
    qa, qb, qc = (m.block(0, 16000) for m in (a, b, c))
    np.testing.assert_array_equal(qa, qb)
    assert np.abs(qa - qc).max() > 0.1


def test_the_draws_are_the_references_own_stream() -> None:
    # Lengths then directions, from default_rng([seed, STREAM]): the documented stream.
    rng = np.random.default_rng([5, STREAM])
    length = rng.uniform(0.3, 0.5)
    angle = rng.uniform(0.0, 2 * math.pi)
    want = (0.55 + length * math.cos(angle), 0.60 + length * math.sin(angle))
    got = steps(seed=5, moves=1).at(1500)
    if 0.06 <= want[0] <= 3.44 and 0.06 <= want[1] <= 2.44:
        assert got == pytest.approx(want, abs=1e-15)
    else:  # redrawn: still the stream's length
        assert math.hypot(got[0] - 0.55, got[1] - 0.60) == pytest.approx(length, abs=1e-15)


def test_steps_keep_the_reference_inside_the_field_shrunk_by_the_radius() -> None:
    s = Scenario.parse(
        {
            "field": {"width": 1.0, "height": 0.8},
            "robots": {"count": 1, "initial": [0.5, 0.4], "radius": 0.05, "accessible": [1]},
            "reference": {"motion": "steps", "moves": 300, "jump": [0.2, 0.5], "interval": 1},
            "sim": {"plant": "kinematic", "seed": 3},
        }
    )
    q = Motion.of(s).block(0, 301 * 100)
    assert q[:, 0].min() >= 0.05 and q[:, 0].max() <= 0.95
    assert q[:, 1].min() >= 0.05 and q[:, 1].max() <= 0.75


def test_a_jump_no_direction_fits_points_at_the_centre_and_stops_there() -> None:
    # A jump longer than the field: no direction fits in TRIES draws, so it goes toward the
    # centre, by at most the distance to the centre.
    s = Scenario.parse(
        {
            "field": {"width": 1.0, "height": 1.0},
            "robots": {"count": 1, "initial": [0.5, 0.5], "radius": 0.05, "accessible": [1]},
            "reference": {
                "position": [0.2, 0.3],
                "motion": "steps",
                "moves": 2,
                "jump": [5.0, 6.0],
            },
            "sim": {"plant": "kinematic"},
        }
    )
    m = Motion.of(s)
    assert TRIES == 64
    assert m.at(1500) == pytest.approx((0.5, 0.5), abs=1e-15)
    assert m.at(3000) == pytest.approx((0.5, 0.5), abs=1e-15)


def test_no_moves_is_a_reference_that_never_moves() -> None:
    m = steps(moves=0)
    assert m.moving and m.rest == 0.0
    np.testing.assert_array_equal(m.block(0, 5000), [[0.55, 0.60]] * 5000)


@SOME
@given(
    seed=st.integers(0, 2**32),
    lo=st.floats(0.0, 1.0),
    span=st.floats(0.0, 1.0),
    interval=st.floats(0.05, 3.0),
    k0=st.integers(0, 5000),
)
def test_steps_hold_between_jumps_and_stay_inside_for_any_draw(
    seed: int, lo: float, span: float, interval: float, k0: int
) -> None:
    m = steps(seed=seed, jump=[lo, lo + span], interval=interval, moves=30)
    q = m.block(k0, 400)
    assert q[:, 0].min() >= 0.06 - 1e-12 and q[:, 0].max() <= 3.44 + 1e-12
    assert q[:, 1].min() >= 0.06 - 1e-12 and q[:, 1].max() <= 2.44 + 1e-12
    t = np.arange(k0, k0 + 400) * 0.01
    jumps = np.flatnonzero(np.any(np.diff(q, axis=0) != 0, axis=1)) + 1
    for j in jumps:  # a change only at the first tick at or after a step time
        i = round(t[j] / interval)
        assert 1 <= i <= 30
        assert t[j] >= i * interval - STEP_SLACK > t[j - 1]
    for k in (0, 17, 399):
        assert m.at(k0 + k) == tuple(q[k])


# -- multisine ---------------------------------------------------------------------------


def multisine(**keys: Any) -> Motion:
    seed = keys.pop("seed", 0)
    return Motion.of(scenario({"motion": "multisine", **keys}, seed=seed))


def test_a_multisine_is_the_sum_of_its_sines_with_seeded_phases() -> None:
    m = multisine(frequencies=[0.1, 0.35], amplitude=[0.04, 0.02], seed=2)
    assert (m.moving, m.rest, m.kind) == (True, math.inf, "multisine")
    phase = np.random.default_rng([2, STREAM]).uniform(0.0, 2 * math.pi, size=(2, 2))
    t = np.arange(500, 900) * 0.01
    want_x = 0.55 + 0.04 * sum(
        np.sin(2 * math.pi * f * t + phase[0, i]) for i, f in enumerate([0.1, 0.35])
    )
    want_y = 0.60 + 0.02 * sum(
        np.sin(2 * math.pi * f * t + phase[1, i]) for i, f in enumerate([0.1, 0.35])
    )
    q = m.block(500, 400)
    np.testing.assert_allclose(q[:, 0], want_x, rtol=0, atol=1e-14)
    np.testing.assert_allclose(q[:, 1], want_y, rtol=0, atol=1e-14)
    assert m.at(623) == tuple(q[123])


def test_a_multisine_stays_within_its_worst_case_and_reaches_most_of_it() -> None:
    m = multisine(frequencies=[0.05, 0.13, 0.31], amplitude=0.1)
    q = m.block(0, 200_000)
    assert np.abs(q - [0.55, 0.60]).max() <= 0.3
    assert np.abs(q - [0.55, 0.60]).max() > 0.2


def test_a_multisine_seed_sets_its_phases() -> None:
    a = multisine(frequencies=[0.2], seed=1).block(0, 1000)
    b = multisine(frequencies=[0.2], seed=1).block(0, 1000)
    c = multisine(frequencies=[0.2], seed=4).block(0, 1000)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01


# -- path --------------------------------------------------------------------------------


def test_a_path_is_linear_between_its_knots_and_holds_the_last() -> None:
    m = Motion.of(
        scenario({"motion": "path", "points": [[1.0, 1.0], [1.0, 2.0]], "times": [2.0, 4.0]})
    )
    assert (m.moving, m.rest, m.kind) == (True, 4.0, "path")
    assert m.at(0) == (0.55, 0.60)
    assert m.at(100) == pytest.approx((0.775, 0.80), abs=1e-15)
    assert m.at(200) == pytest.approx((1.0, 1.0), abs=1e-15)
    assert m.at(300) == pytest.approx((1.0, 1.5), abs=1e-15)
    assert m.at(400) == m.at(10**7) == (1.0, 2.0)


@SOME
@given(
    pts=st.lists(st.tuples(st.floats(0.0, 3.5), st.floats(0.0, 2.5)), min_size=1, max_size=6),
    gaps=st.lists(st.floats(0.01, 5.0), min_size=6, max_size=6),
    k0=st.integers(0, 3000),
)
def test_a_path_stays_in_the_hull_of_its_knots(
    pts: list[tuple[float, float]], gaps: list[float], k0: int
) -> None:
    times = np.cumsum(gaps[: len(pts)]).tolist()
    m = Motion.of(scenario({"motion": "path", "points": pts, "times": times}))
    q = m.block(k0, 300)
    every = np.array([(0.55, 0.60), *pts])
    assert (q >= every.min(axis=0) - 1e-12).all() and (q <= every.max(axis=0) + 1e-12).all()
    assert m.rest == times[-1]
    assert m.at(k0 + 299) == tuple(q[299])


# -- the rules' corners (mutation testing's survivors) -----------------------------------


@pytest.mark.parametrize(
    ("interval", "tick"),
    [
        # 0.070000001 - 1e-9 is 0.07 and 0.07 / 0.01 is 7.000000000000001: ceil says 8, but
        # tick 7 (7 x 0.01 = 0.07) is already at the step time.
        (0.070000001, 7),
        # 0.09000000100000001 - 1e-9 is 0.09000000000000001, / 0.01 is 9.0: ceil says 9, but
        # 9 x 0.01 = 0.09 is before it.
        (0.09000000100000001, 10),
        # a step before the first tick (t - STEP_SLACK < 0) applies from tick 0
        (5e-10, 0),
    ],
)
def test_a_step_is_at_the_first_tick_whose_row_time_reaches_it_whatever_the_rounding(
    interval: float, tick: int
) -> None:
    m = steps(interval=interval, moves=1)
    assert (tick - 1) * 0.01 < interval - STEP_SLACK <= tick * 0.01
    assert m._ticks.tolist() == [tick]
    assert m.at(tick) != (0.55, 0.60)
    if tick:
        assert m.at(tick - 1) == (0.55, 0.60)


def test_the_rest_of_each_motion() -> None:
    from server.reference import rest_of
    from server.scenario import Reference

    assert rest_of(Reference()) == 0.0 == Motion.of(scenario({})).rest
    assert rest_of(Reference(motion="steps", interval=2.5, moves=4)) == 10.0
    assert rest_of(Reference(motion="path", points=[(1, 1), (2, 2)], times=[3, 8.5])) == 8.5
    assert rest_of(Reference(motion="path")) == 0.0  # not validated: no knots, at rest
    assert rest_of(Reference(motion="multisine", frequencies=[0.1])) == math.inf


def test_a_jump_toward_the_centre_goes_by_its_length_when_that_is_shorter() -> None:
    # A 0.4 x 0.2 field shrunk by 0.05 is [0.05, 0.35] x [0.05, 0.15]; from the corner (0, 0)
    # no jump of 0.06 lands in it (x, y >= 0.05 needs a length >= 0.0707), so it goes 0.06
    # toward the centre (0.2, 0.1).
    s = Scenario.parse(
        {
            "field": {"width": 0.4, "height": 0.2},
            "robots": {"count": 1, "initial": [0.2, 0.1], "radius": 0.05, "accessible": [1]},
            "reference": {
                "position": [0.0, 0.0],
                "motion": "steps",
                "moves": 1,
                "jump": [0.06, 0.06],
            },
            "sim": {"plant": "kinematic"},
        }
    )
    want = 0.06 * np.array([0.2, 0.1]) / math.hypot(0.2, 0.1)
    np.testing.assert_allclose(Motion.of(s).at(1500), want, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "reference",
    [
        {"motion": "path", "points": [[1.0, 1.0]], "times": [2.0]},
        {"motion": "multisine", "frequencies": [0.3], "amplitude": 0.1},
    ],
)
def test_a_motion_is_sampled_at_its_own_tick_period(reference: dict[str, Any]) -> None:
    fine = Motion.of(scenario(reference, dt=0.01))
    coarse = Motion.of(scenario(reference, dt=0.04))
    assert coarse.dt == 0.04
    np.testing.assert_allclose(coarse.block(0, 40), fine.block(0, 160)[::4], atol=1e-12)
