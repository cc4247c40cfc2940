"""Raw scenario documents (server/overrides.py): TOML text to a dict, ``--set`` overrides."""

from __future__ import annotations

import pytest

from server.overrides import apply_overrides, parse_override, read_toml
from server.scenario import ScenarioError


def test_read_toml_gives_the_document_and_refuses_what_is_not_toml() -> None:
    assert read_toml("[sim]\ndt = 0.02\n") == {"sim": {"dt": 0.02}}
    with pytest.raises(ScenarioError) as info:
        read_toml("[sim]\ndt = = 1\n", source="a.toml")
    assert info.value.source == "a.toml" and info.value.problems[0].field == "toml"
    assert "not valid TOML" in info.value.problems[0].message


def test_an_override_is_read_as_toml_else_as_a_bare_string() -> None:
    assert parse_override("channel.delay=1.0") == ("channel.delay", 1.0)
    assert parse_override(" reference.position = [1, 2] ") == ("reference.position", [1, 2])
    assert parse_override("channel.kind=delayed") == ("channel.kind", "delayed")
    with pytest.raises(ScenarioError) as info:
        parse_override("channel.delay")
    assert "expected key=value" in str(info.value)


def test_apply_overrides_copies_and_leaves_its_input_alone() -> None:
    data = {"sim": {"dt": 0.01}, "robots": {"initial": [[1.0, 1.0]]}}
    out = apply_overrides(data, ["sim.dt=0.02", "channel.delay=1"])
    assert out == {
        "sim": {"dt": 0.02},
        "robots": {"initial": [[1.0, 1.0]]},
        "channel": {"delay": 1},
    }
    assert data == {"sim": {"dt": 0.01}, "robots": {"initial": [[1.0, 1.0]]}}
    out["robots"]["initial"][0][0] = 9.0
    assert data["robots"]["initial"] == [[1.0, 1.0]]
    assert apply_overrides(data, {"sim.dt": 0.02, "channel.delay": 1}) == apply_overrides(
        data, ["sim.dt=0.02", "channel.delay=1"]
    )


def test_an_override_through_a_value_names_the_part_that_is_not_a_table() -> None:
    with pytest.raises(ScenarioError) as info:
        apply_overrides({"sim": {"dt": 0.01}}, ["sim.dt.x=1"])
    p = info.value.problems[0]
    assert (p.field, p.value) == ("sim.dt.x", 1) and "'dt' is not a table" in p.message


def test_the_sources_default_to_scenario_for_a_file_and_to_set_for_an_override() -> None:
    with pytest.raises(ScenarioError) as info:
        read_toml("dt = = 1\n")
    assert info.value.source == "scenario"
    with pytest.raises(ScenarioError) as info:
        apply_overrides({"sim": {"dt": 0.01}}, {"sim.dt.x": 1})
    assert info.value.source == "--set"


def test_a_document_too_deep_to_read_is_a_scenario_error_naming_where() -> None:
    deep = 100_000
    with pytest.raises(ScenarioError) as info:
        read_toml("v = " + "[" * deep + "]" * deep, source="deep.toml")
    assert info.value.source == "deep.toml"
    assert [(p.field, p.value) for p in info.value.problems] == [("toml", None)]
    assert "nested too deeply" in info.value.problems[0].message
    nested: list[object] = []
    for _ in range(deep):
        nested = [nested]
    with pytest.raises(ScenarioError) as info:
        apply_overrides({"robots": {"initial": nested}}, [], source="api")
    assert info.value.source == "api"
    assert [(p.field, p.value) for p in info.value.problems] == [("scenario", None)]
    assert "nested too deeply" in info.value.problems[0].message


def test_an_override_sets_the_last_part_of_its_key_at_any_depth() -> None:
    assert apply_overrides({}, ["name=x"]) == {"name": "x"}
    assert apply_overrides({"a": {"b": {"d": 2}}}, ["a.b.c=1"]) == {"a": {"b": {"c": 1, "d": 2}}}
