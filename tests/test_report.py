"""The study report: its numbers recomputed here from the rows by other means (statistics,
the t quantile, the Wilcoxon test on hand-made differences), the limits it states, and a
page that needs nothing from elsewhere."""

from __future__ import annotations

import csv
import io
import json
import statistics
from collections.abc import Sequence
from typing import Any

import pytest
from scipy import stats

from server import report

COLUMNS = [
    "session", "participant", "condition", "position", "repetition", "practice", "trial",
    "state", "attempt", "repeat_of", "scripted", "arrival_time", "input_variation", "tlx_raw",
    "sure", "note",
]  # fmt: skip


def table(rows: Sequence[dict[str, Any]]) -> str:
    out = io.StringIO()
    w = csv.DictWriter(out, COLUMNS, lineterminator="\n")
    w.writeheader()
    for i, r in enumerate(rows):
        full = {
            "repetition": 1, "practice": "false", "trial": f"t{i}", "state": "finished",
            "attempt": 1, "repeat_of": "", "scripted": "false", "note": "x", **r,
        }  # fmt: skip
        w.writerow({k: "" if full.get(k) is None else full.get(k, "") for k in COLUMNS})
    return out.getvalue()


#: arrival times of 7 participants without (a) and with (b) the delay.
A = [100.0, 120.5, 98.25, 130.0, 111.0, 104.0, 125.0]
B = [150.0, 171.0, 140.0, 129.0, 160.5, 149.0, 190.0]


def crossover(a: Sequence[float], b: Sequence[float]) -> list[dict[str, Any]]:
    """Participant i did a then b when i is even, b then a when odd; a practice trial first."""
    rows: list[dict[str, Any]] = []
    for i, (va, vb) in enumerate(zip(a, b, strict=True)):
        s, p = f"s{i}", f"p{i:02d}"
        rows.append({"session": s, "participant": p, "condition": "a", "position": None,
                     "practice": "true", "arrival_time": 999.0})  # fmt: skip
        first, second = (("a", va), ("b", vb)) if i % 2 == 0 else (("b", vb), ("a", va))
        for pos, (c, v) in enumerate((first, second), start=1):
            rows.append({"session": s, "participant": p, "condition": c, "position": pos,
                         "arrival_time": v, "input_variation": v / 100, "tlx_raw": 40 + pos,
                         "sure": 3 + pos})  # fmt: skip
    return rows


def t_interval(values: Sequence[float]) -> list[float]:
    m, n = statistics.fmean(values), len(values)
    half = stats.t.ppf(0.975, n - 1) * statistics.stdev(values) / n**0.5
    return [m - half, m + half]


def test_every_number_is_recomputed_from_the_rows() -> None:
    nums = report.analyse(table(crossover(A, B)), ["a", "b"], [["a", "b"], ["b", "a"]])
    m = nums["measures"]["arrival_time"]
    assert m["unit"] == "s"
    for cond, values in (("a", A), ("b", B)):
        d = m["conditions"][cond]
        assert d["n"] == 7
        assert d["mean"] == pytest.approx(statistics.fmean(values), rel=1e-14)
        assert d["median"] == statistics.median(values)
        assert d["sd"] == pytest.approx(statistics.stdev(values), rel=1e-12)
        assert d["ci"] == pytest.approx(t_interval(values), rel=1e-12)
    (pair,) = m["paired"]
    diffs = [b - a for a, b in zip(A, B, strict=True)]
    assert (pair["a"], pair["b"]) == ("a", "b")
    assert [p["difference"] for p in pair["pairs"]] == diffs
    assert pair["difference"]["mean"] == pytest.approx(statistics.fmean(diffs), rel=1e-14)
    assert pair["difference"]["ci"] == pytest.approx(t_interval(diffs), rel=1e-12)
    assert pair["difference"]["median"] == statistics.median(diffs)
    # 7 pairs, one negative difference (129 - 130): W = its rank, 1; exact p = 2 * 2/128.
    assert pair["wilcoxon"]["statistic"] == 1.0
    assert pair["wilcoxon"]["p"] == pytest.approx(4 / 128, rel=1e-12)
    assert pair["note"] is None
    # The practice trial (999 s) is left out everywhere.
    assert max(m["values"]["a"]) < 999
    assert nums["practice"] == 7 and nums["analysed"] == 14 and nums["participants"] == 7


def test_order_effects_are_the_measure_by_position() -> None:
    nums = report.analyse(table(crossover(A, B)), ["a", "b"], [["a", "b"], ["b", "a"]])
    first = [A[i] if i % 2 == 0 else B[i] for i in range(7)]
    second = [B[i] if i % 2 == 0 else A[i] for i in range(7)]
    pos = nums["measures"]["arrival_time"]["positions"]
    assert [p["position"] for p in pos] == [1, 2]
    assert pos[0]["mean"] == pytest.approx(statistics.fmean(first), rel=1e-14)
    assert pos[1]["ci"] == pytest.approx(t_interval(second), rel=1e-12)
    assert pos[0]["conditions"]["a"] == pytest.approx(statistics.fmean(A[0::2]), rel=1e-14)
    assert pos[0]["conditions"]["b"] == pytest.approx(statistics.fmean(B[1::2]), rel=1e-14)
    tlx = nums["measures"]["tlx_raw"]["positions"]
    assert [p["mean"] for p in tlx] == [41.0, 42.0]


def test_the_measures_are_the_known_ones_then_the_studys_numeric_items() -> None:
    nums = report.analyse(table(crossover(A, B)), items=["sure", "missing"])
    assert list(nums["measures"]) == ["arrival_time", "input_variation", "tlx_raw", "sure"]
    assert nums["conditions"] == ["a", "b"]  # as they first appear (the practice's is a)
    assert nums["measures"]["sure"]["unit"] is None


def test_fewer_than_six_pairs_get_no_wilcoxon_and_say_so() -> None:
    nums = report.analyse(table(crossover(A[:5], B[:5])), ["a", "b"], [["a", "b"], ["b", "a"]])
    (pair,) = nums["measures"]["arrival_time"]["paired"]
    assert pair["wilcoxon"] is None and "MIN_PAIRS = 6" in pair["note"]
    assert any("fewer than 6 participants" in s and "5 pairs" in s for s in nums["limits"])
    six = report.analyse(table(crossover(A[:6], B[:6])), ["a", "b"], [["a", "b"], ["b", "a"]])
    (pair6,) = six["measures"]["arrival_time"]["paired"]
    diffs = [b - a for a, b in zip(A[:6], B[:6], strict=True)]
    assert pair6["wilcoxon"]["p"] == pytest.approx(float(stats.wilcoxon(diffs).pvalue), rel=1e-12)
    # 5 participants on two orders (3 and 2): not balanced.
    assert nums["orders"]["counts"] == {"a b": 3, "b a": 2}
    assert nums["orders"]["balanced"] is False
    assert any("not balanced" in s for s in nums["limits"])
    assert six["orders"]["balanced"] is True
    assert not any("not balanced" in s for s in six["limits"])


def test_a_design_row_no_one_got_is_unbalanced() -> None:
    rows = [r for r in crossover(A, B) if r["session"] in ("s0", "s2", "s4")]
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b"], ["b", "a"]])
    assert nums["orders"]["counts"] == {"a b": 3, "b a": 0}
    assert nums["orders"]["balanced"] is False
    random = report.analyse(table(rows), ["a", "b"], None)
    assert random["orders"]["balanced"] is None
    assert any("at random" in s for s in random["limits"])


def test_only_the_latest_finished_attempt_of_each_step_is_analysed() -> None:
    rows = crossover(A, B)
    # p00's first trial was interrupted at 50 s and repeated (the 100 s row).
    cut = {**rows[1], "trial": "cut", "state": "interrupted", "arrival_time": 50.0}
    rows[1] = {**rows[1], "attempt": 2, "repeat_of": "cut"}
    rows.insert(1, cut)
    # p01's second trial is still running.
    rows[6] = {**rows[6], "state": "running"}
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b"], ["b", "a"]])
    m = nums["measures"]["arrival_time"]
    assert sorted(m["values"]["a"]) == sorted(A[:1] + A[2:])  # p01's a (running) left out
    assert m["conditions"]["b"]["n"] == 7
    assert len(m["paired"][0]["pairs"]) == 6
    assert nums["interrupted"] == 1 and nums["repeated"] == 1
    assert any("1 trial(s) were interrupted" in s for s in nums["limits"])
    assert any("repeats of interrupted" in s for s in nums["limits"])


def test_repetitions_are_averaged_per_participant_and_missing_values_named() -> None:
    rows = []
    for i in range(6):
        s, p = f"s{i}", f"p{i}"
        for pos, (c, v) in enumerate((("a", 10.0 + i), ("b", 20.0), ("a", 12.0 + i),
                                      ("b", None if i == 0 else 30.0)), start=1):  # fmt: skip
            rows.append({"session": s, "participant": p, "condition": c, "position": pos,
                         "repetition": 1 + (pos > 2), "arrival_time": v})  # fmt: skip
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b", "a", "b"]])
    m = nums["measures"]["arrival_time"]
    pairs = {p["participant"]: p for p in m["paired"][0]["pairs"]}
    assert pairs["p1"]["a"] == 12.0 and pairs["p1"]["b"] == 25.0
    assert pairs["p0"]["b"] == 20.0  # the one value it has
    assert m["missing"] == 1 and m["conditions"]["b"]["n"] == 11
    assert any("no value for arrival_time" in s for s in nums["limits"])


def test_nothing_to_analyse_and_all_zero_differences() -> None:
    nums = report.analyse(table([]), ["a", "b"], [["a", "b"]])
    assert nums["analysed"] == 0 and nums["measures"]["arrival_time"]["conditions"]["a"]["n"] == 0
    assert any("nothing can be concluded" in s for s in nums["limits"])
    same = report.analyse(table(crossover([5.0] * 6, [5.0] * 6)), ["a", "b"])
    (pair,) = same["measures"]["arrival_time"]["paired"]
    assert pair["wilcoxon"] is None and "zero" in pair["note"]


def test_a_studys_report_takes_its_conditions_design_rows_items_and_title() -> None:
    from server.study import Study

    doc = {
        "name": "s",
        "title": "Two gains",
        "consent": "ok",
        "conditions": [{"name": "b", "scenario": "fast"}, {"name": "a", "scenario": "fast"}],
        "design": {"order": "latin-square", "repetitions": 1},
        "questionnaires": [
            {"name": "q1", "after": "trial", "nasa_tlx": True, "items": [
                {"kind": "likert", "name": "sure", "label": "Sure?"},
                {"kind": "text", "name": "note", "label": "Anything?"}]},
            {"name": "q2", "after": "study", "items": [
                {"kind": "likert", "name": "late", "label": "?"}]},
        ],
    }  # fmt: skip
    page = report.of_study(table(crossover(A, B)), Study.model_validate(doc), figures=False)
    data = json.loads(page.split('id="report-data">')[1].split("</script>")[0])
    assert data["title"] == "Two gains" and data["conditions"] == ["b", "a"]
    assert data["orders"]["design"] == ["b a", "a b"] and data["orders"]["balanced"] is False
    assert list(data["measures"]) == ["arrival_time", "input_variation", "tlx_raw", "sure"]
    (pair,) = data["measures"]["arrival_time"]["paired"]
    assert (pair["a"], pair["b"]) == ("b", "a")
    assert pair["difference"]["mean"] == pytest.approx(
        statistics.fmean([a - b for a, b in zip(A, B, strict=True)]), rel=1e-14
    )
    twice = {**doc, "design": {"order": "fixed", "repetitions": 2}}
    page = report.of_study(table(crossover(A, B)), Study.model_validate(twice), figures=False)
    assert '"design": ["b a b a"]' in page
    rand = {**doc, "design": {"order": "random"}}
    page = report.of_study(table(crossover(A, B)), Study.model_validate(rand), figures=False)
    assert '"design": null' in page and "at random" in page


def test_describe_of_no_one_and_two_values() -> None:
    assert report.describe([]) == {"n": 0, "mean": None, "sd": None, "ci": None, "median": None}
    assert report.describe([2.5]) == {"n": 1, "mean": 2.5, "sd": None, "ci": None, "median": 2.5}
    two = report.describe([1.0, 3.0])
    # t(0.975, 1) = 12.706...: the interval of two values is wide.
    assert two["sd"] == pytest.approx(2**0.5) and two["median"] == 2.0
    assert two["ci"] == pytest.approx([2.0 - 12.7062047361747, 2.0 + 12.7062047361747])
    assert report.number("") is None and report.number(None) is None
    assert report.number("1e-3") == 0.001


def test_scripted_sessions_and_attempts_left_empty() -> None:
    rows = crossover(A[:6], B[:6])
    for r in rows:
        if r["session"] in ("s1", "s2"):
            r["scripted"] = "true"
    rows[1] = {**rows[1], "attempt": None}  # an older export: no attempt column value
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b"], ["b", "a"]])
    assert nums["scripted_sessions"] == 2
    assert any("2 session(s) were scripted" in s for s in nums["limits"])
    assert nums["analysed"] == 12
    clean = report.analyse(table(crossover(A[:6], B[:6])), ["a", "b"], [["a", "b"], ["b", "a"]])
    assert clean["limits"] == [] and clean["scripted_sessions"] == 0


def test_an_order_outside_the_design_and_attempts_in_any_row_order() -> None:
    rows = crossover(A[:6], B[:6])
    # s0 repeated its first trial: the repeat (attempt 2) comes first in the file.
    first = rows[1]
    rows[1] = {**first, "attempt": 2, "repeat_of": "cut", "arrival_time": 101.0}
    rows.append({**first, "trial": "cut", "state": "finished", "arrival_time": 1.0})
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b"], ["b", "a"]])
    assert 1.0 not in nums["measures"]["arrival_time"]["values"]["a"]
    assert 101.0 in nums["measures"]["arrival_time"]["values"]["a"]
    # Three sessions on each design row, but a fourth order no row has: not balanced.
    odd = [
        *crossover(A[:6], B[:6]),
        {"session": "x", "participant": "px", "condition": "a", "position": 1},
        {"session": "x", "participant": "px", "condition": "a", "position": 2},
    ]
    nums = report.analyse(table(odd), ["a", "b"], [["a", "b"], ["b", "a"]])
    assert nums["orders"]["counts"] == {"a b": 3, "b a": 3, "a a": 1}
    assert nums["orders"]["balanced"] is False


def test_per_participant_values_the_title_and_a_practice_condition_of_its_own() -> None:
    rows = crossover(A[:6], B[:6])
    for r in rows:
        if r.get("practice") == "true":
            r["condition"] = "practice"
    nums = report.analyse(table(rows))
    assert nums["conditions"] == ["a", "b"] and nums["title"] == ""
    m = nums["measures"]["arrival_time"]
    assert m["participants"] == {
        "a": {f"p{i:02d}": A[i] for i in range(6)},
        "b": {f"p{i:02d}": B[i] for i in range(6)},
    }
    zero = report.analyse(table(crossover([5.0] * 6, [5.0] * 6)))
    assert zero["measures"]["arrival_time"]["paired"][0]["note"] == (
        "every difference is zero: no Wilcoxon test"
    )


def test_the_limits_are_stated_in_these_words() -> None:
    """Every limit at once, its counts read off the rows: 5 participants on rows of 3 and 2,
    one of them without an arrival (4 pairs), one trial interrupted and repeated in a
    scripted session."""
    rows = crossover(A[:5], B[:5])
    cut = {**rows[1], "trial": "cut", "state": "interrupted"}
    rows[1] = {**rows[1], "attempt": 2, "repeat_of": "cut", "scripted": "true"}
    rows.insert(1, cut)
    rows[3] = {**rows[3], "arrival_time": None}
    nums = report.analyse(table(rows), ["a", "b"], [["a", "b"], ["b", "a"]])
    assert nums["limits"] == [
        "The orders are not balanced (sessions with finished trials per order: a b: 3, "
        "b a: 2): a difference between conditions may be an effect of their order.",
        "Some comparisons have fewer than 6 participants with both conditions (4, 5 pairs): "
        "they get no Wilcoxon test, and their intervals are wide.",
        "1 trial(s) were interrupted (a server restart or a storage failure): they are not "
        "analysed, and a participant who repeated one saw the condition twice.",
        "1 trial(s) are repeats of interrupted ones: the repeat is analysed, with whatever "
        "the participant learned the first time.",
        "Some finished trials have no value for arrival_time (an arrival never reached, a "
        "questionnaire not answered): those means leave them out, which favours the trials "
        "that did arrive.",
        "1 session(s) were scripted (hrn operate): their numbers come from an operator "
        "model, not a person.",
    ]
    assert report.analyse(table([]), ["a"], None)["limits"] == [
        "No finished trial to analyse yet: nothing can be concluded.",
        "The orders were drawn at random, not balanced by design: read the order effects "
        "below before the differences.",
    ]
    none = report.analyse(table([]), ["a"], [["a"]])
    assert none["limits"] == ["No finished trial to analyse yet: nothing can be concluded."]
