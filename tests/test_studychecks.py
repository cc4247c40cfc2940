"""Study checks (server/studychecks.py): every problem a study's fields pass but the study
does not, at once, each naming its field and echoing the value that arrived."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.errors import NotFound
from server.library import Library
from server.scenario import Scenario
from server.study import (
    MAX_CONDITIONS,
    MAX_ITEMS,
    MAX_QUESTIONNAIRES,
    MAX_STUDY_TEXT,
    RESERVED_NAMES,
    StudyError,
    load_study,
)
from tests.test_study import ROOT, problems, values, with_


@pytest.fixture
def scenarios(tmp_path: Path) -> Library:
    return Library(ROOT / "scenarios", tmp_path / "user")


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
    doc = with_(conditions=[{"name": "a", "scenario": "broken"}], design__practice=...)
    assert values(doc, scenarios) == {"conditions[0].scenario": "broken"}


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
        ", contacts, s0, degraded, lateness_p99, overruns, stale_share and names starting with "
        "tlx_, path_length_, contacts_)"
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
