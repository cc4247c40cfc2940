"""A post to a session's step, sans-I/O (server/steps.py): what each body asks for, and the
409 and 422 answers naming what is wrong, on sessions built by hand."""

from __future__ import annotations

from typing import Any

import pytest

from server.errors import Conflict
from server.problems import Problem
from server.steps import Action, SessionRecord, StepError, StepRecord, plan

KINDS = ("consent", "instructions", "practice", "questionnaire", "trial", "questionnaire", "done")


def session(state: str = "active", current: int = 0, steps: bool = True) -> SessionRecord:
    return SessionRecord(
        id="s1",
        study="quick",
        study_doc={},
        participant="p1",
        token="tok",
        row=0,
        number=1,
        conditions=["a"],
        state=state,
        current=current,
        scripted=False,
        created=1.0,
        updated=2.0,
        steps=[StepRecord(i, k, "pending", {}) for i, k in enumerate(KINDS)] if steps else [],
    )


def problems(s: SessionRecord, body: dict[str, Any]) -> list[dict[str, Any]]:
    with pytest.raises(StepError) as e:
        plan(s, s.current, body)
    return e.value.detail()


def test_a_session_that_is_over_takes_no_posts_saying_where_it_stopped() -> None:
    with pytest.raises(Conflict) as e:
        plan(session("declined", current=3), 3, {})
    assert str(e.value) == (
        "session s1 is declined: its steps take no more posts"
        " (the current step is 3, questionnaire)"
    )
    with pytest.raises(Conflict) as e:
        plan(session("abandoned", steps=False), 0, {})
    assert str(e.value) == "session s1 is abandoned: its steps take no more posts"


def test_a_field_a_step_does_not_take_is_named_with_its_value_and_what_it_takes() -> None:
    assert problems(session(current=1), {"accept": True}) == [
        {
            "field": "accept",
            "value": True,
            "message": "not a field of a instructions step; it takes an empty body {}",
        }
    ]
    assert problems(session(), {"answers": 3, "ready": True}) == [
        {
            "field": "answers",
            "value": 3,
            "message": "not a field of a consent step; it takes accept, scripted",
        },
        {
            "field": "ready",
            "value": True,
            "message": "not a field of a consent step; it takes accept, scripted",
        },
    ]


def test_consent_takes_true_or_false_and_scripted_a_boolean() -> None:
    assert problems(session(), {"accept": "yes", "scripted": 1}) == [
        {
            "field": "accept",
            "value": "yes",
            "message": "expected true (consent) or false (decline)",
        },
        {"field": "scripted", "value": 1, "message": "expected true or false"},
    ]
    assert problems(session(), {}) == [
        {
            "field": "accept",
            "value": None,
            "message": "expected true (consent) or false (decline)",
        }
    ]
    assert plan(session(), 0, {"accept": True, "scripted": True}) == Action("accept", scripted=True)
    assert plan(session(), 0, {"accept": False}) == Action("decline")


def test_a_step_error_says_each_problem_in_its_message() -> None:
    e = StepError([Problem("a", 1, "expected 2"), Problem("b", "x", "expected y")])
    assert str(e) == "a: expected 2 (got 1); b: expected y (got 'x')"


def test_a_trial_step_takes_ready_or_repeat_naming_the_field_that_does_not_fit() -> None:
    expected = (
        'expected {"ready": true} (start the trial) or {"repeat": true} (repeat an '
        "interrupted trial)"
    )
    s = session(current=4)
    assert plan(s, 4, {"ready": True}) == Action("ready")
    assert plan(s, 4, {"repeat": True}) == Action("repeat")
    for body, name in (
        ({"ready": False}, "ready"),
        ({"ready": True, "repeat": True}, "ready"),
        ({"repeat": 1}, "repeat"),
        ({}, "body"),
    ):
        assert problems(s, body) == [{"field": name, "value": body, "message": expected}]


def test_a_questionnaire_takes_an_object_of_answers() -> None:
    assert problems(session(current=3), {"answers": [50]}) == [
        {
            "field": "answers",
            "value": [50],
            "message": "expected an object from item name to answer",
        }
    ]
    assert plan(session(current=3), 3, {"answers": {"mental": 50}}) == Action(
        "answer", answers={"mental": 50}
    )
