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
    doc["consent"] = "## Consent\n\nYou agree to:\n\n- steer\n- answer\n"
    s = load_study(doc, "test", scenarios.load)
    assert load_study(s.to_toml(), "again", scenarios.load) == s
    assert 'consent = """\n## Consent\n\nYou agree to:\n' in s.to_toml()  # readable Markdown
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


def test_a_questionnaire_that_is_not_a_table_is_named(scenarios: Library) -> None:
    got = problems(with_(questionnaires=[5, {"nasa_tlx": True}]), scenarios)
    assert list(got) == ["questionnaires[0]"]


def test_a_trial_of_a_condition_whose_scenario_changed_names_the_condition(
    scenarios: Library, tmp_path: Path
) -> None:
    s = load_study(with_(conditions__1__overrides={"robots.accessible": [5]}), "t", scenarios.load)
    changed = Scenario.parse({"robots": {"count": 4, "accessible": [1]}})
    with pytest.raises(ScenarioError) as info:
        s.scenario_for(s.condition("delay"), lambda name: changed)
    assert info.value.source == "study mine: condition delay"
    assert [p.field for p in info.value.problems] == ["robots.accessible[0]"]
    unchecked = Study.model_validate(  # a study that skipped load_study's checks
        with_(conditions__1__overrides={"sim.duration.x": 1}, questionnaires__0__name="q1")
    )
    with pytest.raises(ScenarioError) as info:
        unchecked.scenario_for(unchecked.condition("delay"), scenarios.load)
    assert info.value.source == "study mine: condition delay"
    assert str(info.value.problems[0]).startswith("sim.duration.x: 'duration' is not a table")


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
