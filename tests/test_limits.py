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
