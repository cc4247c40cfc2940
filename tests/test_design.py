"""The design of a study (server/design.py): Williams squares, assignment, orders, steps."""

from __future__ import annotations

import json
from collections import Counter
from itertools import pairwise
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.design import (
    StepSpec,
    assign_row,
    next_order,
    order_for,
    order_rows,
    row_counts,
    session_steps,
    williams,
)
from server.errors import Invalid
from server.library import Library
from server.questionnaires import TLX_ITEMS, TLX_PAIRS
from server.study import Study, load_study

ROOT = Path(__file__).resolve().parent.parent
SOME = settings(max_examples=60, deadline=None, derandomize=True, database=None)


def scenarios(tmp: Path) -> Library:
    return Library(ROOT / "scenarios", tmp)


@pytest.fixture
def paper(tmp_path: Path) -> Study:
    text = (ROOT / "studies" / "paper-replication.toml").read_text(encoding="utf-8")
    return load_study(text, "paper-replication.toml", scenarios(tmp_path).load)


def study(**design: Any) -> Study:
    """A study of k conditions named c0, c1 ... (not validated against scenarios: the
    design needs only the names)."""
    k = design.pop("k", 2)
    extra = design.pop("extra", {})
    return Study.model_validate(
        {
            "name": "s",
            "title": "S",
            "consent": "ok?",
            "conditions": [{"name": f"c{i}", "scenario": "paper-delay"} for i in range(k)],
            "design": design,
            **extra,
        }
    )


# -- Williams ---------------------------------------------------------------------------------


def adjacent_pairs(rows: list[list[int]]) -> Counter[tuple[int, int]]:
    return Counter(p for row in rows for p in pairwise(row))


@pytest.mark.parametrize("k", range(2, 8))
def test_williams_balances_first_order_carry_over_counted_by_adjacent_pairs(k: int) -> None:
    rows = williams(k)
    assert len(rows) == (k if k % 2 == 0 else 2 * k)
    for row in rows:
        assert sorted(row) == list(range(k))
    pairs = adjacent_pairs(rows)
    every = {(a, b) for a in range(k) for b in range(k) if a != b}
    assert set(pairs) == every  # no pair (a, a), every ordered pair of two
    assert set(pairs.values()) == {1 if k % 2 == 0 else 2}
    for position in range(k):  # a Latin square (twice for odd k): once per position
        column = Counter(row[position] for row in rows)
        assert set(column) == set(range(k))
        assert set(column.values()) == {len(rows) // k}


@given(st.integers(1, 16))
@SOME
def test_williams_is_balanced_for_every_k_a_study_may_have(k: int) -> None:
    rows = williams(k)
    assert len(rows) == (1 if k == 1 else k * (1 + k % 2))
    assert all(sorted(r) == list(range(k)) for r in rows)
    counts = adjacent_pairs(rows)
    assert len(counts) == k * (k - 1) and len(set(counts.values())) <= 1
    assert all(a != b for a, b in counts)


def test_williams_of_the_smallest_designs() -> None:
    assert williams(1) == [[0]]
    assert williams(2) == [[0, 1], [1, 0]]
    assert williams(4) == [[0, 1, 3, 2], [1, 2, 0, 3], [2, 3, 1, 0], [3, 0, 2, 1]]
    assert williams(3) == [[0, 1, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0], [0, 2, 1], [1, 0, 2]]
    for k in (0, -1):
        with pytest.raises(Invalid, match=f"at least 1 condition, got k = {k}"):
            williams(k)


# -- orders and assignment -------------------------------------------------------------------


def test_enrolling_4_participants_in_paper_replication_gives_the_two_orders_2_times_each(
    paper: Study,
) -> None:
    used = [0] * len(order_rows(paper))
    orders = []
    for number in range(1, 5):
        row, order = next_order(paper, used, number)
        assert row is not None
        used[row] += 1
        orders.append(tuple(order))
    assert Counter(orders) == {("no-delay", "delay"): 2, ("delay", "no-delay"): 2}
    assert orders[:2] == [("no-delay", "delay"), ("delay", "no-delay")]


def test_an_abandoned_session_stops_counting_so_the_next_keeps_the_rows_balanced(
    paper: Study,
) -> None:
    # p01 on row 0 finished, p02 on row 1 abandoned: only p01 counts, so p03 gets row 1
    # (the order p02 left unfinished), where counting p02 would have tied the rows at row 0.
    sessions = [(0, "finished"), (1, "abandoned")]
    counting = [row for row, state in sessions if state != "abandoned"]
    assert row_counts(2, counting) == [1, 0]
    assert next_order(paper, row_counts(2, counting), 3) == (1, ["delay", "no-delay"])
    assert assign_row(2, row_counts(2, [r for r, _ in sessions])) == 0
    # p03 active on row 1: the rows are even again among the sessions that count.
    sessions.append((1, "active"))
    counting = [row for row, state in sessions if state != "abandoned"]
    assert next_order(paper, row_counts(2, counting), 4) == (0, ["no-delay", "delay"])


def test_assign_row_takes_the_least_used_row_and_the_lowest_on_a_tie() -> None:
    assert assign_row(1, [7]) == 0
    assert assign_row(3, [2, 1, 1]) == 1
    assert assign_row(3, [0, 0, 0]) == 0
    assert assign_row(4, [3, 3, 2, 2]) == 2
    for n, used in ((2, [0]), (0, []), (2, [0, 0, 0])):
        with pytest.raises(Invalid, match=rf"each of {n} >= 1 rows, got \[") as info:
            assign_row(n, used)
        assert str(list(used)) in str(info.value)


@given(st.lists(st.integers(0, 20), min_size=1, max_size=12), st.integers(1, 40))
@SOME
def test_balanced_assignment_evens_out_any_start(start: list[int], more: int) -> None:
    used = list(start)
    for _ in range(more):
        r = assign_row(len(used), used)
        assert used[r] == min(used) and r == used.index(min(used))
        used[r] += 1
    # the rows below the top are filled first: the spread never grows
    assert max(used) - min(used) <= max(1, max(start) - min(start))


def test_row_counts_ignores_random_sessions_and_rows_out_of_range() -> None:
    assert row_counts(3, [0, 2, 2, None, 3, 5, -1]) == [1, 0, 2]
    assert row_counts(1, []) == [0]


def test_a_fixed_order_is_the_files_order_and_one_row() -> None:
    s = study(k=3)
    assert order_rows(s) == [["c0", "c1", "c2"]]
    assert order_for(s, 0, 1) == ["c0", "c1", "c2"]
    assert next_order(s, [5], 9) == (0, ["c0", "c1", "c2"])


def test_repetitions_repeat_the_row() -> None:
    s = study(k=2, order="latin-square", repetitions=2)
    assert order_for(s, 1, 1) == ["c1", "c0", "c1", "c0"]
    assert order_rows(s) == [["c0", "c1"], ["c1", "c0"]]  # the rows themselves do not repeat


def test_a_latin_square_of_three_has_six_rows_as_names() -> None:
    s = study(k=3, order="latin-square")
    rows = order_rows(s)
    assert len(rows) == 6 and rows[3] == ["c2", "c1", "c0"]
    assert [order_for(s, r, 1) for r in range(6)] == rows


@pytest.mark.parametrize("row", [None, -1, 2])
def test_a_row_out_of_the_design_is_refused_naming_the_rows(row: int | None) -> None:
    s = study(k=2, order="latin-square")
    with pytest.raises(Invalid) as info:
        order_for(s, row, 1)
    assert str(info.value) == (
        f"a latin-square order of 2 conditions has rows 0 to 1, got row {row}"
    )


def test_a_random_order_is_drawn_per_session_from_the_seed() -> None:
    s = study(k=4, order="random", seed=7, repetitions=2)
    assert order_rows(s) == []
    orders = [order_for(s, None, n) for n in range(1, 21)]
    for order in orders:
        assert sorted(order[:4]) == ["c0", "c1", "c2", "c3"] and order[4:] == order[:4]
    assert order_for(s, None, 3) == orders[2]  # the same session, the same order
    assert len({tuple(o) for o in orders}) > 5  # sessions differ
    other = study(k=4, order="random", seed=8, repetitions=2)
    assert [order_for(other, None, n) for n in range(1, 21)] != orders
    assert next_order(s, [], 3) == (None, orders[2])
    with pytest.raises(Invalid, match="a random order has no rows, got row 0"):
        order_for(s, 0, 1)
    with pytest.raises(Invalid, match="a session number is >= 0, got -1"):
        order_for(s, None, -1)


def test_a_random_order_matches_numpys_draw() -> None:
    import numpy as np

    s = study(k=5, order="random", seed=3)
    perm = np.random.default_rng([3, 11]).permutation(5)
    assert order_for(s, None, 11) == [f"c{int(i)}" for i in perm]
    assert order_for(s, None, 0) == [
        f"c{int(i)}" for i in np.random.default_rng([3, 0]).permutation(5)
    ]


# -- steps -----------------------------------------------------------------------------------


def kinds(steps: list[StepSpec]) -> list[str]:
    return [s.kind if s.kind != "questionnaire" else f"q:{s.questionnaire}" for s in steps]


def test_the_steps_of_a_paper_replication_session(paper: Study) -> None:
    steps = session_steps(paper, ["delay", "no-delay"])
    assert kinds(steps) == [
        "consent",
        "instructions",
        "practice",
        "q:tlx",
        "trial",
        "q:tlx",
        "trial",
        "q:tlx",
        "done",
    ]
    consent, instructions, practice, q0, t1, q1, t2, q2, done = steps
    assert consent.data == {"title": paper.title, "text": paper.consent}
    assert instructions.data == {"pages": list(paper.instructions)}
    assert (practice.condition, practice.practice, practice.position) == ("practice", True, None)
    assert practice.data == {"scenario": "paper-no-delay"}
    assert (q0.for_step, q0.practice, q0.condition) == (2, True, "practice")
    assert (t1.condition, t1.position, t1.repetition, t1.practice) == ("delay", 1, 1, False)
    assert (t2.condition, t2.position, t2.repetition) == ("no-delay", 2, 1)
    assert t1.data == {"scenario": "paper-delay"}
    assert (q1.for_step, q1.condition, q1.position, q1.repetition) == (4, "delay", 1, 1)
    assert (q2.for_step, q2.condition, q2.position) == (6, "no-delay", 2)
    assert [i["name"] for i in q1.data["items"]] == list(TLX_ITEMS)
    assert done == StepSpec("done")
    assert not any(s.practice for s in (consent, instructions, t1, q1, t2, q2, done))


def test_steps_with_repetitions_weights_and_a_study_questionnaire() -> None:
    s = study(
        k=2,
        repetitions=2,
        practice="c1",
        extra={
            "instructions": [],
            "questionnaires": [
                {"name": "after", "nasa_tlx": True, "weighted": True},
                {
                    "name": "end",
                    "after": "study",
                    "items": [{"kind": "text", "name": "comments", "label": "Anything?"}],
                },
            ],
        },
    )
    steps = session_steps(s, order_for(s, 0, 1))
    assert kinds(steps) == [
        "consent",
        "practice",
        "q:after",
        "trial",
        "q:after",
        "trial",
        "q:after",
        "trial",
        "q:after",
        "trial",
        "q:after",
        "q:end",
        "q:tlx-weights",
        "done",
    ]
    trials = [st_ for st_ in steps if st_.kind == "trial"]
    assert [(t.condition, t.position, t.repetition) for t in trials] == [
        ("c0", 1, 1),
        ("c1", 2, 1),
        ("c0", 3, 2),
        ("c1", 4, 2),
    ]
    assert steps[1].condition == "c1" and steps[1].practice
    for i, step in enumerate(steps):
        if step.questionnaire == "after":
            assert steps[step.for_step or 0].kind in ("trial", "practice")
            assert step.for_step == i - 1
    end, weights = steps[-3], steps[-2]
    assert end.for_step is None and end.condition is None
    assert end.data["items"][0]["name"] == "comments"
    assert [i["name"] for i in weights.data["items"]] == list(TLX_PAIRS)
    assert weights.for_step is None and not weights.practice


def test_a_step_round_trips_through_json() -> None:
    s = study(k=2, extra={"questionnaires": [{"name": "q", "nasa_tlx": True}]})
    for step in session_steps(s, ["c0", "c1"]):
        back = StepSpec.from_dict(json.loads(json.dumps(step.as_dict())))
        assert back == step
        assert set(step.as_dict()) == {
            "kind",
            "condition",
            "position",
            "repetition",
            "practice",
            "questionnaire",
            "for_step",
            "data",
        }
    assert StepSpec.from_dict({"kind": "done", "trial": "t1"}) == StepSpec("done")


def test_an_order_naming_no_condition_is_refused() -> None:
    with pytest.raises(LookupError, match="no condition 'c9'; its conditions: c0, c1"):
        session_steps(study(k=2), ["c0", "c9"])


def test_enrolling_6_in_delay_levels_gives_each_of_its_6_orders_once(tmp_path: Path) -> None:
    text = (ROOT / "studies" / "delay-levels.toml").read_text(encoding="utf-8")
    s = load_study(text, "delay-levels.toml", scenarios(tmp_path).load)
    rows = order_rows(s)
    used = [0] * len(rows)
    orders = []
    for number in range(1, 13):
        row, order = next_order(s, used, number)
        assert row is not None
        used[row] += 1
        orders.append(tuple(order))
    assert len(rows) == 6 and used == [2] * 6
    assert Counter(orders[:6]) == Counter(tuple(r) for r in rows)
    as_ints = [[["short", "medium", "long"].index(c) for c in o] for o in orders[:6]]
    assert set(adjacent_pairs(as_ints).values()) == {2} and len(adjacent_pairs(as_ints)) == 6
    steps = session_steps(s, list(orders[0]))
    assert kinds(steps)[-3:] == ["q:debrief", "q:tlx-weights", "done"]
