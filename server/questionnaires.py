"""Questionnaires: the items a participant answers, checking the answers, scoring NASA-TLX.

In: a study's :class:`~server.study.Questionnaire` (the built-in NASA-TLX and the study's own
likert and text items), or the 15 pairwise comparisons of the weighted TLX; then the answers
a participant sent (a JSON object from item name to value). Out: the items as the page
renders them (:func:`items_of`, :func:`weight_items`), the answers checked and normalized
(:func:`check_answers`, or one :class:`AnswersInvalid` naming every bad item), the TLX
scores (:func:`tlx_scores`, :func:`tlx_weights`) and the answers ``hrn operate`` sends when
it is given none (:func:`midpoint_answers`). No I/O.

NASA-TLX (Hart & Staveland 1988; the NASA TLX paper-and-pencil manual): six subscales
``mental, physical, temporal, performance, effort, frustration`` (:data:`TLX_ITEMS`), each
rated 0..100 in steps of 5 (the 21 marks of the rating sheet), anchored Low -> High except
``performance``, anchored Good (0) -> Poor (100), so that a higher number is always more
workload. The raw TLX (``tlx_raw``) is the mean of the six ratings. The weighted TLX adds
the 15 pairwise comparisons (:data:`TLX_PAIRS`, ``"mental-physical"`` ... , each answered
with one of its two item names, the one that contributed more to the workload), once per
session; an item's weight is how often it was chosen (0..5, the six sum to 15) and
``tlx_weighted`` = sum(weight_i x rating_i) / 15.

Item JSON (what ``items_of`` gives and a step's ``data["items"]`` carries): ``name``,
``kind`` (``tlx``, ``likert``, ``text`` or ``pair``), ``label``, and by kind:
``tlx``: ``question``, ``definition``, ``min`` 0, ``max`` 100, ``step`` 5, ``anchors``
[low, high]; ``likert``: ``points`` (answers 1..points), ``anchors`` [low, high] when the
file gives them; ``text``: ``max_length`` (:data:`MAX_TEXT_ANSWER`); ``pair``: ``options``
[a, b] (item names) and ``option_labels`` (their titles).

Answer rules (every broken one is named, each as ``KIND: NAME: expected ..., got VALUE``):
every item answered and no other key; ``tlx``: an integer multiple of 5 from 0 to 100
(``52``, ``true`` and ``"50"`` are refused; ``50.0`` is taken as 50); ``likert``: an integer
from 1 to ``points``; ``text``: a string of at most MAX_TEXT_ANSWER characters; ``pair``:
one of its two options.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from server.errors import Invalid
from server.problems import Problem

if TYPE_CHECKING:  # the study's models import the TLX names from here
    from server.study import Questionnaire

#: The NASA-TLX subscales, in the manual's order: the item names, and ``tlx_<name>`` in
#: trials.csv.
TLX_ITEMS = ("mental", "physical", "temporal", "performance", "effort", "frustration")

#: Each subscale's title, the question of the rating sheet, the manual's definition and its
#: anchors (low end, high end).
TLX_SCALES: Mapping[str, Mapping[str, Any]] = {
    "mental": {
        "label": "Mental Demand",
        "question": "How mentally demanding was the task?",
        "definition": "How much mental and perceptual activity was required (e.g., "
        "thinking, deciding, calculating, remembering, looking, searching, etc.)? Was the "
        "task easy or demanding, simple or complex, exacting or forgiving?",
        "anchors": ("Low", "High"),
    },
    "physical": {
        "label": "Physical Demand",
        "question": "How physically demanding was the task?",
        "definition": "How much physical activity was required (e.g., pushing, pulling, "
        "turning, controlling, activating, etc.)? Was the task easy or demanding, slow or "
        "brisk, slack or strenuous, restful or laborious?",
        "anchors": ("Low", "High"),
    },
    "temporal": {
        "label": "Temporal Demand",
        "question": "How hurried or rushed was the pace of the task?",
        "definition": "How much time pressure did you feel due to the rate or pace at which "
        "the tasks or task elements occurred? Was the pace slow and leisurely or rapid and "
        "frantic?",
        "anchors": ("Low", "High"),
    },
    "performance": {
        "label": "Performance",
        "question": "How successful were you in accomplishing what you were asked to do?",
        "definition": "How successful do you think you were in accomplishing the goals of "
        "the task set by the experimenter (or yourself)? How satisfied were you with your "
        "performance in accomplishing these goals?",
        "anchors": ("Good", "Poor"),
    },
    "effort": {
        "label": "Effort",
        "question": "How hard did you have to work to accomplish your level of performance?",
        "definition": "How hard did you have to work (mentally and physically) to "
        "accomplish your level of performance?",
        "anchors": ("Low", "High"),
    },
    "frustration": {
        "label": "Frustration",
        "question": "How insecure, discouraged, irritated, stressed, and annoyed were you?",
        "definition": "How insecure, discouraged, irritated, stressed and annoyed versus "
        "secure, gratified, content, relaxed and complacent did you feel during the task?",
        "anchors": ("Low", "High"),
    },
}

#: The 15 pairwise comparisons of the weighted TLX, ``"mental-physical"`` ...: every pair of
#: TLX_ITEMS, the earlier item first.
TLX_PAIRS = tuple(f"{a}-{b}" for a, b in itertools.combinations(TLX_ITEMS, 2))

#: The name of the session's one step of pairwise comparisons (a reserved questionnaire
#: name).
TLX_WEIGHTS = "tlx-weights"

#: The question over each pair.
PAIR_LABEL = "Which of the two contributed more to the workload of the task?"

#: A TLX rating: 0..100 in steps of TLX_STEP.
TLX_MIN, TLX_MAX, TLX_STEP = 0, 100, 5

#: Most characters a text answer may have.
MAX_TEXT_ANSWER = 10_000


class AnswersInvalid(Invalid):
    """Answers that do not fit the items (HTTP 422): ``problems`` has one per bad item,
    ``field`` the item's name (``answers`` when the answers are not an object)."""

    def __init__(self, problems: Sequence[Problem], lines: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(lines))

    def detail(self) -> list[dict[str, Any]]:
        """One ``{"field", "value", "message"}`` per bad item (the 422 body's ``detail``)."""
        return [p.as_dict() for p in self.problems]


def tlx_items() -> list[dict[str, Any]]:
    """The six TLX rating items, as the page renders them."""
    return [
        {
            "name": name,
            "kind": "tlx",
            "label": scale["label"],
            "question": scale["question"],
            "definition": scale["definition"],
            "min": TLX_MIN,
            "max": TLX_MAX,
            "step": TLX_STEP,
            "anchors": list(scale["anchors"]),
        }
        for name, scale in TLX_SCALES.items()
    ]


def weight_items() -> list[dict[str, Any]]:
    """The 15 pairwise comparisons of the weighted TLX (the ``tlx-weights`` step)."""
    out = []
    for pair in TLX_PAIRS:
        a, b = pair.split("-")
        out.append(
            {
                "name": pair,
                "kind": "pair",
                "label": PAIR_LABEL,
                "options": [a, b],
                "option_labels": [TLX_SCALES[a]["label"], TLX_SCALES[b]["label"]],
            }
        )
    return out


def items_of(q: Questionnaire) -> list[dict[str, Any]]:
    """The items of one questionnaire step: the six TLX ratings (when ``nasa_tlx``), then
    the study's own items in the file's order. The pairwise comparisons of a weighted TLX
    are a step of their own (:func:`weight_items`)."""
    out = tlx_items() if q.nasa_tlx else []
    for item in q.items:
        if item.kind == "likert":
            entry: dict[str, Any] = {
                "name": item.name,
                "kind": "likert",
                "label": item.label,
                "points": item.points,
            }
            if item.anchors is not None:
                entry["anchors"] = list(item.anchors)
        else:
            entry = {
                "name": item.name,
                "kind": "text",
                "label": item.label,
                "max_length": MAX_TEXT_ANSWER,
            }
        out.append(entry)
    return out


def check_answers(items: Sequence[Mapping[str, Any]], answers: Any) -> dict[str, Any]:
    """The answers to ``items`` checked and normalized (in the items' order), or
    AnswersInvalid naming every item that is missing, unknown or out of its rule."""
    if not isinstance(answers, Mapping):
        msg = f"expected an object from item name to value, got {type(answers).__name__}"
        raise AnswersInvalid([Problem("answers", answers, msg)], [f"answers: {msg}"])
    problems: list[Problem] = []
    lines: list[str] = []
    out: dict[str, Any] = {}
    names = [str(item["name"]) for item in items]
    for item in items:
        name, kind = str(item["name"]), str(item["kind"])
        if name not in answers:
            expected = _expected(item)
            problems.append(Problem(name, None, f"missing: expected {expected}"))
            lines.append(f"{kind}: {name}: missing (expected {expected})")
            continue
        value = answers[name]
        good = _normalized(item, value)
        if good is None:
            expected = _expected(item)
            problems.append(Problem(name, value, f"expected {expected}"))
            lines.append(f"{kind}: {name}: expected {expected}, got {value!r}")
        else:
            out[name] = good[0]
    for key in answers:
        if key not in names:
            msg = f"unknown item (the items: {', '.join(names) or 'none'})"
            problems.append(Problem(str(key), answers[key], msg))
            lines.append(f"{key}: {msg}")
    if problems:
        raise AnswersInvalid(problems, lines)
    return out


def _expected(item: Mapping[str, Any]) -> str:
    kind = item["kind"]
    if kind == "tlx":
        return f"a multiple of {TLX_STEP} from {TLX_MIN} to {TLX_MAX}"
    if kind == "likert":
        return f"an integer from 1 to {item['points']}"
    if kind == "text":
        return f"a string of at most {MAX_TEXT_ANSWER} characters (MAX_TEXT_ANSWER)"
    a, b = item["options"]
    return f"{a!r} or {b!r}"


def _normalized(item: Mapping[str, Any], value: Any) -> tuple[Any] | None:
    """``(value,)`` normalized, or None when it breaks the item's rule."""
    kind = item["kind"]
    if kind == "text":
        ok = isinstance(value, str) and len(value) <= MAX_TEXT_ANSWER
        return (value,) if ok else None
    if kind == "pair":
        return (value,) if isinstance(value, str) and value in item["options"] else None
    number = _integer(value)
    if number is None:
        return None
    if kind == "tlx":
        ok = TLX_MIN <= number <= TLX_MAX and number % TLX_STEP == 0
    else:
        ok = 1 <= number <= int(item["points"])
    return (number,) if ok else None


def _integer(value: Any) -> int | None:
    """An int, or a float that is one (``50.0``); never a bool or a string."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        return int(value)
    return None


def tlx_weights(pair_answers: Mapping[str, Any]) -> dict[str, int]:
    """Each TLX item's weight: how many of the 15 comparisons chose it (0..5, sum 15).
    The answers are checked first (AnswersInvalid)."""
    chosen = check_answers(weight_items(), pair_answers)
    weights = dict.fromkeys(TLX_ITEMS, 0)
    for name in chosen.values():
        weights[name] += 1
    return weights


def tlx_scores(
    answers: Mapping[str, Any], weights: Mapping[str, int] | None = None
) -> dict[str, float]:
    """``tlx_mental`` ... ``tlx_frustration`` (the ratings), ``tlx_raw`` (their mean) and,
    when ``weights`` are given, ``tlx_weighted`` = sum(weight x rating) / 15."""
    ratings = {name: float(answers[name]) for name in TLX_ITEMS}
    out = {f"tlx_{name}": ratings[name] for name in TLX_ITEMS}
    out["tlx_raw"] = sum(ratings.values()) / len(TLX_ITEMS)
    if weights is not None:
        total = sum(weights[name] for name in TLX_ITEMS)
        if total != len(TLX_PAIRS):
            raise Invalid(
                f"tlx weights: expected weights that sum to {len(TLX_PAIRS)} (one per pair), "
                f"got {dict(weights)} (sum {total})"
            )
        out["tlx_weighted"] = sum(weights[n] * ratings[n] for n in TLX_ITEMS) / total
    return out


def midpoint_answers(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """An answer to every item at its midpoint: tlx 50, likert (points + 1) // 2, text "",
    pair its first option (what ``hrn operate`` sends without ``--answers``)."""
    out: dict[str, Any] = {}
    for item in items:
        kind = item["kind"]
        if kind == "tlx":
            out[item["name"]] = (TLX_MIN + TLX_MAX) // 2
        elif kind == "likert":
            out[item["name"]] = (int(item["points"]) + 1) // 2
        elif kind == "text":
            out[item["name"]] = ""
        else:
            out[item["name"]] = item["options"][0]
    return out


def answer_columns(questionnaires: Sequence[Questionnaire]) -> list[str]:
    """The answer columns of trials.csv for a study's questionnaires: ``tlx_mental`` ...
    ``tlx_frustration``, ``tlx_raw`` when a questionnaire after each trial has the TLX (and
    ``tlx_weighted`` when it is weighted), then the own items of the ``after = "trial"``
    questionnaires by their names, in the file's order."""
    after_trial = [q for q in questionnaires if q.after == "trial"]
    out: list[str] = []
    for q in after_trial:
        if q.nasa_tlx:
            out += [f"tlx_{name}" for name in TLX_ITEMS] + ["tlx_raw"]
            out += ["tlx_weighted"] if q.weighted else []
    return out + [item.name for q in after_trial for item in q.items]
