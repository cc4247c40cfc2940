"""Allocation limits (server/limits.py): the budget of what a trial would allocate, checked
directly, and the same constants as the bounds of the model's fields."""

from __future__ import annotations

from server import limits, scenario
from server.limits import MAX_REACTION_TICKS, MAX_SPEED, MAX_TICKS, check_budgets
from server.scenario import Scenario


def _budgets(data: dict[str, object]) -> dict[str, str]:
    s = Scenario.model_validate(data)
    return {p.field: p.message for p in check_budgets(s, s.edge_list())}


def test_the_default_scenario_is_within_every_budget() -> None:
    assert _budgets({}) == {}


def test_each_budget_names_its_limit_just_over_it_and_not_at_it() -> None:
    dt = 0.01
    assert _budgets({"sim": {"dt": dt, "duration": MAX_TICKS * dt}}) == {}
    over = _budgets({"sim": {"dt": dt, "duration": MAX_TICKS * dt * 1.001}})
    assert list(over) == ["sim.duration"] and "MAX_TICKS = 36,000,000" in over["sim.duration"]
    assert _budgets({"operator": {"reaction_delay": MAX_REACTION_TICKS * dt}}) == {}
    over = _budgets({"operator": {"reaction_delay": (MAX_REACTION_TICKS + 1) * dt}})
    assert "MAX_REACTION_TICKS = 1,000,000" in over["operator.reaction_delay"]
    over = _budgets({"sim": {"dt": 1e-6}, "channel": {"delay": 1e6}})
    assert "MAX_DELAY_SLOTS = 10,000,000" in over["channel.delay"], over


def test_the_model_bounds_are_the_named_limits() -> None:
    vmax = Scenario.model_json_schema()["$defs"]["Operator"]["properties"]["vmax"]
    assert vmax["maximum"] == MAX_SPEED and vmax["limit"] == "MAX_SPEED", vmax


def test_server_scenario_re_exports_the_same_limits() -> None:
    for name in [n for n in scenario.__all__ if n.startswith("MAX_")]:
        assert getattr(scenario, name) is getattr(limits, name), name


def _problems(data: dict[str, object]) -> list[tuple[str, object, str]]:
    s = Scenario.model_validate(data)
    return [(p.field, p.value, p.message) for p in check_budgets(s, s.edge_list())]


def test_the_tick_budget_names_duration_dt_ticks_and_the_limit() -> None:
    assert _problems({"sim": {"dt": 0.01, "duration": 360_000}}) == []
    assert _problems({"sim": {"dt": 0.01, "duration": 360_001}}) == [
        (
            "sim.duration",
            360_001.0,
            "360001 s at sim.dt = 0.01 s is 3.6e+07 ticks; the limit is MAX_TICKS = "
            "36,000,000: shorten sim.duration or lengthen sim.dt",
        )
    ]


def test_the_sample_budget_counts_8_plus_4_values_per_robot_at_its_limit_and_one_over() -> None:
    # 23 robots: 8 + 4 x 23 = 100 values a tick; 15e6 ticks x 100 is the limit exactly.
    many = {"robots": {"count": 23}}
    assert _problems({**many, "sim": {"dt": 0.01, "duration": 150_000}}) == []
    assert _problems({"robots": {"count": 24}, "sim": {"dt": 0.01, "duration": 150_000}}) != []
    assert _problems({**many, "sim": {"dt": 0.01, "duration": 150_001}}) == [
        (
            "sim.duration",
            150_001.0,
            "1.5e+07 ticks of 100 sample values each (8 + 4 x robots.count) is 1.5e+09 values; "
            "the limit is MAX_SAMPLE_VALUES = 1,500,000,000: shorten sim.duration or lengthen "
            "sim.dt",
        )
    ]


def test_a_trial_over_the_tick_budget_is_not_also_reported_over_the_sample_budget() -> None:
    over = _problems({"robots": {"count": 23}, "sim": {"dt": 0.01, "duration": 400_000}})
    assert [(f, v) for f, v, _ in over] == [("sim.duration", 400_000.0)]
    assert "MAX_TICKS" in over[0][2] and "MAX_SAMPLE_VALUES" not in over[0][2]


def test_the_delay_budget_is_rounded_ticks_of_the_longest_delay_times_the_half_edges() -> None:
    # 4 robots in a ring: 4 edges, 8 half-edges; 1,250,000 ticks x 8 is the limit exactly.
    ring = {"robots": {"count": 4}}
    assert _problems({**ring, "channel": {"delay": 12_500.0}}) == []
    assert _problems({**ring, "channel": {"delay": 12_500.004}}) == []  # rounds to 1,250,000
    message = (
        "a delay of 12500 s at sim.dt = 0.01 s needs 10,000,008 delay-line slots "
        "(1,250,001 ticks x 8 half-edges); the limit is MAX_DELAY_SLOTS = 10,000,000"
    )
    assert _problems({**ring, "channel": {"delay": 12_500.006}}) == [
        ("channel.delay", 12_500.006, message)
    ]
    for kind in ("delayed", "scattering"):
        delays = [1.0, 12_500.01, 2.0, 3.0]
        assert _problems({**ring, "channel": {"kind": kind, "delay": delays}}) == [
            ("channel.delay", delays, message)
        ]


def test_no_delay_budget_without_delay_lines_or_before_the_delays_match_the_edges() -> None:
    ring = {"robots": {"count": 4}}
    assert _problems({**ring, "channel": {"kind": "direct", "delay": 12_500.01}}) == []
    # three delays for four edges: the cross-field checks refuse that, not the budget
    assert _problems({**ring, "channel": {"delay": [1.0, 12_500.01, 2.0]}}) == []
    assert _problems({"robots": {"count": 1}, "channel": {"delay": 12_500.01}}) == []


def test_a_delay_too_long_to_round_is_counted_in_floats() -> None:
    ring = {"robots": {"count": 4}, "sim": {"dt": 1.0, "duration": 1.0}}
    assert _problems({**ring, "channel": {"delay": 2.0**61}}) == [
        (
            "channel.delay",
            2.0**61,
            "a delay of 2.30584e+18 s at sim.dt = 1 s needs 18,446,744,073,709,551,616 "
            "delay-line slots (2,305,843,009,213,693,952 ticks x 8 half-edges); the limit is "
            "MAX_DELAY_SLOTS = 10,000,000",
        )
    ]
    assert _problems({**ring, "channel": {"delay": 2.0**62}}) == [
        (
            "channel.delay",
            2.0**62,
            "a delay of 4.61169e+18 s at sim.dt = 1 s needs 3.69e+19 delay-line slots "
            "(4.61e+18 ticks x 8 half-edges); the limit is MAX_DELAY_SLOTS = 10,000,000",
        )
    ]


def test_the_reaction_budget_names_delay_dt_ticks_and_the_limit() -> None:
    assert _problems({"operator": {"reaction_delay": 10_000.01}}) == [
        (
            "operator.reaction_delay",
            10_000.01,
            "10000 s at sim.dt = 0.01 s is 1e+06 ticks to remember; the limit is "
            "MAX_REACTION_TICKS = 1,000,000",
        )
    ]


def test_every_budget_over_at_once_is_reported_at_once_in_order() -> None:
    over = _problems(
        {
            "sim": {"dt": 0.01, "duration": 360_001},
            "channel": {"delay": 1e6},
            "operator": {"reaction_delay": 1e5},
        }
    )
    assert [f for f, _, _ in over] == ["sim.duration", "channel.delay", "operator.reaction_delay"]
