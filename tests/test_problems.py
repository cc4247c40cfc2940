"""Problems (server/problems.py): one problem per field, as a 422 body, and pydantic's errors
translated against the model they came from."""

from __future__ import annotations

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
