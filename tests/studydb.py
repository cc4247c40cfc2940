"""A trial database with study sessions in it, for the dataset and report tests: real trials
(simulated headless, stored through the recorder as the server stores them) tied to sessions,
steps and answers written with SQL into the session tables (``server.tables``), as
``server.sessions`` writes them."""

from __future__ import annotations

import json
import sqlite3
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server import export, headless, tables
from server.operator import with_operator
from server.recorder import Recorder, TrialRecord
from server.scenario import Scenario
from tests.servers import FAST

#: A study as ``Study.model_dump(mode="json")`` gives it: two conditions, a practice,
#: NASA-TLX and a Likert item after each trial.
DOC: dict[str, Any] = {
    "name": "demo",
    "title": "Demo study",
    "description": "two gains",
    "consent": "Yes?",
    "instructions": ["Drag."],
    "conditions": [
        {"name": "slow", "scenario": "fast", "overrides": {}, "operator": None},
        {"name": "quick", "scenario": "fast", "overrides": {}, "operator": None},
    ],
    "design": {
        "order": "latin-square",
        "repetitions": 1,
        "practice": "slow",
        "seed": 0,
        "assignment": "balanced",
        "stale_after": 3600.0,
    },
    "questionnaires": [
        {
            "name": "q0",
            "after": "trial",
            "nasa_tlx": True,
            "weighted": False,
            "items": [
                {"kind": "likert", "name": "sure", "label": "How sure were you?", "points": 7}
            ],
        }
    ],
}


@dataclass
class Made:
    """A trial made for a session step."""

    id: str
    n: int
    rows: np.ndarray
    summary: dict[str, Any]


@dataclass
class StudyDb:
    """A database file with a recorder to store trials and a connection for the rest."""

    path: Path
    recorder: Recorder = field(init=False)
    numbers: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.recorder = Recorder(self.path)
        self.recorder.flush()
        with self.connect() as c:
            tables.create(c)

    def connect(self) -> sqlite3.Connection:
        return sqlite3.connect(self.path, isolation_level=None)

    def close(self) -> None:
        self.recorder.close()

    def session(
        self,
        participant: str,
        order: list[str],
        row: int | None = 0,
        state: str = "finished",
        scripted: bool = False,
        doc: dict[str, Any] = DOC,
        sid: str | None = None,
    ) -> str:
        study = doc["name"]
        number = self.numbers[study] = self.numbers.get(study, 0) + 1
        sid = sid or f"s{number:02d}-{uuid.uuid4().hex[:6]}"
        now = time.time()
        with self.connect() as c:
            c.execute(
                "INSERT INTO sessions VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    sid,
                    study,
                    json.dumps(doc),
                    participant,
                    "tok",
                    row,
                    number,
                    json.dumps(order),
                    state,
                    0,
                    int(scripted),
                    now,
                    now + 1.5,
                ),
            )
        return sid

    def step(
        self, session: str, idx: int, kind: str, spec: dict[str, Any], state: str = "done"
    ) -> None:
        with self.connect() as c:
            c.execute(
                "INSERT INTO steps VALUES (?, ?, ?, ?, ?, NULL, NULL)",
                (session, idx, kind, state, json.dumps({"kind": kind, **spec})),
            )

    def trial(
        self,
        session: str,
        step: int,
        condition: str,
        gain: float = 1.0,
        state: str = "finished",
        attempt: int = 1,
        repeat_of: str | None = None,
        duration: float = 0.5,
        participant: str = "p",
        timing: dict[str, Any] | None = None,
    ) -> Made:
        """A real trial: FAST simulated headless for ``duration`` s by a proportional
        operator of ``gain``, stored as the server stores it (``state`` finished: with its
        summary; interrupted: samples only; created: nothing), with ``timing`` if given."""
        sc = with_operator(Scenario.parse(FAST), f"proportional:gain={gain}")
        result = headless.run(sc, duration=duration)
        tid = uuid.uuid4().hex[:12]
        n = sc.robots.count
        self.recorder.create_trial(
            TrialRecord(
                id=tid,
                created=time.time(),
                scenario_name="fast",
                scenario=sc.resolved().model_dump(mode="json"),
                overrides={},
                participant=participant,
                condition=condition,
                operator=None,
                autostart=False,
                token=uuid.uuid4().hex,
                observer_token=uuid.uuid4().hex,
                n=n,
                state=state,
            )
        )
        if state != "created":
            self.recorder.samples(tid, 0, result.rows)
        if state == "finished":
            self.recorder.update_trial(tid, summary=export.summary_json(result.summary))
        if timing is not None:
            self.recorder.update_trial(tid, timing=timing)
        self.recorder.flush()
        with self.connect() as c:
            c.execute(
                "INSERT INTO session_trials VALUES (?, ?, ?, ?, ?)",
                (tid, session, step, attempt, repeat_of),
            )
            c.execute(
                "UPDATE steps SET trial = ? WHERE session = ? AND idx = ?", (tid, session, step)
            )
        return Made(tid, n, result.rows, result.summary)

    def answer(
        self,
        session: str,
        step: int,
        trial: str | None,
        values: dict[str, Any],
        questionnaire: str = "q0",
    ) -> None:
        with self.connect() as c:
            for item, value in values.items():
                c.execute(
                    "INSERT INTO answers VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (session, step, questionnaire, trial, item, json.dumps(value), time.time()),
                )


TLX = {
    "mental": 40,
    "physical": 10,
    "temporal": 55,
    "performance": 20,
    "effort": 60,
    "frustration": 5,
}


def full_session(
    db: StudyDb,
    participant: str,
    order: list[str],
    gains: dict[str, float],
    row: int = 0,
    tlx: dict[str, int] | None = None,
    sure: int = 4,
) -> tuple[str, dict[str, Made]]:
    """A finished session of DOC: consent, instructions, practice + questionnaire, then each
    condition of ``order`` with its questionnaire, done. The trials' operator gain per
    condition is ``gains``; returns the session and its trials by condition (practice:
    ``"practice"``)."""
    sid = db.session(participant, order, row=row)
    db.step(sid, 0, "consent", {})
    db.step(sid, 1, "instructions", {})
    db.step(sid, 2, "practice", {"condition": "slow", "practice": True})
    made = {"practice": db.trial(sid, 2, "slow", gain=0.5, participant=participant)}
    db.step(
        sid,
        3,
        "questionnaire",
        {"questionnaire": "q0", "practice": True, "for_step": 2, "condition": "slow"},
    )
    db.answer(sid, 3, made["practice"].id, {**TLX, "sure": 1})
    idx = 4
    for pos, cond in enumerate(order, start=1):
        db.step(sid, idx, "trial", {"condition": cond, "position": pos, "repetition": 1})
        made[cond] = db.trial(sid, idx, cond, gain=gains[cond], participant=participant)
        db.step(
            sid,
            idx + 1,
            "questionnaire",
            {"questionnaire": "q0", "for_step": idx, "condition": cond, "position": pos},
        )
        db.answer(sid, idx + 1, made[cond].id, {**(tlx or TLX), "sure": sure})
        idx += 2
    db.step(sid, idx, "done", {}, state="current")
    return sid, made
