"""The report of a study: its conditions compared across participants, as one self-contained
HTML page (``hrn study report``, ``GET /api/studies/{name}/report``).

What flows through it: ``trials.csv`` (:mod:`server.dataset`) as text, the study's condition
names and the design's order rows in; :func:`analyse` makes the numbers (a JSON-ready dict),
:mod:`server.figures.study` draws them, :func:`server.reportpage.render` writes the page,
which carries the same numbers in a ``<script type="application/json" id="report-data">``
block.

What is analysed: the finished, non-practice trials, the latest attempt of each step (a
session's trial at one position). Per measure (:data:`MEASURES` present in the table, then
the study's own numeric items) and condition: n, the mean with its 95% confidence interval
(Student's t), the median. Per pair of conditions (a, b), the within-participant difference
b - a of each participant's mean (over repetitions) in each: its mean with a 95% interval,
its median, and the Wilcoxon signed-rank test (``scipy.stats.wilcoxon``, two-sided) when
there are at least :data:`MIN_PAIRS` pairs. Per position in the session (order effects): n,
mean with interval, and the mean of each condition at that position. The page says what the
data cannot support: too few pairs, unbalanced orders, trials interrupted or repeated,
missing values.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from itertools import combinations
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import stats

from server import reportpage
from server.dataset import ID_COLUMNS
from server.identify import STUDY_COLUMNS

if TYPE_CHECKING:
    from server.study import Study

#: The measures a report analyses, in order, when trials.csv has them.
MEASURES = (
    "arrival_time",
    "z_arrival_time",
    "final_max_error",
    "final_z_error",
    "input_integral",
    "input_variation",
    "input_reversals",
    "passivity_excess",
    "tracking_rms",
    *STUDY_COLUMNS,
    "tlx_mental",
    "tlx_physical",
    "tlx_temporal",
    "tlx_performance",
    "tlx_effort",
    "tlx_frustration",
    "tlx_raw",
    "tlx_weighted",
)
#: Units of the measures (the others have none).
UNITS = {
    "arrival_time": "s",
    "z_arrival_time": "s",
    "final_max_error": "m",
    "final_z_error": "m",
    "input_integral": "m",
    "input_variation": "m/s",
    "passivity_excess": "m^2",
    "tracking_rms": "m",
    "op_gain": "1/s",
    "op_delay": "s",
    "op_lag": "s",
    "op_vaf": "%",
    "passive_band_upper": "rad/s",
    "shortage": "1/s",
    "strict_index": "1/s",
    "min_supply": "m^2/s",
}
#: Columns of trials.csv that are not measures: which trial of which session a row is.
NOT_MEASURES = frozenset(ID_COLUMNS)
#: Fewest within-participant pairs for a Wilcoxon signed-rank test.
MIN_PAIRS = 6
#: Level of every confidence interval.
CONFIDENCE = 0.95

Row = dict[str, str]


def read_csv(text: str) -> tuple[list[str], list[Row]]:
    """trials.csv text as (columns, rows of text cells)."""
    reader = csv.DictReader(io.StringIO(text))
    rows = list(reader)
    return list(reader.fieldnames or []), rows


def number(text: str | None) -> float | None:
    """A cell as a number, None when empty."""
    if text is None or text == "":
        return None
    return float(text)


def analysed(rows: Sequence[Row]) -> list[Row]:
    """The rows a report analyses: finished, not practice, the latest attempt of each
    (session, position)."""
    latest: dict[tuple[str, str], Row] = {}
    for r in rows:
        if r["practice"] == "true":
            continue
        key = (r["session"], r["position"])
        have = latest.get(key)
        if have is None or int(r["attempt"] or 1) > int(have["attempt"] or 1):
            latest[key] = r
    return [r for r in latest.values() if r["state"] == "finished"]


def measures_of(columns: Sequence[str], items: Sequence[str] = ()) -> list[str]:
    """The measures of a table: :data:`MEASURES` it has, then the study's numeric ``items``
    that it has."""
    return [m for m in MEASURES if m in columns] + [
        i for i in items if i in columns and i not in MEASURES
    ]


def describe(values: Sequence[float]) -> dict[str, Any]:
    """n, mean, standard deviation, the mean's 95% t interval (None below 2 values), median."""
    n = len(values)
    if n == 0:
        return {"n": 0, "mean": None, "sd": None, "ci": None, "median": None}
    a = np.asarray(values, dtype=np.float64)
    mean = float(a.mean())
    if n < 2:
        return {"n": 1, "mean": mean, "sd": None, "ci": None, "median": float(np.median(a))}
    sd = float(a.std(ddof=1))
    half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1)) * sd / math.sqrt(n)
    return {
        "n": n,
        "mean": mean,
        "sd": sd,
        "ci": [mean - half, mean + half],
        "median": float(np.median(a)),
    }


def per_participant(rows: Sequence[Row], measure: str, condition: str) -> dict[str, float]:
    """Each participant's mean of ``measure`` in ``condition`` (over repetitions), among
    the rows where it has a value."""
    values: dict[str, list[float]] = {}
    for r in rows:
        v = number(r.get(measure))
        if r["condition"] == condition and v is not None:
            values.setdefault(r["participant"], []).append(v)
    return {p: float(np.mean(vs)) for p, vs in values.items()}


def paired(rows: Sequence[Row], measure: str, a: str, b: str) -> dict[str, Any]:
    """The within-participant difference b - a: each pair, their description, and the
    Wilcoxon signed-rank test when there are at least MIN_PAIRS pairs."""
    va, vb = per_participant(rows, measure, a), per_participant(rows, measure, b)
    people = sorted(set(va) & set(vb))
    diffs = [vb[p] - va[p] for p in people]
    out: dict[str, Any] = {
        "a": a,
        "b": b,
        "pairs": [
            {"participant": p, "a": va[p], "b": vb[p], "difference": d}
            for p, d in zip(people, diffs, strict=True)
        ],
        "difference": describe(diffs),
        "wilcoxon": None,
        "note": None,
    }
    if len(diffs) < MIN_PAIRS:
        out["note"] = f"{len(diffs)} pairs: the Wilcoxon test needs MIN_PAIRS = {MIN_PAIRS}"
    elif not any(diffs):
        out["note"] = "every difference is zero: no Wilcoxon test"
    else:
        res = stats.wilcoxon(diffs)
        out["wilcoxon"] = {"statistic": float(res.statistic), "p": float(res.pvalue)}
    return out


def by_position(
    rows: Sequence[Row], measure: str, conditions: Sequence[str]
) -> list[dict[str, Any]]:
    """The measure at each position of the sessions (order effects): described, and the mean
    of each condition there."""
    positions = sorted({int(r["position"]) for r in rows if r["position"]})
    out = []
    for pos in positions:
        here = [r for r in rows if r["position"] == str(pos)]
        values = [v for r in here if (v := number(r.get(measure))) is not None]
        means = {}
        for c in conditions:
            vs = [
                v for r in here if r["condition"] == c and (v := number(r.get(measure))) is not None
            ]
            means[c] = float(np.mean(vs)) if vs else None
        out.append({"position": pos, **describe(values), "conditions": means})
    return out


def orders_of(rows: Sequence[Row]) -> dict[str, list[str]]:
    """Each session's order of conditions (non-practice trials, by position)."""
    seen: dict[str, dict[int, str]] = {}
    for r in rows:
        if r["practice"] != "true" and r["position"]:
            seen.setdefault(r["session"], {})[int(r["position"])] = r["condition"]
    return {s: [c for _, c in sorted(by.items())] for s, by in seen.items()}


def analyse(
    text: str,
    conditions: Sequence[str] | None = None,
    rows_of_design: Sequence[Sequence[str]] | None = None,
    items: Sequence[str] = (),
    title: str = "",
) -> dict[str, Any]:
    """The numbers of a report from trials.csv ``text``. ``conditions``: their names in the
    study's order (else as they first appear); ``rows_of_design``: the design's order rows,
    repetitions included (None for a random order); ``items``: the study's own numeric
    items."""
    columns, all_rows = read_csv(text)
    rows = analysed(all_rows)
    names = (
        list(conditions)
        if conditions
        else list(dict.fromkeys(r["condition"] for r in all_rows if r["practice"] != "true"))
    )
    measures = measures_of(columns, items)
    sessions = orders_of(rows)
    numbers: dict[str, Any] = {
        "title": title,
        "conditions": names,
        "sessions": len({r["session"] for r in all_rows}),
        "participants": len({r["participant"] for r in rows}),
        "trials": len(all_rows),
        "analysed": len(rows),
        "practice": sum(r["practice"] == "true" for r in all_rows),
        "interrupted": sum(r["state"] == "interrupted" for r in all_rows),
        "repeated": sum(bool(r["repeat_of"]) for r in all_rows),
        "scripted_sessions": len({r["session"] for r in all_rows if r["scripted"] == "true"}),
        "orders": _order_counts(sessions, rows_of_design),
        "min_pairs": MIN_PAIRS,
        "confidence": CONFIDENCE,
        "measures": {},
    }
    for m in measures:
        values = {
            c: [v for r in rows if r["condition"] == c and (v := number(r.get(m))) is not None]
            for c in names
        }
        numbers["measures"][m] = {
            "unit": UNITS.get(m),
            "values": values,
            "participants": {c: per_participant(rows, m, c) for c in names},
            "conditions": {c: describe(values[c]) for c in names},
            "missing": sum(number(r.get(m)) is None for r in rows),
            "paired": [paired(rows, m, a, b) for a, b in combinations(names, 2)],
            "positions": by_position(rows, m, names),
        }
    numbers["limits"] = limits(numbers)
    return numbers


def _order_counts(
    sessions: Mapping[str, Sequence[str]], design: Sequence[Sequence[str]] | None
) -> dict[str, Any]:
    counts: dict[str, int] = {}
    for order in sessions.values():
        key = " ".join(order)
        counts[key] = counts.get(key, 0) + 1
    expected = [" ".join(r) for r in design] if design is not None else None
    if expected is not None:
        for key in expected:
            counts.setdefault(key, 0)
    values = [counts[k] for k in (expected if expected is not None else counts)]
    unexpected = sorted(set(counts) - set(expected)) if expected is not None else []
    balanced = bool(values) and len(set(values)) == 1 and not unexpected
    return {
        "counts": counts,
        "design": expected,
        "balanced": balanced if expected is not None else None,
    }


def limits(numbers: Mapping[str, Any]) -> list[str]:
    """What the data cannot support, one sentence each."""
    out = []
    if numbers["analysed"] == 0:
        out.append("No finished trial to analyse yet: nothing can be concluded.")
    orders = numbers["orders"]
    if orders["design"] is not None and not orders["balanced"]:
        shown = ", ".join(f"{k or '(none)'}: {v}" for k, v in orders["counts"].items())
        out.append(
            "The orders are not balanced (sessions with finished trials per order: "
            f"{shown}): a difference between conditions may be an effect of their order."
        )
    elif orders["design"] is None:
        out.append(
            "The orders were drawn at random, not balanced by design: read the order "
            "effects below before the differences."
        )
    few = sorted(
        {
            len(p["pairs"])
            for m in numbers["measures"].values()
            for p in m["paired"]
            if len(p["pairs"]) < MIN_PAIRS
        }
    )
    if few:
        out.append(
            f"Some comparisons have fewer than {MIN_PAIRS} participants with both conditions "
            f"({', '.join(map(str, few))} pairs): they get no Wilcoxon test, and their "
            "intervals are wide."
        )
    if numbers["interrupted"]:
        out.append(
            f"{numbers['interrupted']} trial(s) were interrupted (a server restart or a storage "
            "failure): they are not analysed, and a participant who repeated one saw the "
            "condition twice."
        )
    if numbers["repeated"]:
        out.append(
            f"{numbers['repeated']} trial(s) are repeats of interrupted ones: the repeat is "
            "analysed, with whatever the participant learned the first time."
        )
    missing = [m for m, v in numbers["measures"].items() if v["missing"]]
    if missing:
        out.append(
            "Some finished trials have no value for "
            + ", ".join(missing)
            + " (an arrival never reached, a questionnaire not answered): those means "
            "leave them out, which favours the trials that did arrive."
        )
    if numbers["scripted_sessions"]:
        out.append(
            f"{numbers['scripted_sessions']} session(s) were scripted (hrn operate): "
            "their numbers come from an operator model, not a person."
        )
    return out


def report(
    text: str,
    conditions: Sequence[str] | None = None,
    rows_of_design: Sequence[Sequence[str]] | None = None,
    items: Sequence[str] = (),
    title: str = "",
    figures: bool = True,
) -> str:
    """The whole page from trials.csv ``text`` (arguments as :func:`analyse`)."""
    numbers = analyse(text, conditions, rows_of_design, items, title)
    drawn = {}
    if figures:
        from server.figures.study import measure_png

        drawn = {
            m: measure_png(m, v)
            for m, v in numbers["measures"].items()
            if any(v["values"].values())  # nothing to draw without a value
        }
    return reportpage.render(numbers, drawn)


def of_study(text: str, study: Study, figures: bool = True) -> str:
    """The page of a study's trials.csv ``text``: its conditions in the file's order, the
    design's order rows (repetitions included; none for a random order), its Likert items,
    its title."""
    from server.design import order_for, order_rows

    rows = None
    if study.design.order != "random":
        rows = [order_for(study, r, 0) for r in range(len(order_rows(study)))]
    likert = [
        item.name
        for q in study.questionnaires
        if q.after == "trial"
        for item in q.items
        if item.kind == "likert"
    ]
    names = [c.name for c in study.conditions]
    return report(text, names, rows, likert, study.title, figures)
