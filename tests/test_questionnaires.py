"""Questionnaires (server/questionnaires.py): NASA-TLX items, checking answers, scores."""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.errors import Invalid
from server.questionnaires import (
    MAX_TEXT_ANSWER,
    TLX_ITEMS,
    TLX_PAIRS,
    TLX_SCALES,
    AnswersInvalid,
    answer_columns,
    check_answers,
    items_of,
    midpoint_answers,
    tlx_items,
    tlx_scores,
    tlx_weights,
    weight_items,
)
from server.study import Item, Questionnaire

SOME = settings(max_examples=80, deadline=None, derandomize=True, database=None)

OWN = Questionnaire(
    name="q",
    nasa_tlx=True,
    items=[
        Item(kind="likert", name="ease", label="How easy?", points=5, anchors=("hard", "easy")),
        Item(kind="likert", name="fun", label="How much fun?"),
        Item(kind="text", name="comments", label="Anything else?"),
    ],
)
GOOD = {
    "mental": 50,
    "physical": 0,
    "temporal": 100,
    "performance": 25,
    "effort": 70,
    "frustration": 5,
}


def invalid(items: list[dict[str, Any]], answers: Any) -> AnswersInvalid:
    with pytest.raises(AnswersInvalid) as info:
        check_answers(items, answers)
    assert info.value.status == 422 and isinstance(info.value, Invalid)
    return info.value


def test_the_tlx_has_its_six_subscales_in_the_manuals_order() -> None:
    assert TLX_ITEMS == ("mental", "physical", "temporal", "performance", "effort", "frustration")
    items = tlx_items()
    assert [i["name"] for i in items] == list(TLX_ITEMS)
    assert [i["label"] for i in items] == [
        "Mental Demand",
        "Physical Demand",
        "Temporal Demand",
        "Performance",
        "Effort",
        "Frustration",
    ]
    for i in items:
        assert (i["kind"], i["min"], i["max"], i["step"]) == ("tlx", 0, 100, 5)
        assert i["definition"] == TLX_SCALES[i["name"]]["definition"]
        assert i["question"].startswith("How ") and i["question"].endswith("?")
        assert i["anchors"] == (["Good", "Poor"] if i["name"] == "performance" else ["Low", "High"])
    assert "thinking, deciding, calculating" in items[0]["definition"]
    assert "accomplishing the goals of the task" in items[3]["definition"]


def test_the_15_pairs_name_the_earlier_item_first() -> None:
    assert len(TLX_PAIRS) == 15 == len(set(TLX_PAIRS))
    assert TLX_PAIRS[:5] == (
        "mental-physical",
        "mental-temporal",
        "mental-performance",
        "mental-effort",
        "mental-frustration",
    )
    assert TLX_PAIRS[-1] == "effort-frustration"
    for pair, item in zip(TLX_PAIRS, weight_items(), strict=True):
        a, b = pair.split("-")
        assert TLX_ITEMS.index(a) < TLX_ITEMS.index(b)
        assert item["name"] == pair and item["kind"] == "pair" and item["options"] == [a, b]
        assert item["option_labels"] == [TLX_SCALES[a]["label"], TLX_SCALES[b]["label"]]
        assert item["label"] == "Which of the two contributed more to the workload of the task?"


def test_items_of_a_questionnaire_are_the_tlx_then_its_own() -> None:
    items = items_of(OWN)
    assert [i["name"] for i in items] == [*TLX_ITEMS, "ease", "fun", "comments"]
    assert items[6] == {
        "name": "ease",
        "kind": "likert",
        "label": "How easy?",
        "points": 5,
        "anchors": ["hard", "easy"],
    }
    assert items[7] == {"name": "fun", "kind": "likert", "label": "How much fun?", "points": 7}
    assert items[8] == {
        "name": "comments",
        "kind": "text",
        "label": "Anything else?",
        "max_length": MAX_TEXT_ANSWER,
    }
    assert items_of(Questionnaire(name="t", nasa_tlx=True)) == tlx_items()
    assert items_of(OWN.model_copy(update={"nasa_tlx": False}))[0]["name"] == "ease"


def test_good_answers_come_back_normalized_in_the_items_order() -> None:
    answers = {"comments": "fine", "fun": 7, "ease": 1, **GOOD, "mental": 50.0}
    out = check_answers(items_of(OWN), answers)
    assert list(out) == [*TLX_ITEMS, "ease", "fun", "comments"]
    assert out["mental"] == 50 and type(out["mental"]) is int
    assert out["ease"] == 1 and out["comments"] == "fine"


def test_a_tlx_rating_off_the_marks_is_named_with_what_was_expected() -> None:
    err = invalid(tlx_items(), {**GOOD, "mental": 52})
    assert str(err) == "tlx: mental: expected a multiple of 5 from 0 to 100, got 52"
    assert err.detail() == [
        {"field": "mental", "value": 52, "message": "expected a multiple of 5 from 0 to 100"}
    ]


@pytest.mark.parametrize("bad", [True, False, "50", 105, -5, 52.5, 2.0, None, [50], float("nan")])
def test_a_tlx_rating_must_be_a_number_on_the_marks(bad: Any) -> None:
    err = invalid(tlx_items(), {**GOOD, "effort": bad})
    assert [p.field for p in err.problems] == ["effort"]
    assert str(err).startswith("tlx: effort: expected a multiple of 5 from 0 to 100, got ")


@given(st.integers(-300, 300))
@SOME
def test_a_tlx_rating_is_taken_exactly_on_the_21_marks(value: int) -> None:
    ok = 0 <= value <= 100 and value % 5 == 0
    try:
        out = check_answers(tlx_items(), {**GOOD, "temporal": value})
    except AnswersInvalid:
        assert not ok
    else:
        assert ok and out["temporal"] == value


@given(st.integers(-3, 14), st.integers(2, 11))
@SOME
def test_a_likert_answer_is_an_integer_from_1_to_its_points(value: int, points: int) -> None:
    items = [{"name": "x", "kind": "likert", "label": "x?", "points": points}]
    if 1 <= value <= points:
        assert check_answers(items, {"x": value}) == {"x": value}
    else:
        err = invalid(items, {"x": value})
        assert str(err) == f"likert: x: expected an integer from 1 to {points}, got {value}"


def test_text_and_pair_answers() -> None:
    text = [{"name": "c", "kind": "text", "label": "c?"}]
    assert check_answers(text, {"c": "x" * MAX_TEXT_ANSWER}) == {"c": "x" * MAX_TEXT_ANSWER}
    assert check_answers(text, {"c": ""}) == {"c": ""}
    for bad in ("x" * (MAX_TEXT_ANSWER + 1), 5, None):
        err = invalid(text, {"c": bad})
        assert "text: c: expected a string of at most 10000 characters (MAX_TEXT_ANSWER)" in str(
            err
        )
    pair = weight_items()[:1]
    assert check_answers(pair, {"mental-physical": "physical"}) == {"mental-physical": "physical"}
    err = invalid(pair, {"mental-physical": "effort"})
    assert str(err) == "pair: mental-physical: expected 'mental' or 'physical', got 'effort'"


def test_every_bad_item_is_named_at_once() -> None:
    answers = {**GOOD, "mental": 52, "fun": 0, "extra": 1}
    del answers["physical"]
    err = invalid(items_of(OWN), answers)
    assert [p.field for p in err.problems] == [
        "mental",
        "physical",
        "ease",
        "fun",
        "comments",
        "extra",
    ]
    lines = str(err).split("; ")
    assert lines[1] == "tlx: physical: missing (expected a multiple of 5 from 0 to 100)"
    assert lines[2] == "likert: ease: missing (expected an integer from 1 to 5)"
    assert lines[3] == "likert: fun: expected an integer from 1 to 7, got 0"
    assert lines[5].startswith("extra: unknown item (the items: mental, physical, ")
    assert err.problems[5].value == 1 and err.problems[1].value is None
    assert err.problems[1].message == "missing: expected a multiple of 5 from 0 to 100"
    assert err.problems[5].message.startswith("unknown item (the items: mental, physical, ")


@pytest.mark.parametrize("bad", [[1, 2], "mental=5", None, 3])
def test_answers_that_are_not_an_object_are_refused(bad: Any) -> None:
    err = invalid(tlx_items(), bad)
    assert err.problems[0].field == "answers" and err.problems[0].value == bad
    assert err.problems[0].message.startswith("expected an object from item name to value")
    assert str(err) == (
        f"answers: expected an object from item name to value, got {type(bad).__name__}"
    )


def test_no_items_take_no_answers() -> None:
    assert check_answers([], {}) == {}
    assert str(invalid([], {"a": 1})) == "a: unknown item (the items: none)"


def test_raw_and_weighted_tlx_scores() -> None:
    scores = tlx_scores(GOOD)
    assert scores == {
        "tlx_mental": 50.0,
        "tlx_physical": 0.0,
        "tlx_temporal": 100.0,
        "tlx_performance": 25.0,
        "tlx_effort": 70.0,
        "tlx_frustration": 5.0,
        "tlx_raw": 250 / 6,
    }
    # every comparison won by the earlier item: mental 5, physical 4 ... frustration 0
    weights = tlx_weights({p: p.split("-")[0] for p in TLX_PAIRS})
    assert weights == {
        "mental": 5,
        "physical": 4,
        "temporal": 3,
        "performance": 2,
        "effort": 1,
        "frustration": 0,
    }
    weighted = tlx_scores(GOOD, weights)
    assert weighted["tlx_weighted"] == (5 * 50 + 4 * 0 + 3 * 100 + 2 * 25 + 1 * 70 + 0) / 15
    assert weighted["tlx_raw"] == scores["tlx_raw"]
    with pytest.raises(Invalid, match=r"weights that sum to 15 .*sum 14"):
        tlx_scores(GOOD, {**weights, "mental": 4})


@given(st.lists(st.booleans(), min_size=15, max_size=15))
@SOME
def test_weights_count_the_choices_and_sum_to_15(firsts: list[bool]) -> None:
    choice = {p: p.split("-")[0 if f else 1] for p, f in zip(TLX_PAIRS, firsts, strict=True)}
    weights = tlx_weights(choice)
    assert sum(weights.values()) == 15 and set(weights) == set(TLX_ITEMS)
    for item in TLX_ITEMS:
        assert weights[item] == sum(v == item for v in choice.values())
        assert 0 <= weights[item] <= 5


def test_weights_of_bad_comparisons_are_refused() -> None:
    with pytest.raises(AnswersInvalid) as info:
        tlx_weights({"mental-physical": "mental"})
    assert len(info.value.problems) == 14


def test_midpoint_answers_fit_every_item() -> None:
    items = [*items_of(OWN), *weight_items()]
    mid = midpoint_answers(items)
    assert check_answers(items, mid) == mid
    assert [mid[n] for n in TLX_ITEMS] == [50] * 6
    assert all(type(mid[n]) is int for n in TLX_ITEMS)
    assert (mid["ease"], mid["fun"], mid["comments"]) == (3, 4, "")
    assert mid["mental-physical"] == "mental"
    assert midpoint_answers([{"name": "e", "kind": "likert", "points": 2}]) == {"e": 1}


def test_the_answer_columns_of_trials_csv() -> None:
    tlx = [f"tlx_{n}" for n in TLX_ITEMS] + ["tlx_raw"]
    end = Questionnaire(name="end", after="study", nasa_tlx=True, items=OWN.items[:1])
    assert answer_columns([OWN, end]) == [*tlx, "ease", "fun", "comments"]
    weighted = OWN.model_copy(update={"weighted": True, "items": []})
    assert answer_columns([weighted]) == [*tlx, "tlx_weighted"]
    assert answer_columns([end]) == []
    plain = Questionnaire(name="p", items=OWN.items[2:])
    assert answer_columns([plain, OWN.model_copy(update={"nasa_tlx": False})]) == [
        "comments",
        "ease",
        "fun",
        "comments",
    ]
