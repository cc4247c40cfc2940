"""The design of a study: the orders of its conditions, who gets which, and a session's steps.

In: a validated :class:`~server.study.Study`, and for assignment how many counting sessions
each order row has (the query of which sessions count is the session store's). Out: the
order rows (:func:`order_rows`, Williams squares from :func:`williams`), the row the next
participant gets (:func:`assign_row`), that participant's condition order with repetitions
(:func:`order_for`), and the steps of the session (:func:`session_steps`). No I/O.

Orders:
  ``fixed``        one row, the file's order of the conditions.
  ``latin-square`` a Williams design: k rows for an even number k of conditions, 2k for an
                   odd k; each row a permutation, each condition once in each position per
                   k rows, and every ordered pair (a, b), a != b, adjacent (a just before b)
                   equally often over the rows: balanced for first-order carry-over.
  ``random``       no rows: session n gets the permutation drawn by
                   ``numpy.random.default_rng([seed, n]).permutation(k)``.
  With ``repetitions = r`` the order is the row r times over (A B A B).

Assignment (``balanced``): the next participant gets the row with the fewest counting
sessions, the lowest such row on a tie, so that 2m participants of a two-condition study get
each order m times. Which sessions count is the store's rule (finished ones, and active ones
seen within ``design.stale_after`` s).

Steps, in order: ``consent``; ``instructions`` (one step with every page; none when the
study has no pages); ``practice`` (when the design has one) followed by the ``after =
"trial"`` questionnaires, marked practice; for each position p (1-based) of the order: a
``trial`` (its condition, position p, repetition r: the 1-based count of that condition so
far) followed by one ``questionnaire`` step per ``after = "trial"`` questionnaire (with the
trial's condition, position and repetition, and ``for_step`` its index); the ``after =
"study"`` questionnaires; when a questionnaire is weighted, one ``questionnaire`` step named
``tlx-weights`` with the 15 pairwise comparisons; ``done``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from server.errors import Invalid
from server.questionnaires import TLX_WEIGHTS, items_of, weight_items
from server.study import Study

StepKind = Literal["consent", "instructions", "practice", "trial", "questionnaire", "done"]

#: The kinds of step, in the order a session meets them.
STEP_KINDS: tuple[StepKind, ...] = (
    "consent",
    "instructions",
    "practice",
    "trial",
    "questionnaire",
    "done",
)


def williams(k: int) -> list[list[int]]:
    """A Williams design for k conditions: k rows for even k, 2k for odd k (the rows and
    their mirror images), each a permutation of range(k), every ordered pair of distinct
    conditions adjacent equally often. ``williams(1) == [[0]]``: one row."""
    if k < 1:
        raise Invalid(f"a Williams design needs at least 1 condition, got k = {k}")
    # The first row 0, 1, k-1, 2, k-2, ...; row r adds r to each (mod k).
    first, low, high = [0], 1, k - 1
    while len(first) < k:
        first.append(low)
        low += 1
        if len(first) < k:
            first.append(high)
            high -= 1
    rows = [[(c + r) % k for c in first] for r in range(k)]
    if k % 2 and k > 1:  # one condition: its mirror is itself
        rows += [row[::-1] for row in rows]
    return rows


def order_rows(study: Study) -> list[list[str]]:
    """The design's order rows as condition names: ``fixed`` one row (the file's order),
    ``latin-square`` the Williams rows, ``random`` none (each session draws its own)."""
    names = [c.name for c in study.conditions]
    if study.design.order == "fixed":
        return [names]
    if study.design.order == "latin-square":
        return [[names[i] for i in row] for row in williams(len(names))]
    return []


def order_for(study: Study, row: int | None, session_number: int) -> list[str]:
    """The condition names session ``session_number`` (1-based) gets on ``row``, its
    repetitions included (the row ``repetitions`` times over). ``random``: row is None and
    the permutation is drawn from ``default_rng([seed, session_number])``."""
    names = [c.name for c in study.conditions]
    if study.design.order == "random":
        if row is not None:
            raise Invalid(f"a random order has no rows, got row {row}")
        if session_number < 0:
            raise Invalid(f"a session number is >= 0, got {session_number}")
        rng = np.random.default_rng([study.design.seed, session_number])
        base = [names[int(i)] for i in rng.permutation(len(names))]
    else:
        rows = order_rows(study)
        if row is None or not 0 <= row < len(rows):
            raise Invalid(
                f"a {study.design.order} order of {len(names)} conditions has rows 0 to "
                f"{len(rows) - 1}, got row {row}"
            )
        base = rows[row]
    return base * study.design.repetitions


def assign_row(n_rows: int, used: Sequence[int]) -> int:
    """The row the next participant gets: the one with the fewest counting sessions
    (``used[r]``), the lowest row on a tie."""
    if n_rows < 1 or len(used) != n_rows:
        raise Invalid(f"expected a count for each of {n_rows} >= 1 rows, got {list(used)}")
    return min(range(n_rows), key=lambda r: (used[r], r))


def row_counts(n_rows: int, rows: Iterable[int | None]) -> list[int]:
    """How many of the given sessions' rows (None: a random order's) fall on each row."""
    counts = [0] * n_rows
    for r in rows:
        if r is not None and 0 <= r < n_rows:
            counts[r] += 1
    return counts


def next_order(
    study: Study, used: Sequence[int], session_number: int
) -> tuple[int | None, list[str]]:
    """The row and the order of the next session: balanced over the rows for ``fixed`` and
    ``latin-square`` (``used`` has one count per row of :func:`order_rows`), drawn for
    ``random`` (``used`` is ignored)."""
    if study.design.order == "random":
        return None, order_for(study, None, session_number)
    row = assign_row(len(order_rows(study)), used)
    return row, order_for(study, row, session_number)


@dataclass(frozen=True)
class StepSpec:
    """One step of a session: what it is and what its page shows.

    ``condition``, ``position`` (1-based in the order) and ``repetition`` (1-based count of
    that condition) are set on trial steps and on the questionnaires after them (the
    practice has its condition only); ``questionnaire`` is a questionnaire step's name and
    ``for_step`` the index of the trial step it is about; ``data`` is what the page shows
    (``text`` of the consent, ``pages`` of the instructions, ``scenario`` of a trial,
    ``items`` of a questionnaire: see server/questionnaires.py)."""

    kind: StepKind
    condition: str | None = None
    position: int | None = None
    repetition: int | None = None
    practice: bool = False
    questionnaire: str | None = None
    for_step: int | None = None
    data: Mapping[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["data"] = dict(self.data)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StepSpec:
        """The step of an ``as_dict`` (as stored in the steps table)."""
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


def session_steps(study: Study, order: Sequence[str]) -> list[StepSpec]:
    """The steps of a session of ``study`` whose conditions come in ``order`` (repetitions
    included, as :func:`order_for` gives it)."""
    after_trial = [q for q in study.questionnaires if q.after == "trial"]
    steps = [StepSpec("consent", data={"title": study.title, "text": study.consent})]
    if study.instructions:
        steps.append(StepSpec("instructions", data={"pages": list(study.instructions)}))

    def trial_and_questionnaires(step: StepSpec) -> None:
        index = len(steps)
        steps.append(step)
        for q in after_trial:
            steps.append(
                StepSpec(
                    "questionnaire",
                    condition=step.condition,
                    position=step.position,
                    repetition=step.repetition,
                    practice=step.practice,
                    questionnaire=q.name,
                    for_step=index,
                    data={"items": items_of(q)},
                )
            )

    practice = study.practice_condition()
    if practice is not None:
        trial_and_questionnaires(
            StepSpec(
                "practice",
                condition=practice.name,
                practice=True,
                data={"scenario": practice.scenario},
            )
        )
    seen: dict[str, int] = {}
    for position, name in enumerate(order, start=1):
        condition = study.condition(name)
        seen[name] = seen.get(name, 0) + 1
        trial_and_questionnaires(
            StepSpec(
                "trial",
                condition=name,
                position=position,
                repetition=seen[name],
                data={"scenario": condition.scenario},
            )
        )
    for q in study.questionnaires:
        if q.after == "study":
            steps.append(
                StepSpec("questionnaire", questionnaire=q.name, data={"items": items_of(q)})
            )
    if any(q.weighted for q in study.questionnaires):
        steps.append(
            StepSpec("questionnaire", questionnaire=TLX_WEIGHTS, data={"items": weight_items()})
        )
    steps.append(StepSpec("done"))
    return steps
