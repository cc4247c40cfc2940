"""The [reference] keys and their checks (server/scenario.py Reference,
server/referencechecks.py): each error names the dotted key and the value."""

from __future__ import annotations

from typing import Any

import pytest

from server.scenario import Scenario, ScenarioError, loads


def problems(reference: dict[str, Any], **top: Any) -> list[tuple[str, Any, str]]:
    with pytest.raises(ScenarioError) as info:
        Scenario.parse({"reference": reference, **top})
    return [(p.field, p.value, p.message) for p in info.value.problems]


def one(reference: dict[str, Any], **top: Any) -> tuple[str, Any, str]:
    got = problems(reference, **top)
    assert len(got) == 1, got
    return got[0]


def test_the_defaults_are_a_reference_that_does_not_move() -> None:
    r = Scenario().reference
    assert (r.motion, r.interval, r.jump, r.moves) == ("none", 15.0, (0.3, 0.5), 10)
    assert (r.amplitude, r.frequencies, r.points, r.times) == (0.05, [], [], [])


def test_a_reference_that_does_not_move_is_written_as_before() -> None:
    assert Scenario().reference.model_dump(mode="json") == {
        "position": [0.55, 0.6],
        "tolerance": 0.05,
    }
    assert "motion" not in Scenario().to_toml()


def test_a_moving_reference_writes_its_own_keys_only_and_reads_back() -> None:
    s = Scenario.parse({"reference": {"motion": "steps", "moves": 3}})
    assert s.reference.model_dump(mode="json") == {
        "position": [0.55, 0.6],
        "tolerance": 0.05,
        "motion": "steps",
        "interval": 15.0,
        "jump": [0.3, 0.5],
        "moves": 3,
    }
    assert loads(s.to_toml()) == s
    p = Scenario.parse(
        {"reference": {"motion": "path", "points": [[1, 1]], "times": [3]}}
    ).reference.model_dump(mode="json")
    assert p == {
        "position": [0.55, 0.6],
        "tolerance": 0.05,
        "motion": "path",
        "points": [[1.0, 1.0]],
        "times": [3.0],
    }
    # A Python dump keeps every key (server/params.py rebuilds scenarios from them).
    full = s.reference.model_dump()
    assert full["amplitude"] == 0.05 and full["points"] == []
    assert Scenario.parse({**s.model_dump(), "reference": full}) == s


def test_an_unknown_motion_is_named_with_the_choices() -> None:
    field, value, message = one({"motion": "circle"})
    assert (field, value) == ("reference.motion", "circle")
    assert "'none', 'steps', 'multisine' or 'path'" in message


@pytest.mark.parametrize(
    ("motion", "key", "value", "users"),
    [
        ("path", "jump", [0.1, 0.2], "steps"),
        ("none", "interval", 3.0, "steps"),
        ("steps", "frequencies", [0.1], "multisine"),
        ("multisine", "points", [[1.0, 1.0]], "path"),
        ("steps", "times", [1.0], "path"),
        ("path", "amplitude", 0.2, "multisine"),
    ],
)
def test_a_key_of_another_motion_is_refused_naming_it(
    motion: str, key: str, value: Any, users: str
) -> None:
    own = {
        "none": {},
        "steps": {},
        "multisine": {"frequencies": [0.05]},
        "path": {"points": [[1, 1]], "times": [1.0]},
    }[motion]
    field, got, message = one({"motion": motion, **own, key: value})
    assert (field, got) == (f"reference.{key}", value)
    assert f"not used by motion '{motion}' (only by {users})" in message


def test_a_key_of_another_motion_at_its_default_passes() -> None:
    # A saved scenario spells out defaults (as [driver] does): only a value that differs.
    Scenario.parse(
        {
            "reference": {
                "motion": "path",
                "points": [[1, 1]],
                "times": [1],
                "jump": [0.3, 0.5],
                "moves": 10,
            }
        }
    )


@pytest.mark.parametrize(
    ("key", "value", "field", "message"),
    [
        ("interval", 0, "reference.interval", "must be > 0"),
        ("interval", float("inf"), "reference.interval", "finite"),
        ("jump", [0.5, 0.3], "reference.jump", "min <= max"),
        ("jump", [-0.1, 0.3], "reference.jump[0]", "must be >= 0"),
        ("jump", [0.1, 0.2, 0.3], "reference.jump", "at most 2"),
        ("moves", -1, "reference.moves", "must be >= 0"),
        ("moves", 1_000_001, "reference.moves", "MAX_REFERENCE_MOVES"),
        ("moves", 2.5, "reference.moves", "integer"),
    ],
)
def test_bad_steps_keys_are_named(key: str, value: Any, field: str, message: str) -> None:
    f, got, msg = one({"motion": "steps", key: value})
    assert f == field and message in msg
    assert got == value or got == value[0]


def test_a_multisine_needs_a_frequency() -> None:
    assert one({"motion": "multisine"}) == (
        "reference.frequencies",
        [],
        "motion 'multisine' needs at least one frequency (Hz)",
    )


@pytest.mark.parametrize(
    ("keys", "field", "message"),
    [
        ({"frequencies": [0.1, 0.1]}, "reference.frequencies", "each frequency is listed once"),
        ({"frequencies": [0.1, 0]}, "reference.frequencies[1]", "must be > 0"),
        ({"frequencies": [0.1, 50.0]}, "reference.frequencies[1]", "Nyquist frequency"),
        ({"frequencies": [0.1], "amplitude": 0}, "reference.amplitude", "must be > 0"),
        ({"frequencies": [0.1], "amplitude": [0.1, -1]}, "reference.amplitude[1]", "> 0"),
    ],
)
def test_bad_multisine_keys_are_named(keys: dict[str, Any], field: str, message: str) -> None:
    f, _, msg = one({"motion": "multisine", **keys})
    assert f == field and message in msg


def test_a_multisine_whose_worst_case_leaves_the_field_is_refused_with_the_bound() -> None:
    # position (0.55, 0.60) +- 0.2 x 3 frequencies leaves x >= 0.
    field, value, message = one(
        {"motion": "multisine", "frequencies": [0.1, 0.2, 0.3], "amplitude": 0.2}
    )
    assert (field, value) == ("reference.amplitude", 0.2)
    assert "position +- amplitude x 3 frequencies = [-0.05, 1.15] x [0, 1.2]" in message
    field, value, message = one(
        {"motion": "multisine", "frequencies": [0.1, 0.2, 0.3], "amplitude": [0.2, 0.1]}
    )
    assert (field, value) == ("reference.amplitude", [0.2, 0.1])
    assert "[-0.05, 1.15] x [0.3, 0.9]" in message
    assert "inside the field [0, 3.5] x [0, 2.5]" in message
    # Per axis: the y amplitude alone fits.
    Scenario.parse(
        {
            "reference": {
                "motion": "multisine",
                "frequencies": [0.1, 0.2, 0.3],
                "amplitude": [0.15, 0.2],
            }
        }
    )
    field, value, _ = one(
        {"motion": "multisine", "frequencies": [0.1, 0.2, 0.3], "amplitude": [0.15, 0.21]}
    )
    assert (field, value) == ("reference.amplitude", [0.15, 0.21])


def test_a_path_needs_a_point_and_a_time_per_point() -> None:
    assert one({"motion": "path"})[:2] == ("reference.points", [])
    field, value, message = one({"motion": "path", "points": [[1, 1], [2, 2]], "times": [1.0]})
    assert (field, value) == ("reference.times", [1.0])
    assert "one time per point: expected 2 times (s), got 1" in message


def test_path_times_must_increase_strictly_naming_the_index() -> None:
    field, value, message = one(
        {"motion": "path", "points": [[1, 1], [2, 2], [1, 2]], "times": [1.0, 2.0, 2.0]}
    )
    assert (field, value) == ("reference.times[2]", 2.0)
    assert "increase strictly: reference.times[1] = 2.0" in message
    assert one({"motion": "path", "points": [[1, 1]], "times": [0]})[0] == "reference.times[0]"


def test_a_path_point_outside_the_field_is_named() -> None:
    field, value, message = one(
        {"motion": "path", "points": [[1, 1], [3.6, 2]], "times": [1.0, 2.0]}
    )
    assert (field, value) == ("reference.points[1]", [3.6, 2.0])
    assert "inside the field [0, 3.5] x [0, 2.5]" in message


# -- every message in full, and the bounds at their edges --------------------------------


def test_the_foreign_key_message_says_what_the_motion_takes() -> None:
    assert one({"motion": "steps", "times": [1.0]})[2] == (
        "not used by motion 'steps' (only by path); motion 'steps' takes interval, jump, moves"
    )
    assert one({"interval": 3.0})[2] == (
        "not used by motion 'none' (only by steps); motion 'none' takes no other key"
    )


def test_every_foreign_key_is_named_past_own_and_default_ones() -> None:
    got = problems(
        {
            "motion": "path",
            "points": [[1, 1]],
            "times": [1.0],
            "jump": [0.3, 0.5],  # another motion's, at its default: passes
            "moves": 3,
            "amplitude": 0.2,
        }
    )
    assert [f for f, _, _ in got] == ["reference.moves", "reference.amplitude"]


def test_an_equal_jump_range_is_one_length() -> None:
    Scenario.parse({"reference": {"motion": "steps", "jump": [0.4, 0.4]}})
    assert one({"motion": "steps", "jump": [0.5, 0.3]}) == (
        "reference.jump",
        [0.5, 0.3],
        "[min, max] with min <= max (m)",
    )


def test_repeated_and_too_fast_frequencies_are_named_with_their_values() -> None:
    assert one({"motion": "multisine", "frequencies": [0.1, 0.2, 0.1]}) == (
        "reference.frequencies",
        [0.1, 0.2, 0.1],
        "each frequency is listed once",
    )
    assert one({"motion": "multisine", "frequencies": [0.1, 60.0]}, sim={"dt": 0.01}) == (
        "reference.frequencies[1]",
        60.0,
        "must be below the Nyquist frequency 1 / (2 sim.dt) = 50 Hz",
    )


@pytest.mark.parametrize(
    ("position", "amplitude"),
    [([3.3, 1.25], 0.1), ([0.25, 1.25], 0.1), ([1.75, 2.3], 0.1), ([1.75, 0.25], 0.1)],
)
def test_the_worst_case_is_checked_on_every_side(position: list[float], amplitude: float) -> None:
    field, value, _ = one(
        {
            "motion": "multisine",
            "position": position,
            "frequencies": [0.1, 0.2, 0.3],
            "amplitude": amplitude,
        }
    )
    assert (field, value) == ("reference.amplitude", amplitude)


def test_points_on_the_fields_edges_are_inside() -> None:
    Scenario.parse(
        {
            "reference": {
                "motion": "path",
                "points": [[0, 0], [3.5, 2.5], [0, 2.5], [3.5, 0]],
                "times": [1, 2, 3, 4],
            }
        }
    )
    for bad in ([3.5 + 1e-6, 1.0], [1.0, 2.5 + 1e-6], [-1e-6, 1.0], [1.0, -1e-6]):
        field, _, _ = one({"motion": "path", "points": [[1, 1], bad], "times": [1, 2]})
        assert field == "reference.points[1]"


def test_the_first_pair_of_times_is_checked_too() -> None:
    field, value, message = one({"motion": "path", "points": [[1, 1], [2, 2]], "times": [2, 1]})
    assert (field, value) == ("reference.times[1]", 1.0)
    assert message == "times must increase strictly: reference.times[0] = 2.0"


def test_an_empty_path_says_it_needs_a_point() -> None:
    assert one({"motion": "path"}) == (
        "reference.points",
        [],
        "motion 'path' needs at least one point",
    )


def test_a_long_list_of_times_is_echoed_by_its_count() -> None:
    pts = [[1.0, 1.0]] * 24
    assert one({"motion": "path", "points": pts, "times": list(range(1, 21))})[1] == [
        float(t) for t in range(1, 21)
    ]
    field, value, _ = one({"motion": "path", "points": pts, "times": list(range(1, 22))})
    assert (field, value) == ("reference.times", "21 times")


def test_the_counts_are_limited_naming_the_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    from server import referencechecks

    monkeypatch.setattr(referencechecks, "MAX_FREQUENCIES", 3)
    monkeypatch.setattr(referencechecks, "MAX_REFERENCE_POINTS", 2)
    Scenario.parse({"reference": {"motion": "multisine", "frequencies": [0.1, 0.2, 0.3]}})
    assert one({"motion": "multisine", "frequencies": [0.1, 0.2, 0.3, 0.4]}) == (
        "reference.frequencies",
        "4 frequencies",
        "at most MAX_FREQUENCIES = 3 frequencies",
    )
    Scenario.parse({"reference": {"motion": "path", "points": [[1, 1]] * 2, "times": [1, 2]}})
    assert one({"motion": "path", "points": [[1, 1]] * 3, "times": [1, 2, 3]}) == (
        "reference.points",
        "3 points",
        "at most MAX_REFERENCE_POINTS = 2 points",
    )
