"""Study files (server/study.py): the model, every problem at once naming its field."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.errors import NotFound
from server.library import Library
from server.scenario import Scenario, ScenarioError
from server.study import (
    MAX_CONDITIONS,
    MAX_ITEMS,
    MAX_QUESTIONNAIRES,
    MAX_STUDY_TEXT,
    RESERVED_NAMES,
    Condition,
    Study,
    StudyError,
    load_study,
)

ROOT = Path(__file__).resolve().parent.parent
SOME = settings(max_examples=40, deadline=None, derandomize=True, database=None)

GOOD: dict[str, Any] = {
    "name": "mine",
    "title": "Mine",
    "consent": "Agree?",
    "instructions": ["Drag."],
    "conditions": [
        {"name": "no-delay", "scenario": "paper-no-delay"},
        {"name": "delay", "scenario": "paper-delay", "overrides": {"sim.duration": 300}},
    ],
    "design": {"order": "latin-square", "practice": "no-delay", "seed": 1},
    "questionnaires": [{"after": "trial", "nasa_tlx": True}],
}


@pytest.fixture
def scenarios(tmp_path: Path) -> Library:
    return Library(ROOT / "scenarios", tmp_path / "user")


def problems(doc: Any, scenarios: Library) -> dict[str, str]:
    """field -> message of every problem of a document that must not load."""
    with pytest.raises(StudyError) as info:
        load_study(doc, "test", scenarios.load)
    err = info.value
    assert err.status == 422 and isinstance(err, ScenarioError) and err.source == "test"
    assert err.detail() == [p.as_dict() for p in err.problems]
    out = {p.field: p.message for p in err.problems}
    assert len(out) == len(err.problems)
    return out


def values(doc: Any, scenarios: Library) -> dict[str, Any]:
    """field -> the value that arrived, of every problem of a document that must not load."""
    with pytest.raises(StudyError) as info:
        load_study(doc, "test", scenarios.load)
    return {p.field: p.value for p in info.value.problems}


def with_(**changes: Any) -> dict[str, Any]:
    doc = copy.deepcopy(GOOD)
    for key, value in changes.items():
        node = doc
        *path, last = key.split("__")
        for part in path:
            node = node[int(part)] if isinstance(node, list) else node[part]
        if value is ...:
            del node[last]
        else:
            node[last] = value
    return doc


# -- what loads --------------------------------------------------------------------------------


def test_the_shipped_paper_replication_loads_as_the_issue_asks(scenarios: Library) -> None:
    path = ROOT / "studies" / "paper-replication.toml"
    s = load_study(path.read_text(encoding="utf-8"), str(path), scenarios.load)
    assert s.name == "paper-replication" and s.title and s.consent.strip()
    assert [(c.name, c.scenario) for c in s.conditions] == [
        ("no-delay", "paper-no-delay"),
        ("delay", "paper-delay"),
    ]
    assert s.design.order == "latin-square" and s.design.assignment == "balanced"
    practice = s.practice_condition()
    assert practice is not None and practice.scenario == "paper-no-delay"
    [q] = s.questionnaires
    assert (q.after, q.nasa_tlx, q.weighted) == ("trial", True, False)
    for c in s.conditions:  # the paper's scenarios, unchanged
        scenario, overrides = s.scenario_for(c, scenarios.load)
        assert overrides == {} and scenario == scenarios.load(c.scenario)
        assert c.operator is not None


def test_the_issues_example_loads_with_its_defaults(scenarios: Library) -> None:
    s = load_study(GOOD, "test", scenarios.load)
    assert s.description == "" and s.design.repetitions == 1
    assert s.design.stale_after == 3600.0 and s.design.assignment == "balanced"
    assert s.questionnaires[0].name == "q1" and s.questionnaires[0].items == []
    assert s.conditions[0].overrides == {} and s.conditions[0].operator is None
    minimal = {k: GOOD[k] for k in ("name", "title", "consent", "conditions")}
    m = load_study(minimal, "test", scenarios.load)
    assert m.instructions == [] and m.questionnaires == [] and m.design.order == "fixed"
    assert m.design.practice is None and m.practice_condition() is None and m.design.seed == 0


def test_questionnaires_without_a_name_are_named_by_position(scenarios: Library) -> None:
    qs = [
        {"nasa_tlx": True},
        {"name": "mine", "items": [{"kind": "text", "name": "c", "label": "c?"}]},
        {"after": "study", "items": [{"kind": "text", "name": "d", "label": "d?"}]},
    ]
    s = load_study(with_(questionnaires=qs), "test", scenarios.load)
    assert [q.name for q in s.questionnaires] == ["q1", "mine", "q3"]


def test_a_condition_runs_its_scenario_with_its_overrides(scenarios: Library) -> None:
    s = load_study(GOOD, "test", scenarios.load)
    scenario, overrides = s.scenario_for(s.condition("delay"), scenarios.load)
    assert overrides == {"sim.duration": 300}
    assert scenario.sim.duration == 300.0
    assert scenario == scenarios.load("paper-delay", {"sim.duration": 300})


def test_condition_and_practice_by_name(scenarios: Library) -> None:
    s = load_study(GOOD, "test", scenarios.load)
    assert s.condition("delay") is s.conditions[1]
    assert s.practice_condition() is s.conditions[0]
    with pytest.raises(NotFound) as info:
        s.condition("Delay")
    assert str(info.value) == (
        "study 'mine' has no condition 'Delay'; its conditions: no-delay, delay"
    )
    inline = {"name": "warm-up", "scenario": "paper-no-delay", "overrides": {"sim.duration": 60}}
    s2 = load_study(with_(design__practice=inline), "test", scenarios.load)
    assert s2.practice_condition() == Condition.model_validate(inline)
    assert s2.condition("warm-up") == s2.practice_condition()


def test_toml_text_loads_like_its_document(scenarios: Library) -> None:
    text = """
name = "mine"
title = "Mine"
consent = "Agree?"
instructions = ["Drag."]

[[conditions]]
name = "no-delay"
scenario = "paper-no-delay"

[[conditions]]
name = "delay"
scenario = "paper-delay"
overrides = { "sim.duration" = 300 }

[design]
order = "latin-square"
practice = "no-delay"
seed = 1

[[questionnaires]]
after = "trial"
nasa_tlx = true
"""
    assert load_study(text, "t.toml", scenarios.load) == load_study(GOOD, "t", scenarios.load)


def test_a_study_round_trips_through_toml_and_json(scenarios: Library) -> None:
    doc = with_(
        design__practice={"name": "p", "scenario": "paper-delay", "operator": "none"},
        questionnaires=[
            {"name": "t", "nasa_tlx": True, "weighted": True},
            {
                "name": "end",
                "after": "study",
                "items": [
                    {"kind": "likert", "name": "ease", "label": "Easy?", "anchors": ["no", "yes"]},
                    {"kind": "text", "name": "notes", "label": 'Notes\n"quoted"'},
                ],
            },
        ],
    )
    s = load_study(doc, "test", scenarios.load)
    assert load_study(s.to_toml(), "again", scenarios.load) == s
    dumped = json.loads(json.dumps(s.model_dump(mode="json")))
    assert Study.model_validate(dumped) == s
    assert load_study(dumped, "json", scenarios.load) == s


text_ = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=30)


@given(
    st.text(alphabet="abc-xyz019", min_size=1, max_size=10).filter(lambda s: s[0] != "-"),
    text_.filter(str.strip),
    st.lists(text_.filter(str.strip), max_size=3),
    st.sampled_from(["fixed", "latin-square", "random"]),
    st.integers(1, 20),
    st.integers(0, 2**53 - 1),
    st.floats(1e-3, 1e9),
    st.dictionaries(st.sampled_from(["sim.duration", "reference.tolerance"]), st.floats(0.01, 1.0)),
)
@SOME
def test_any_valid_study_round_trips_through_toml(
    name: str,
    title: str,
    pages: list[str],
    order: str,
    repetitions: int,
    seed: int,
    stale: float,
    overrides: dict[str, float],
) -> None:
    lib = Library(ROOT / "scenarios", ROOT / "no-such-folder")
    doc = {
        "name": name,
        "title": title,
        "consent": title,
        "instructions": pages,
        "conditions": [
            {"name": "a", "scenario": "paper-no-delay", "overrides": overrides},
            {"name": "b", "scenario": "paper-delay"},
        ],
        "design": {
            "order": order,
            "repetitions": repetitions,
            "seed": seed,
            "stale_after": stale,
            "practice": "b",
        },
        "questionnaires": [{"nasa_tlx": True}],
    }
    s = load_study(doc, "h", lib.load)
    assert load_study(s.to_toml(), "h", lib.load) == s
    assert Study.model_validate(s.model_dump(mode="json")) == s


# -- what does not load, each problem at once and named --------------------------------------


def test_every_problem_is_named_at_once(scenarios: Library) -> None:
    doc = with_(
        conditions=[
            {"name": "a", "scenario": "paper-no-delay", "overrides": {"sim.duration": -1}},
            {"name": "b", "scenario": "no-such-scenario"},
            {"name": "A", "scenario": "paper-delay", "operator": "proportional:gain=-1"},
        ],
        design__practice="missing",
        questionnaires=[
            {
                "items": [
                    {"kind": "likert", "name": "ease", "label": "Easy?"},
                    {"kind": "text", "name": "notes", "label": "Notes?"},
                    {"kind": "text", "name": "Ease", "label": "Again?"},
                ]
            }
        ],
        consent="  ",
    )
    got = problems(doc, scenarios)
    assert got == {
        "consent": "must not be empty",
        "conditions[0].overrides.sim.duration": "must be > 0.0",
        "conditions[1].scenario": "no scenario of that name",
        "conditions[2].operator": got["conditions[2].operator"],
        "conditions[2].name": "repeats conditions[0].name 'a' (condition names are unique, "
        "compared without case)",
        "design.practice": "must name a condition (a, b, A) or be an inline condition table",
        "questionnaires[0].items[2].name": "repeats questionnaires[0].items[0].name (item names "
        "are unique in a study, compared without case)",
    }
    assert got["conditions[2].operator"].startswith("not a valid operator model: operator.gain")
    got = problems(with_(conditions__0__operator=" "), scenarios)
    assert got == {"conditions[0].operator": "must not be empty"}


def test_field_errors_are_named_with_what_is_allowed(scenarios: Library) -> None:
    got = problems(
        with_(
            design__order="square",
            design__repetitions=21,
            design__seed=-1,
            design__stale_after=0,
            design__assignment="random",
            design__colour="red",
            conditions__0__overrides="sim.duration=3",
            questionnaires__0__after="each",
        ),
        scenarios,
    )
    assert got["design.order"] == "must be one of 'fixed', 'latin-square' or 'random'"
    assert got["design.repetitions"] == "must be <= 20 (the limit MAX_REPETITIONS)"
    assert got["design.seed"] == "must be >= 0 (the limit MAX_SEED)"
    assert got["design.stale_after"] == "must be > 0.0"
    assert got["design.assignment"] == "must be one of 'balanced'"
    assert got["design.colour"].startswith("unknown key in design; allowed: assignment, order")
    assert "valid dictionary" in got["conditions[0].overrides"]
    assert got["questionnaires[0].after"] == "must be one of 'trial' or 'study'"
    assert len(got) == 8


def test_missing_keys_are_named(scenarios: Library) -> None:
    got = problems({"conditions": [{"name": "x"}], "questionnaires": [{"items": [{}]}]}, scenarios)
    assert set(got) == {
        "name",
        "title",
        "consent",
        "conditions[0].scenario",
        "questionnaires[0].items[0].kind",
        "questionnaires[0].items[0].name",
        "questionnaires[0].items[0].label",
    }
    assert set(got.values()) == {"Field required"}


def test_an_unknown_key_at_the_top_names_the_allowed_ones(scenarios: Library) -> None:
    got = problems(with_(colour="red"), scenarios)
    assert got == {
        "colour": "unknown key in the top level; allowed: conditions, consent, description, "
        "design, instructions, name, questionnaires, title"
    }


def test_names_and_texts(scenarios: Library) -> None:
    got = problems(
        with_(
            name="bad name",
            title="",
            description="x" * (MAX_STUDY_TEXT + 1),
            instructions=["ok", " \n"],
            conditions__0__name="-x",
        ),
        scenarios,
    )
    assert got == {
        "name": "a study name is 1-64 letters, digits, '_', '-' or '.', starting with a letter "
        "or digit",
        "title": "must not be empty",
        "description": "at most 100000 characters (the limit MAX_STUDY_TEXT)",
        "instructions[1]": "must not be empty",
        "conditions[0].name": "a condition name is 1-64 letters, digits, '_', '-' or '.', "
        "starting with a letter or digit",
        "design.practice": "must name a condition (-x, delay) or be an inline condition table",
    }
    assert load_study(with_(description="", consent="x" * MAX_STUDY_TEXT), "t", scenarios.load)


def test_counts_over_their_limits_name_them(scenarios: Library) -> None:
    many = [{"name": f"c{i}", "scenario": "paper-delay"} for i in range(MAX_CONDITIONS + 1)]
    item = {"kind": "text", "label": "?"}
    qs = [{"items": [{**item, "name": f"i{j}"} for j in range(MAX_ITEMS + 1)]}] + [
        {"items": [{**item, "name": f"x{j}"}]} for j in range(MAX_QUESTIONNAIRES)
    ]
    got = problems(with_(conditions=many, questionnaires=qs, design__practice=...), scenarios)
    assert got == {
        "conditions": "at most 16 conditions (the limit MAX_CONDITIONS)",
        "questionnaires": "at most 20 questionnaires (the limit MAX_QUESTIONNAIRES)",
        "questionnaires[0].items": "at most 100 items (the limit MAX_ITEMS)",
    }
    full = {"items": [{**item, "name": f"i{j}"} for j in range(MAX_ITEMS)]}
    ok = with_(
        conditions=many[:MAX_CONDITIONS],
        questionnaires=[full, *qs[2:]],
        design__practice=...,
    )
    assert len(load_study(ok, "t", scenarios.load).conditions) == MAX_CONDITIONS


def test_a_study_needs_a_condition(scenarios: Library) -> None:
    got = problems(with_(conditions=[], design__practice=...), scenarios)
    assert got == {"conditions": "a study needs at least one condition"}


def test_a_scenario_that_does_not_validate_is_named_at_the_condition(
    scenarios: Library, tmp_path: Path
) -> None:
    user = tmp_path / "user"
    user.mkdir()
    (user / "broken.toml").write_text("[sim]\ndt = -1\n", encoding="utf-8")
    (user / "unreadable.toml").write_text("[sim\n", encoding="utf-8")
    got = problems(
        with_(
            conditions=[
                {"name": "a", "scenario": "broken"},
                {"name": "b", "scenario": "unreadable"},
            ],
            design__practice=...,
        ),
        scenarios,
    )
    assert got["conditions[0].scenario"] == (
        "the scenario does not validate: sim.dt: must be > 0.0 (got -1)"
    )
    assert got["conditions[1].scenario"].startswith("the scenario does not validate: toml: ")


def test_a_lookup_that_answers_not_found_is_no_scenario(scenarios: Library) -> None:
    def lookup(name: str) -> Scenario:
        raise NotFound(name)

    with pytest.raises(StudyError) as info:
        load_study(with_(design__practice=...), "t", lookup)
    assert {p.field for p in info.value.problems} == {
        "conditions[0].scenario",
        "conditions[1].scenario",
    }


def test_overrides_are_validated_as_the_scenarios_own(scenarios: Library) -> None:
    got = problems(
        with_(
            conditions__0__overrides={"sim.colour": 1, "robots.count": 3},
            conditions__1__overrides={"sim.duration.x": 1},
        ),
        scenarios,
    )
    assert got["conditions[0].overrides.sim.colour"].startswith("unknown key in sim; allowed: ")
    assert got["conditions[1].overrides.sim.duration.x"] == (
        "'duration' is not a table, cannot set 'sim.duration.x'"
    )
    assert len(got) == 2  # the field checks failed: robots.count = 3 is not cross-checked


def test_an_override_that_breaks_a_cross_check_names_it(scenarios: Library) -> None:
    got = problems(with_(conditions__0__overrides={"robots.count": 2}), scenarios)
    assert got["conditions[0].overrides.robots.accessible[0]"] == (
        "robot ids must be between 1 and 2"
    )
    assert got["conditions[0].overrides.graph.edges[1]"].startswith("robot ids must be between")
    assert all(f.startswith("conditions[0].overrides.") for f in got)


def test_an_inline_practice_is_checked_as_a_condition(scenarios: Library) -> None:
    got = problems(
        with_(design__practice={"name": "delay", "scenario": "nope", "overrides": {"x": 1}}),
        scenarios,
    )
    assert got == {
        "design.practice.scenario": "no scenario of that name",
        "design.practice.name": "an inline practice takes a name apart from the conditions' "
        '(or give the condition\'s name alone: practice = "NAME")',
    }
    got = problems(with_(design__practice={"scenario": "paper-delay", "colour": 1}), scenarios)
    assert got == {
        "design.practice.name": "Field required",
        "design.practice.colour": "unknown key in design.practice; allowed: name, operator, "
        "overrides, scenario",
    }
    got = problems(
        with_(
            design__practice={"name": "p", "scenario": "paper-delay", "overrides": {"sim.dt": 0}}
        ),
        scenarios,
    )
    assert got == {"design.practice.overrides.sim.dt": "must be > 0.0"}


@pytest.mark.parametrize("bad", [3, ["no-delay"], True])
def test_a_practice_is_a_name_or_a_table(scenarios: Library, bad: Any) -> None:
    got = problems(with_(design__practice=bad, design__order="x"), scenarios)
    assert got["design.practice"] == "must be a condition's name or an inline condition table"
    assert "design.order" in got  # and the rest of the file is still checked


def test_questionnaire_rules(scenarios: Library) -> None:
    text = {"kind": "text", "name": "c", "label": "c?"}
    got = problems(
        with_(
            questionnaires=[
                {"nasa_tlx": True, "weighted": True},
                {"name": "q1", "nasa_tlx": True},
                {"name": "w", "weighted": True, "items": [{**text, "name": "w"}]},
                {"name": "empty"},
                {"name": "TLX-weights", "items": [{**text, "name": "t"}]},
                {"name": "bad name!", "items": [text]},
            ]
        ),
        scenarios,
    )
    assert got == {
        "questionnaires[1].name": "repeats questionnaires[0].name",
        "questionnaires[1].nasa_tlx": "questionnaires[0] has the NASA-TLX already: one per "
        "study (its items become the tlx_* columns)",
        "questionnaires[2].weighted": "the weighted TLX needs nasa_tlx = true",
        "questionnaires[3]": "an empty questionnaire: set nasa_tlx = true or add items",
        "questionnaires[4].name": "'tlx-weights' is the weighted TLX's comparisons step: choose "
        "another",
        "questionnaires[5].name": "a questionnaire name is 1-64 letters, digits, '_', '-' or "
        "'.', starting with a letter or digit",
    }


@pytest.mark.parametrize(
    "name",
    ["mental", "Frustration", "tlx_raw", "TLX_x", "arrival_time", "path_length_2", "contacts_x"],
)
def test_an_item_cannot_take_a_tlx_or_column_name(scenarios: Library, name: str) -> None:
    item = {"kind": "likert", "name": name, "label": "?"}
    got = problems(with_(questionnaires=[{"items": [item]}]), scenarios)
    assert got["questionnaires[0].items[0].name"].startswith(
        "a TLX item or a trials.csv column takes that name (reserved: mental, physical"
    )
    assert got["questionnaires[0].items[0].name"].endswith(
        ", contacts, s0 and names starting with tlx_, path_length_, contacts_)"
    )


def test_every_reserved_name_is_refused_and_its_neighbours_taken(scenarios: Library) -> None:
    items = [{"kind": "text", "name": n, "label": "?"} for n in RESERVED_NAMES]
    got = problems(with_(questionnaires=[{"items": items}]), scenarios)
    assert len(got) == len(RESERVED_NAMES)
    near = [{"kind": "text", "name": f"{n}2", "label": "?"} for n in RESERVED_NAMES]
    near += [{"kind": "text", "name": n, "label": "?"} for n in ("tlx", "path_length", "my_tlx_")]
    near = [i for i in near if i["name"] not in ("path_length", "s02")]
    assert load_study(with_(questionnaires=[{"items": near}]), "t", scenarios.load)


def test_item_rules(scenarios: Library) -> None:
    got = problems(
        with_(
            questionnaires=[
                {
                    "items": [
                        {"kind": "text", "name": "a-b", "label": "?"},
                        {"kind": "text", "name": "c", "label": " ", "points": 5},
                        {"kind": "text", "name": "d", "label": "?", "anchors": ["x", "y"]},
                        {"kind": "likert", "name": "e", "label": "?", "points": 1},
                        {"kind": "likert", "name": "f", "label": "?", "points": 12},
                        {"kind": "radio", "name": "g", "label": "?"},
                        {"kind": "text", "name": "_h", "label": "?"},
                        {"kind": "text", "name": "h" * 65, "label": "?"},
                    ]
                }
            ]
        ),
        scenarios,
    )
    rule = "an item name is an identifier: a letter, then up to 63 letters, digits or '_'"
    assert got == {
        "questionnaires[0].items[3].points": "must be >= 2 (the limit MAX_POINTS)",
        "questionnaires[0].items[4].points": "must be <= 11 (the limit MAX_POINTS)",
        "questionnaires[0].items[5].kind": "must be one of 'likert' or 'text'",
    }
    fixed = with_(
        questionnaires=[
            {
                "items": [
                    {"kind": "text", "name": "a-b", "label": "?"},
                    {"kind": "text", "name": "c", "label": " ", "points": 5},
                    {"kind": "text", "name": "d", "label": "?", "anchors": ["x", "y"]},
                    {"kind": "text", "name": "_h", "label": "?"},
                    {"kind": "text", "name": "h" * 65, "label": "?"},
                    {"kind": "likert", "name": "h" * 64, "label": "?", "points": 2},
                ]
            }
        ]
    )
    got = problems(fixed, scenarios)
    assert got == {
        "questionnaires[0].items[0].name": rule,
        "questionnaires[0].items[1].label": "must not be empty",
        "questionnaires[0].items[1].points": "only likert items have it",
        "questionnaires[0].items[2].anchors": "only likert items have it",
        "questionnaires[0].items[3].name": rule,
        "questionnaires[0].items[4].name": rule,
    }


def test_an_item_name_repeated_in_another_questionnaire_is_named(scenarios: Library) -> None:
    item = {"kind": "text", "name": "notes", "label": "?"}
    got = problems(with_(questionnaires=[{"items": [item]}, {"items": [item]}]), scenarios)
    assert got == {
        "questionnaires[1].items[0].name": "repeats questionnaires[0].items[0].name (item "
        "names are unique in a study, compared without case)"
    }


@pytest.mark.parametrize(
    ("doc", "field", "message"),
    [
        ("name = ", "toml", "not valid TOML"),
        ([1, 2], "study", "expected a table (a study)"),
        ("x" * 0, "name", "Field required"),
    ],
)
def test_what_is_not_a_study_document(
    scenarios: Library, doc: Any, field: str, message: str
) -> None:
    got = problems(doc, scenarios)
    assert got[field].startswith(message)


def test_a_document_nested_too_deeply_is_a_problem_not_a_crash(scenarios: Library) -> None:
    deep: Any = "x"
    for _ in range(5000):
        deep = [deep]
    got = problems(with_(description=deep), scenarios)
    assert got == {"description": "Input should be a valid string"}
    got = problems(with_(conditions__0__overrides={"x": deep}), scenarios)
    assert list(got) == ["conditions[0].overrides.x"]
    assert got["conditions[0].overrides.x"].startswith(
        "unknown key at the scenario's top level; allowed: channel, description, display"
    )


def test_every_problem_echoes_the_value_that_arrived(scenarios: Library) -> None:
    text = {"kind": "text", "label": "?"}
    got = values(
        with_(
            name="a b",
            consent="",
            description="x" * (MAX_STUDY_TEXT + 1),
            conditions=[
                {"name": "-a", "scenario": "gone", "operator": "proportional:gain=-1"},
                {"name": "b", "scenario": "paper-delay", "overrides": {"sim.dt": -2}},
                {"name": "c", "scenario": "paper-delay", "operator": ""},
                {"name": "B", "scenario": "paper-delay", "operator": "proportional:gain=-1"},
            ],
            design__practice={"name": "c", "scenario": "paper-delay"},
            questionnaires=[
                {"name": "x y", "nasa_tlx": True},
                {"name": "tlx-weights", "nasa_tlx": True},
                {"name": "e"},
                {"name": "e", "weighted": True, "items": [{**text, "name": "_a"}]},
                {"items": [{**text, "name": "mental"}, {**text, "name": "z", "points": 3}]},
                {"items": [{**text, "name": "z"}]},
            ],
        ),
        scenarios,
    )
    assert got == {
        "name": "a b",
        "consent": "",
        "description": f"{MAX_STUDY_TEXT + 1} characters",
        "conditions[0].name": "-a",
        "conditions[0].scenario": "gone",
        "conditions[1].overrides.sim.dt": -2,
        "conditions[2].operator": "",
        "conditions[3].operator": "proportional:gain=-1",
        "conditions[3].name": "B",
        "design.practice.name": "c",
        "questionnaires[0].name": "x y",
        "questionnaires[1].name": "tlx-weights",
        "questionnaires[1].nasa_tlx": True,
        "questionnaires[2]": "e",
        "questionnaires[3].name": "e",
        "questionnaires[3].weighted": True,
        "questionnaires[3].items[0].name": "_a",
        "questionnaires[4].items[0].name": "mental",
        "questionnaires[4].items[1].points": 3,
        "questionnaires[5].items[0].name": "z",
    }
    many = [{"name": f"c{i}", "scenario": "paper-delay"} for i in range(MAX_CONDITIONS + 1)]
    qs = [{"items": [{**text, "name": f"i{j}"} for j in range(MAX_ITEMS + 1)]}]
    qs += [{"nasa_tlx": True, "name": f"q{i}x"} for i in range(MAX_QUESTIONNAIRES)]
    got = values(with_(conditions=many, questionnaires=qs, design__practice=...), scenarios)
    assert got["conditions"] == "17 conditions"
    assert got["questionnaires"] == "21 questionnaires"
    assert got["questionnaires[0].items"] == "101 items"
    assert values(with_(conditions=[], design__practice=...), scenarios) == {"conditions": []}
    assert values(with_(design__practice="none"), scenarios) == {"design.practice": "none"}
    assert values(with_(design__practice=3), scenarios) == {"design.practice": 3}
    inline = {"name": 5, "scenario": "paper-delay"}
    assert values(with_(design__practice=inline), scenarios) == {"design.practice.name": 5}
    assert values([1], scenarios) == {"study": "list"}


def test_the_first_tlx_questionnaire_is_the_one_named(scenarios: Library) -> None:
    got = problems(with_(questionnaires=[{"nasa_tlx": True}] * 3), scenarios)
    assert got["questionnaires[2].nasa_tlx"].startswith("questionnaires[0] has the NASA-TLX")
    assert got["questionnaires[1].nasa_tlx"].startswith("questionnaires[0] has the NASA-TLX")


def test_a_questionnaire_that_is_not_a_table_is_named(scenarios: Library) -> None:
    got = problems(with_(questionnaires=[5, {"nasa_tlx": True}]), scenarios)
    assert list(got) == ["questionnaires[0]"]


def test_every_problem_of_a_scenario_or_operator_is_joined_into_one(
    scenarios: Library, tmp_path: Path
) -> None:
    user = tmp_path / "user"
    user.mkdir()
    (user / "broken.toml").write_text("[sim]\ndt = -1\nduration = -1\n", encoding="utf-8")
    got = problems(
        with_(
            conditions=[
                {"name": "a", "scenario": "broken"},
                {"name": "b", "scenario": "paper-delay", "operator": "proportional:gain=-1,lag=-1"},
            ],
            design__practice=...,
        ),
        scenarios,
    )
    assert got["conditions[0].scenario"] == (
        "the scenario does not validate: sim.dt: must be > 0.0 (got -1); "
        "sim.duration: must be > 0.0 (got -1)"
    )
    assert got["conditions[1].operator"] == (
        "not a valid operator model: operator.gain: must be > 0.0 (got -1); "
        "operator.lag: must be >= 0.0 (got -1)"
    )


def test_a_trial_of_a_condition_whose_scenario_changed_names_the_condition(
    scenarios: Library, tmp_path: Path
) -> None:
    s = load_study(with_(conditions__1__overrides={"robots.accessible": [5]}), "t", scenarios.load)
    changed = Scenario.parse({"robots": {"count": 4, "accessible": [1]}})
    with pytest.raises(ScenarioError) as info:
        s.scenario_for(s.condition("delay"), lambda name: changed)
    assert info.value.source == "study mine: condition delay"
    assert [p.field for p in info.value.problems] == ["robots.accessible[0]"]


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml")))
def test_a_condition_runs_what_a_trial_with_those_overrides_runs(
    scenarios: Library, name: str
) -> None:
    """For every shipped scenario, a condition's scenario is the library's with the same
    overrides (what POST /api/trials makes of a name and overrides)."""
    overrides = {"sim.duration": 7.0, "reference.tolerance": 0.07}
    doc = with_(
        conditions=[{"name": "c", "scenario": name, "overrides": overrides}],
        design__practice=...,
    )
    s = load_study(doc, "t", scenarios.load)
    scenario, got = s.scenario_for(s.conditions[0], scenarios.load)
    assert got == overrides and scenario == scenarios.load(name, overrides)
