"""Sessions: one participant's walk through a study, step by step, stored with the trials.

A session is made at enrolment (:meth:`Sessions.enrol`): the design's order row the
balanced assignment gives (the row used least among the study's sessions that count:
finished ones, and active ones updated within ``design.stale_after`` s), the condition
order of that row, and every step (``server.design.session_steps``), the first one current.
Its state is ``active`` until the ``done`` step is reached (``finished``), the consent is
declined (``declined``: nothing else is recorded) or the experimenter abandons it
(``abandoned``).

A post to the current step (:meth:`Sessions.post`) completes it and moves on; a trial
step's trial is created when the step is reached (never autostarted), starts when the
participant is connected and ready (or when the experimenter starts it), and when it ends
``finished`` the session moves on by itself: a task awaits the trial's end, and the same
reconciliation (:meth:`Sessions.settle`) runs on every read and at startup, so a missed
event or a restart cannot lose a step. A trial that ends ``interrupted`` (the server
stopped, the storage failed) leaves its step ``interrupted`` and current: a post of
``{"repeat": true}`` makes a new attempt, recorded in ``session_trials`` with the trial it
repeats.

Everything is stored through the recorder's writer thread, one transaction per change
(:meth:`Sessions._commit`): what a post answers is on disk.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import secrets
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any

from server import sessionstore as store
from server.design import next_order, order_rows, session_steps
from server.errors import Conflict, HrnError, NotFound, Unavailable
from server.questionnaires import check_answers
from server.recorder import Recorder
from server.registry import Trials
from server.scenario import Scenario
from server.steps import (
    SessionRecord,
    StepRecord,
    counting,
    counts,
    plan,
    step_view,
)
from server.steps import progress as progress_of
from server.study import Condition, Study
from server.trial import LiveTrial

log = logging.getLogger(__name__)

#: A participant's reads refresh the session's ``updated`` at most this often (s).
TOUCH_EVERY = 5.0
#: Trial states after which a trial never runs again.
ENDED = frozenset({"finished", "interrupted"})

Job = store.Job
#: What a post of each kind stores, for the error that says it could not.
WHAT = {
    "accept": "accept consent",
    "decline": "decline consent",
    "next": "complete the instructions",
    "answer": "store the answers",
}
#: A session id's length (hex digits), and the random bytes of a session link's token.
ID_DIGITS = 12
TOKEN_BYTES = 24


class Sessions:
    """The sessions of one server.

    Parameters
    ----------
    recorder : Recorder
        The trial database: sessions are stored beside the trials.
    trials : Trials
        The server's trials: a session's trials are made and started through it.
    scenarios : callable (name) -> Scenario
        Resolves a condition's scenario name (NotFound or ScenarioError when it cannot).
    """

    def __init__(
        self, recorder: Recorder, trials: Trials, scenarios: Callable[[str], Scenario]
    ) -> None:
        self.recorder = recorder
        self.trials = trials
        self.scenarios = scenarios
        self._locks: dict[str, asyncio.Lock] = {}
        self._watching: dict[str, LiveTrial] = {}
        self._tasks: set[asyncio.Task[None]] = set()

    # -- reads ------------------------------------------------------------------------------

    def get(self, session: str) -> SessionRecord:
        """The session as stored; NotFound when there is none of that id."""
        conn = self.recorder.reader()
        try:
            found = store.read(conn, session)
        finally:
            conn.close()
        if found is None:
            raise NotFound(f"no session with id {session!r}")
        return found

    def token_of(self, session: str) -> str | None:
        """The token of the session's link, or None when there is no such session."""
        conn = self.recorder.reader()
        try:
            row = conn.execute(store.SQL_TOKEN, (session,)).fetchone()
        finally:
            conn.close()
        return None if row is None else str(row[0])

    def ids(self, study: str | None = None, state: str | None = None) -> list[str]:
        """Session ids, by study then enrolment number, filtered by study and state."""
        conn = self.recorder.reader()
        try:
            rows = conn.execute(store.SQL_IDS, (study, state)).fetchall()
        finally:
            conn.close()
        return [str(r[0]) for r in rows]

    def attempts(self, session: str) -> dict[str, tuple[int, str | None]]:
        """Every trial the session made: its attempt (1, 2 ...) and the trial it repeats."""
        conn = self.recorder.reader()
        try:
            rows = conn.execute(store.SQL_ATTEMPTS, (session,)).fetchall()
        finally:
            conn.close()
        return {r[0]: (r[1], r[2]) for r in rows}

    def view(self, session: SessionRecord) -> dict[str, Any]:
        """The session as the API shows it (``GET /api/sessions/{id}``)."""
        attempts = self.attempts(session.id)
        study = Study.model_validate(session.study_doc)
        steps = []
        for step in session.steps:
            extra: dict[str, Any] = {}
            if step.runs_trial:
                extra["operator"] = _condition(study, step).operator
                if step.trial is not None:  # stored with its session_trials row
                    extra["attempt"], extra["repeat_of"] = attempts[step.trial]
                    if step.index == session.current and session.state == "active":
                        extra.update(self._trial_link(step.trial))
            steps.append(step_view(step, extra))
        return {
            "id": session.id,
            "study": session.study,
            "participant": session.participant,
            "number": session.number,
            "row": session.row,
            "order": session.conditions,
            "state": session.state,
            "current": steps[session.current],
            "steps": steps,
            "progress": progress_of(session),
            "scripted": session.scripted,
            "created": session.created,
            "updated": session.updated,
        }

    def _trial_link(self, trial: str) -> dict[str, Any]:
        """What the participant's page needs to join the current step's trial."""
        live, rec = self._in_memory(trial), self.recorder.trial(trial)
        return {
            "trial_state": self._trial_state(trial),
            "participant_token": None if rec is None else rec.token,
            "websocket": f"/ws/trials/{trial}",
            "participant_connected": live is not None and live.participant is not None,
        }

    # -- enrolment --------------------------------------------------------------------------

    async def enrol(self, study: Study, participant: str) -> SessionRecord:
        """A new session of ``study`` for ``participant``, its order row given by balanced
        assignment (in the writer's transaction, so two enrolments at once never take the
        same count). Conflict when the participant has a session that counts already."""
        sid, token = uuid.uuid4().hex[:ID_DIGITS], secrets.token_urlsafe(TOKEN_BYTES)
        now, doc = time.time(), study.model_dump_json()
        outcome: dict[str, Any] = {}

        def job(c: sqlite3.Connection) -> None:
            rows = c.execute(store.SQL_OF_STUDY, (study.name,)).fetchall()
            stale_after = study.design.stale_after
            for r in rows:
                if r[4] == participant and counting(r[2], r[3], now, stale_after):
                    outcome["taken"] = (r[0], r[2])
                    return
            number = len(rows) + 1
            used = counts(
                len(order_rows(study)), [(r[1], r[2], r[3]) for r in rows], now, stale_after
            )
            row, order = next_order(study, used, number)
            specs = session_steps(study, order)
            c.execute(
                store.SQL_NEW_SESSION,
                (
                    sid,
                    study.name,
                    doc,
                    participant,
                    token,
                    row,
                    number,
                    json.dumps(order),
                    now,
                    now,
                ),
            )
            c.executemany(
                store.SQL_NEW_STEP,
                [
                    (sid, i, spec.kind, "pending" if i else "current", json.dumps(spec.as_dict()))
                    for i, spec in enumerate(specs)
                ],
            )

        await self._commit(job, f"enrol {participant!r} in study {study.name!r}")
        if "taken" in outcome:
            other, state = outcome["taken"]
            raise Conflict(
                f"participant {participant!r} has a session of study {study.name!r} that "
                f"counts already: {other} ({state}); abandon it first to enrol them again"
            )
        return await self.settle(sid)

    # -- the state machine ------------------------------------------------------------------

    def _lock(self, session: str) -> asyncio.Lock:
        return self._locks.setdefault(session, asyncio.Lock())

    async def settle(self, session: str) -> SessionRecord:
        """Bring the session up to date with its trials (the reconciliation every read and
        the startup run): a current trial step with no trial gets one, a trial that ended
        ``finished`` completes its step and the session moves on, one that ended
        ``interrupted`` leaves its step ``interrupted``."""
        async with self._lock(session):
            return await self._settle(session)

    async def _settle(self, session: str) -> SessionRecord:
        s = self.get(session)
        for _ in range(len(s.steps) + 1):  # each turn completes a step or returns
            if s.state != "active":
                return s
            step = s.step
            if step.kind == "done":
                await self._commit(store.finish(s.id, step.index, time.time()), "finish a session")
            elif not step.runs_trial:
                return s
            elif step.trial is None:
                await self._attempt(s, step, repeat_of=None)
            else:
                state = self._trial_state(step.trial)
                if state == "finished":
                    await self._commit(store.advance(s, time.time()), "complete a trial step")
                elif state == "interrupted" and step.state != "interrupted":
                    await self._commit(
                        store.set_step(s.id, step.index, "interrupted"), "mark a trial interrupted"
                    )
                else:
                    if state not in ENDED:
                        self._watch(s.id, step.trial)
                    return s
            s = self.get(session)
        return s

    async def post(self, session: str, index: int, body: Mapping[str, Any]) -> SessionRecord:
        """Complete step ``index`` of the session with ``body`` (see :func:`server.steps.plan`
        for what each kind of step takes)."""
        async with self._lock(session):
            s = await self._settle(session)
            action = plan(s, index, body)
            step, now = s.step, time.time()
            if action.kind == "ready":
                await self._ready(s, step)
            elif action.kind == "repeat":
                if step.state != "interrupted":
                    raise Conflict(
                        f"step {step.index} ({step.kind}): trial {step.trial} is "
                        f"{self._trial_state(str(step.trial))}, not interrupted; only an "
                        "interrupted trial is repeated"
                    )
                await self._attempt(s, step, repeat_of=step.trial)
            else:
                if action.kind == "decline":
                    job = store.decline(s, now)
                elif action.kind == "answer":
                    job = store.answer(
                        s, check_answers(step.spec["data"]["items"], action.answers), now
                    )
                else:  # accept, next
                    job = store.advance(s, now, scripted=action.scripted)
                await self._commit(job, f"{WHAT[action.kind]} (step {index} of session {s.id})")
            return await self._settle(session)

    async def _ready(self, s: SessionRecord, step: StepRecord) -> None:
        """The participant is ready: start the step's trial (its socket must be open)."""
        trial = str(step.trial)  # set: the settle before made it
        if step.state == "interrupted":
            raise Conflict(
                f'trial {trial} was interrupted: post {{"repeat": true}} to step '
                f"{step.index} to run it again"
            )
        live = self.trials.live(trial)
        state = self._trial_state(trial)
        if live is None or state != "created":
            raise Conflict(f"trial {trial} is {state}: only a created trial is started")
        if live.participant is None:
            raise Conflict(
                f"connect to the trial first: trial {trial} has no participant connected "
                f"(/ws/trials/{trial}?role=participant&token=...); 'ready' starts it then"
            )
        await live.begin()  # on robots: DriverUnavailable (503) names the driver and why
        self.touch(s.id, force=True)

    async def _attempt(self, s: SessionRecord, step: StepRecord, repeat_of: str | None) -> None:
        """Create the trial of a trial step (a first attempt, or a repeat of ``repeat_of``)."""
        study = Study.model_validate(s.study_doc)
        cond = _condition(study, step)
        scenario, overrides = study.scenario_for(cond, self.scenarios)
        live = await self.trials.create(
            scenario, cond.scenario, overrides, s.participant, cond.name, None, False
        )
        sid, idx, trial, now = s.id, step.index, live.id, time.time()

        def job(c: sqlite3.Connection) -> None:
            (made,) = c.execute(store.SQL_MADE, (sid, idx)).fetchone()
            c.execute(store.SQL_NEW_ATTEMPT, (trial, sid, idx, made + 1, repeat_of))
            c.execute(store.SQL_STEP_TRIAL, (trial, sid, idx))
            c.execute(store.SQL_TOUCH, (now, sid))

        await self._commit(job, "record a session's trial")

    async def abandon(self, session: str) -> SessionRecord:
        """The experimenter gives the session up: ``abandoned`` (it stops counting for
        assignment), and its trial, if one is live, is stopped."""
        async with self._lock(session):
            s = self.get(session)
            if s.state != "active":
                raise Conflict(
                    f"session {session} is {s.state}: only an active session is abandoned"
                )
            sid, now = s.id, time.time()

            def job(c: sqlite3.Connection) -> None:
                c.execute(store.SQL_SESSION_STATE, ("abandoned", now, sid))

            await self._commit(job, f"abandon session {sid}")
            trial = s.step.trial
            live = self.trials.live(trial) if trial is not None else None
            if live is not None and live.state not in ENDED:
                await asyncio.to_thread(live.stop)
            return self.get(session)

    def touch(self, session: str, force: bool = False) -> None:
        """The participant was active: refresh ``updated`` (at most every TOUCH_EVERY s
        unless ``force``), so an active session keeps counting for assignment."""
        now = time.time()
        if not force:
            with contextlib.suppress(NotFound):
                if now - self.get(session).updated < TOUCH_EVERY:
                    return
        self.recorder.submit(lambda c: c.execute(store.SQL_TOUCH, (now, session)))

    async def resume(self) -> None:
        """At startup: settle every active session (a trial the previous process left
        running is ``interrupted`` now, and its step offers a repeat)."""
        for sid in self.ids(state="active"):
            try:
                await self.settle(sid)
            except HrnError as exc:
                log.error("session %s: cannot resume: %s", sid, exc)

    async def close(self) -> None:
        """Stop waiting for trials (before the server interrupts them on its way out: the
        next start settles those sessions)."""
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError):
                await task

    # -- trials -----------------------------------------------------------------------------

    def _in_memory(self, trial: str) -> LiveTrial | None:
        for live in self.trials.all_live():
            if live.id == trial:
                return live
        return None

    def _trial_state(self, trial: str) -> str | None:
        live = self._in_memory(trial)
        if live is not None:
            return live.state
        rec = self.recorder.trial(trial)
        return None if rec is None else rec.state

    def _watch(self, session: str, trial: str) -> None:
        """Settle the session when its live trial ends (once per live trial object)."""
        live = self._in_memory(trial)
        if live is None or self._watching.get(trial) is live:
            return
        self._watching[trial] = live
        task = asyncio.get_running_loop().create_task(
            self._await_end(session, live), name=f"session-{session}-{trial}"
        )
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _await_end(self, session: str, live: LiveTrial) -> None:
        ended = asyncio.ensure_future(live.finished.wait())
        waits: set[asyncio.Future[Any]] = {ended}
        if live.finished_task is not None:  # cancelled when an idle trial is evicted
            waits.add(live.finished_task)
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        finally:
            ended.cancel()
            if self._watching.get(live.id) is live:
                del self._watching[live.id]
        if live.finished.is_set():
            try:
                await self.settle(session)
            except HrnError as exc:
                log.error("session %s: after trial %s ended: %s", session, live.id, exc)

    # -- storing ----------------------------------------------------------------------------

    async def _commit(self, job: Job, what: str) -> None:
        """Run ``job`` in the writer's transaction and wait until it is on disk: 503/507
        when the database cannot store it (and nothing of it is kept for later)."""
        self.recorder.require_writable(what)
        stored = threading.Event()
        self.recorder.submit(job, after=stored.set, retry=False)
        try:
            await asyncio.to_thread(self.recorder.flush)
        except RuntimeError:  # this job's failure (or another's), reported to the next flush
            log.exception("%s: a write failed", what)
        if not stored.is_set():
            self.recorder.require_writable(what)
            raise Unavailable(f"cannot {what}: it was not stored in {self.recorder.path}")


def _condition(study: Study, step: StepRecord) -> Condition:
    """The condition a trial step runs (``Study.condition`` finds an inline practice too)."""
    return study.condition(step.spec["condition"])
