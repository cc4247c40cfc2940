"""Problems (server/problems.py): one problem per field, as a 422 body, and pydantic's errors
translated against the model they came from."""

from __future__ import annotations

import sys
from typing import Annotated

import pytest
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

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


def _same(value: float) -> float:
    return value


class _Mid(BaseModel):
    model_config = ConfigDict(extra="forbid")
    inner: _Inner = _Inner()


Limited = Annotated[float, Field(le=5.0, json_schema_extra={"limit": "MAX_A"})]
Other = Annotated[float, Field(le=5.0, json_schema_extra={"limit": "MAX_B"})]


class _Wide(BaseModel):
    model_config = ConfigDict(extra="forbid")
    a: float | list[float] = 0.0
    b: int | list[int] = 0
    c: Annotated[float, AfterValidator(_same)] | list[float] = 0.0
    below: float = Field(1.0, lt=5.0)
    positive: float = Field(1.0, gt=0, le=5.0, json_schema_extra={"limit": "MAX_TEST"})
    either: Limited | list[Other] = 0.0
    mids: list[_Mid] = []
    seven: list[list[list[list[list[list[list[Limited]]]]]]] = []
    eight: list[list[list[list[list[list[list[list[Limited]]]]]]]] = []
    data: int = 0


def _found(data: dict[str, object]) -> dict[str, Problem]:
    with pytest.raises(ValidationError) as info:
        _Wide.model_validate(data)
    return {p.field: p for p in problems_from_pydantic(info.value, _Wide)}


def test_the_union_member_pydantic_puts_in_the_path_is_left_out_of_the_field() -> None:
    assert list(_found({"a": "x", "b": "x", "c": "x"})) == ["a", "b", "c"]


def test_each_bound_is_named_with_its_symbol_and_only_its_own_limit() -> None:
    found = _found({"below": 6.0, "positive": 0.0, "either": 6.0})
    assert found["below"].message == "must be < 5.0"
    assert found["positive"].message == "must be > 0.0"  # the limit is the other bound
    assert found["either"].message == "must be <= 5.0 (the limit MAX_A, MAX_B)"


def test_a_path_through_a_list_of_tables_is_read_against_the_table_inside() -> None:
    found = _found({"mids": [{"inner": {"sped": 1, "speed": 6.0}}]})
    assert (
        found["mids[0].inner.sped"].message == "unknown key in mids[0].inner; allowed: rate, speed"
    )
    assert found["mids[0].inner.speed"].message == "must be <= 5.0 (the limit MAX_TEST)"


def test_a_limit_is_found_through_at_most_eight_levels_of_annotation() -> None:
    deep7: object = [6.0]
    for _ in range(6):
        deep7 = [deep7]
    found = _found({"seven": deep7, "eight": [deep7]})
    assert found["seven[0][0][0][0][0][0][0]"].message == "must be <= 5.0 (the limit MAX_A)"
    assert found["eight[0][0][0][0][0][0][0][0]"].message == "must be <= 5.0"


def test_a_document_that_is_not_a_table_is_a_problem_of_the_whole_scenario() -> None:
    with pytest.raises(ValidationError) as info:
        _Wide.model_validate("x")
    (p,) = problems_from_pydantic(info.value, _Wide)
    assert (p.field, p.value) == ("scenario", "x") and "dictionary" in p.message


def test_a_value_that_arrived_is_echoed_eight_levels_deep() -> None:
    nested: object = {"k": [1, [2]]}
    for _ in range(problems.ECHO_DEPTH):
        nested = [nested]
    (p,) = _found({"data": nested}).values()
    echoed: object = "..."
    for _ in range(problems.ECHO_DEPTH):
        echoed = [echoed]
    assert p.value == echoed
    (p,) = _found({"data": [0, {"k": [1, [2, [3]]]}]}).values()
    assert p.value == [0, {"k": [1, [2, [3]]]}]
    shallow: object = [0, {"k": [1, [2, [3, [4, [5, [6, [7]]]]]]]}]
    (p,) = _found({"data": shallow}).values()
    assert p.value == [0, {"k": [1, [2, [3, [4, [5, [6, "..."]]]]]]}]


def test_a_value_no_json_can_hold_is_its_repr_in_the_422_body() -> None:
    assert Problem("x", {1, 2}, "m").as_dict()["value"] == "{1, 2}"
    assert Problem("x", None, "m").as_dict()["value"] is None
    assert Problem("x", (True, 2, "s"), "m").as_dict()["value"] == [True, 2, "s"]
