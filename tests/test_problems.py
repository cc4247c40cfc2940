"""Problems (server/problems.py): one problem per field, as a 422 body, and pydantic's errors
translated against the model they came from."""

from __future__ import annotations

import sys

import pytest
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from server import problems, scenario
from server.errors import Invalid
from server.problems import Problem, ScenarioError, problems_from_pydantic


class _Inner(BaseModel):
    model_config = ConfigDict(extra="forbid")
    speed: float = Field(1.0, le=5.0, json_schema_extra={"limit": "MAX_TEST"})
    rate: float = 1.0


class _Root(BaseModel):
    model_config = ConfigDict(extra="forbid")
    inner: _Inner = _Inner()


def test_pydantic_errors_are_read_against_the_root_model_given() -> None:
    with pytest.raises(ValidationError) as info:
        _Root.model_validate({"inner": {"speed": 6.0, "sped": 1}})
    found = {p.field: p for p in problems_from_pydantic(info.value, _Root)}
    assert found["inner.speed"].message == "must be <= 5.0 (the limit MAX_TEST)"
    assert found["inner.sped"].message == "unknown key in inner; allowed: rate, speed"


def test_a_problem_as_a_422_body_keeps_non_finite_values_as_text() -> None:
    p = Problem("channel.delay", [float("inf"), 0.5], "must be a finite number")
    assert p.as_dict() == {
        "field": "channel.delay",
        "value": ["inf", 0.5],
        "message": "must be a finite number",
    }
    err = ScenarioError("a.toml", [p])
    assert isinstance(err, Invalid) and err.status == 422
    assert err.detail() == [p.as_dict()]
    assert str(err).startswith("a.toml: 1 problem(s)\n  - channel.delay: must be a finite")


def test_server_scenario_re_exports_the_same_classes() -> None:
    assert scenario.Problem is problems.Problem
    assert scenario.ScenarioError is problems.ScenarioError
    assert scenario.ECHO_DEPTH == problems.ECHO_DEPTH
    for name in scenario.__all__:
        assert hasattr(scenario, name), name


def _stack_depth() -> int:
    frame, depth = sys._getframe(), 0
    while frame is not None:
        frame, depth = frame.f_back, depth + 1
    return depth


def test_a_scenario_parsed_with_no_stack_left_is_a_too_deep_problem_naming_its_source() -> None:
    # Whichever frame runs out first, parse gives a RecursionError from before its guard, a
    # ScenarioError (the document too deep to validate), or the scenario: never anything else.
    seen: list[object] = []
    limit = sys.getrecursionlimit()
    for headroom in range(1, 120):
        try:
            sys.setrecursionlimit(_stack_depth() + headroom)
        except RecursionError:  # below the depth already in use
            continue
        try:
            scenario.Scenario.parse({}, source="deep.toml")
            seen.append("parsed")
        except ScenarioError as exc:
            seen.append((exc.source, exc.problems))
        except RecursionError:
            seen.append("recursion")
        finally:
            sys.setrecursionlimit(limit)
    assert ("deep.toml", [problems.too_deep("scenario")]) in seen, seen
    assert seen[-1] == "parsed"
    assert set(map(str, seen)) <= {
        "parsed",
        "recursion",
        str(("deep.toml", [problems.too_deep("scenario")])),
    }


def test_too_deep_names_the_field_and_no_value() -> None:
    assert problems.too_deep("toml") == Problem(
        "toml", None, "nested too deeply to read (a scenario is a few tables deep)"
    )
