"""A session's steps, sans-I/O: the stored rows as records, what a post to a step asks for,
and how a session is shown.

In: the rows of ``sessions`` and ``steps`` (``server.tables``), and a request's body. Out:
:class:`SessionRecord` and :class:`StepRecord`, the :class:`Action` a post to the current
step asks for (or the error that names what is wrong with it), and the JSON views of the
API. :mod:`server.sessions` does the storing and the trials.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from server.errors import Conflict, Invalid
from server.problems import Problem

SessionState = Literal["active", "finished", "declined", "abandoned"]
StepState = Literal["pending", "current", "done", "interrupted", "declined", "skipped"]
#: Session states, as the API's filter takes them.
SESSION_STATES: tuple[SessionState, ...] = ("active", "finished", "declined", "abandoned")
#: The kinds of step that run a trial.
TRIAL_KINDS = frozenset({"practice", "trial"})


class StepError(Invalid):
    """A post whose body does not fit its step (HTTP 422); ``problems`` names each field."""

    def __init__(self, problems: Sequence[Problem]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(str(p) for p in self.problems))

    def detail(self) -> list[dict[str, Any]]:
        return [p.as_dict() for p in self.problems]


@dataclass(frozen=True)
class StepRecord:
    """One row of ``steps``."""

    index: int
    kind: str
    state: str
    spec: dict[str, Any]
    trial: str | None = None
    completed: float | None = None

    @property
    def runs_trial(self) -> bool:
        return self.kind in TRIAL_KINDS


@dataclass(frozen=True)
class SessionRecord:
    """One row of ``sessions`` and its steps, in order."""

    id: str
    study: str
    study_doc: dict[str, Any]
    participant: str
    token: str
    row: int | None
    number: int
    conditions: list[str]
    state: str
    current: int
    scripted: bool
    created: float
    updated: float
    steps: list[StepRecord] = field(default_factory=list)

    @property
    def step(self) -> StepRecord:
        """The current step."""
        return self.steps[self.current]


def session_record(row: sqlite3.Row, steps: Sequence[sqlite3.Row]) -> SessionRecord:
    """A ``sessions`` row and its ``steps`` rows (any order) as a record."""
    return SessionRecord(
        id=row["id"],
        study=row["study"],
        study_doc=json.loads(row["study_doc"]),
        participant=row["participant"],
        token=row["token"],
        row=row["row"],
        number=row["number"],
        conditions=json.loads(row["conditions"]),
        state=row["state"],
        current=row["current"],
        scripted=bool(row["scripted"]),
        created=row["created"],
        updated=row["updated"],
        steps=sorted(
            (
                StepRecord(
                    index=s["idx"],
                    kind=s["kind"],
                    state=s["state"],
                    spec=json.loads(s["spec"]),
                    trial=s["trial"],
                    completed=s["completed"],
                )
                for s in steps
            ),
            key=lambda s: s.index,
        ),
    )


# -- what a post to a step asks for -----------------------------------------------------------


@dataclass(frozen=True)
class Action:
    """What a post to the current step does: ``accept`` (consent, ``scripted`` rides
    along), ``decline``, ``next`` (instructions), ``answer`` (``answers`` as they arrived),
    ``ready`` (start the trial) or ``repeat`` (a new attempt of an interrupted trial)."""

    kind: Literal["accept", "decline", "next", "answer", "ready", "repeat"]
    scripted: bool = False
    answers: Mapping[str, Any] = field(default_factory=dict)


#: The fields each kind of step takes in a post.
FIELDS: dict[str, tuple[str, ...]] = {
    "consent": ("accept", "scripted"),
    "instructions": (),
    "questionnaire": ("answers",),
    "practice": ("ready", "repeat"),
    "trial": ("ready", "repeat"),
}


def wrong_step(session: SessionRecord, index: int) -> Conflict:
    """The 409 of a post to a step that is not the current one."""
    step = session.step
    return Conflict(
        f"step {index} is not the current step; the current step is {step.index} ({step.kind})"
    )


def plan(session: SessionRecord, index: int, body: Mapping[str, Any]) -> Action:
    """What a post of ``body`` to step ``index`` of ``session`` asks for: 409 (Conflict)
    when the session is over or ``index`` is not its current step, 422 (StepError) naming
    every field that does not fit the step."""
    if session.state != "active":
        raise Conflict(
            f"session {session.id} is {session.state}: its steps take no more posts"
            + (
                f" (the current step is {session.current}, {session.step.kind})"
                if session.steps
                else ""
            )
        )
    if index != session.current:
        raise wrong_step(session, index)
    step = session.step
    allowed = FIELDS.get(step.kind)
    if allowed is None:
        raise Conflict(f"step {index} ({step.kind}): there is nothing to post to it")
    problems = [
        Problem(
            name,
            value,
            f"not a field of a {step.kind} step; it takes "
            + (", ".join(allowed) if allowed else "an empty body {}"),
        )
        for name, value in body.items()
        if name not in allowed
    ]
    if problems:
        raise StepError(problems)
    if step.kind == "consent":
        accept, scripted = body.get("accept"), body.get("scripted", False)
        if not isinstance(accept, bool):
            problems.append(Problem("accept", accept, "expected true (consent) or false (decline)"))
        if not isinstance(scripted, bool):
            problems.append(Problem("scripted", scripted, "expected true or false"))
        if problems:
            raise StepError(problems)
        if accept:
            return Action("accept", scripted=bool(scripted))
        return Action("decline")
    if step.kind == "instructions":
        return Action("next")
    if step.kind == "questionnaire":
        answers = body.get("answers")
        if not isinstance(answers, dict):
            raise StepError(
                [Problem("answers", answers, "expected an object from item name to answer")]
            )
        return Action("answer", answers=answers)
    # practice, trial
    ready, repeat = body.get("ready"), body.get("repeat")
    if ready is True and repeat is None:
        return Action("ready")
    if repeat is True and ready is None:
        return Action("repeat")
    raise StepError(
        [
            Problem(
                "ready" if ready is not None else "repeat" if repeat is not None else "body",
                dict(body),
                'expected {"ready": true} (start the trial) or {"repeat": true} (repeat an '
                "interrupted trial)",
            )
        ]
    )


# -- balanced assignment ----------------------------------------------------------------------


def counting(state: str, updated: float, now: float, stale_after: float) -> bool:
    """Whether a session counts for balanced assignment: finished ones do, active ones
    while updated within ``stale_after`` s of ``now``; declined and abandoned ones never."""
    return state == "finished" or (state == "active" and now - updated <= stale_after)


def counts(
    n_rows: int, sessions: Sequence[tuple[int | None, str, float]], now: float, stale_after: float
) -> list[int]:
    """Sessions per order row that count (:func:`counting`), of ``sessions`` as (row, state,
    updated) triples. Rows outside ``range(n_rows)`` (a random order's None, a study edited
    since) are left out."""
    used = [0] * n_rows
    for row, state, updated in sessions:
        if row is not None and 0 <= row < n_rows and counting(state, updated, now, stale_after):
            used[row] += 1
    return used


# -- views -------------------------------------------------------------------------------------


def progress(session: SessionRecord) -> dict[str, int]:
    """``{trial: i, trials: n}``: of the n trial steps (practice not counted), the i-th is
    the latest one reached (0 before the first)."""
    trials = [s.index for s in session.steps if s.kind == "trial"]
    return {
        "trial": sum(1 for i in trials if i <= session.current),
        "trials": len(trials),
    }


def step_view(step: StepRecord, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A step as the API shows it: its spec's fields, then ``index``, ``kind``, ``state``
    and ``trial`` (a trial step's latest attempt), then ``extra`` (attempt, repeat_of,
    participant_token, trial_state...)."""
    view: dict[str, Any] = {
        **step.spec,
        "index": step.index,
        "kind": step.kind,
        "state": step.state,
    }
    if step.runs_trial:
        view["trial"] = step.trial
    view.update(extra or {})
    return view


def summary_view(session: SessionRecord) -> dict[str, Any]:
    """A session in a list: who, where it is, how far."""
    return {
        "id": session.id,
        "study": session.study,
        "participant": session.participant,
        "number": session.number,
        "row": session.row,
        "order": session.conditions,
        "state": session.state,
        "current": session.current,
        "current_kind": session.step.kind if session.steps else None,
        "progress": progress(session),
        "scripted": session.scripted,
        "created": session.created,
        "updated": session.updated,
    }
