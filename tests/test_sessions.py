"""The session state machine in-process (server/sessions.py, server/steps.py): a real
Recorder on a SQLite file in a tmp dir, real trials (kinematic, a fraction of a second), no
HTTP. What a participant and an experimenter do through the routes, step by step."""

from __future__ import annotations

import asyncio
import contextlib
import json
import sqlite3
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from server.broadcast import Client
from server.errors import Conflict, Invalid, NotFound
from server.questionnaires import TLX_ITEMS, TLX_PAIRS
from server.recorder import Recorder
from server.registry import Trials
from server.scenario import Scenario
from server.sessions import Sessions
from server.steps import SessionRecord, StepError, counts, plan, progress
from server.study import Study, load_study
from tests.servers import FAST

SHORT = {"sim.duration": 0.2}


def resolve(name: str) -> Scenario:
    if name != "fast":
        raise NotFound(f"no scenario named {name!r}")
    return Scenario.parse(FAST)


def study(**over: Any) -> Study:
    doc: dict[str, Any] = {
        "name": "quick",
        "title": "Quick",
        "consent": "Do you agree?",
        "instructions": ["Drag the dot.", "Then wait."],
        "conditions": [
            {"name": "a", "scenario": "fast", "overrides": SHORT},
            {"name": "b", "scenario": "fast", "overrides": {**SHORT, "channel.delay": 0.2}},
        ],
        "design": {"order": "latin-square", "practice": "a"},
        "questionnaires": [{"after": "trial", "nasa_tlx": True}],
    }
    for key, value in over.items():
        doc[key] = {**doc[key], **value} if isinstance(value, dict) else value
    return load_study(doc, "test", resolve)


@dataclass
class Harness:
    recorder: Recorder
    trials: Trials
    sessions: Sessions
    db: Path

    def rows(self, sql: str, *args: Any) -> list[tuple[Any, ...]]:
        self.recorder.flush()
        with contextlib.closing(sqlite3.connect(self.db)) as conn:
            return list(conn.execute(sql, args).fetchall())

    async def walk_to(self, sid: str, kind: str) -> SessionRecord:
        """Post what each step takes (trials started by the experimenter) until the current
        step is of ``kind``."""
        s = self.sessions.get(sid)
        while s.step.kind != kind:
            s = await self.complete(s)
        return s

    async def complete(self, s: SessionRecord) -> SessionRecord:
        step = s.step
        if step.kind == "consent":
            return await self.sessions.post(s.id, step.index, {"accept": True})
        if step.kind == "instructions":
            return await self.sessions.post(s.id, step.index, {})
        if step.kind == "questionnaire":
            items = step.spec["data"]["items"]
            answers = {i["name"]: 50 if i["kind"] == "tlx" else i["options"][0] for i in items}
            return await self.sessions.post(s.id, step.index, {"answers": answers})
        return await self.run_trial(s)

    async def run_trial(self, s: SessionRecord) -> SessionRecord:
        """Start the current trial as the experimenter would, and wait for the session to
        move on by itself."""
        live = self.trials.live(s.step.trial or "")
        assert live is not None
        live.start()
        return await self.until(s.id, lambda n: n.current != s.current)

    async def until(
        self, sid: str, ok: Callable[[SessionRecord], bool], timeout: float = 20.0
    ) -> SessionRecord:
        end = time.monotonic() + timeout
        while True:
            s = self.sessions.get(sid)
            if ok(s):
                return s
            assert time.monotonic() < end, f"session {sid} stays at {s.current} ({s.state})"
            await asyncio.sleep(0.02)


@contextlib.asynccontextmanager
async def harness(tmp: Path) -> AsyncIterator[Harness]:
    recorder = Recorder(tmp / "hrn.db")
    trials = Trials(recorder)
    sessions = Sessions(recorder, trials, resolve)
    try:
        yield Harness(recorder, trials, sessions, tmp / "hrn.db")
    finally:
        await sessions.close()
        await trials.shutdown()
        recorder.close()


def run(tmp: Path, body: Callable[[Harness], Awaitable[None]]) -> None:
    async def main() -> None:
        async with harness(tmp) as h:
            await body(h)

    asyncio.run(main())


async def _noop(*_: Any) -> None:
    return None


def participant() -> Client:
    return Client("participant", _noop, _noop)


# -- enrolment and balanced assignment ---------------------------------------------------------


def test_four_enrolments_give_each_latin_square_row_twice(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        got = [await h.sessions.enrol(study(), f"p{i}") for i in range(1, 5)]
        assert [s.row for s in got] == [0, 1, 0, 1]
        assert [s.conditions for s in got] == [["a", "b"], ["b", "a"]] * 2
        assert [s.number for s in got] == [1, 2, 3, 4]
        kinds = [st.kind for st in got[0].steps]
        assert kinds == [
            "consent",
            "instructions",
            "practice",
            "questionnaire",
            "trial",
            "questionnaire",
            "trial",
            "questionnaire",
            "done",
        ]
        assert [st.state for st in got[0].steps] == ["current"] + ["pending"] * 8
        trial_steps = [st for st in got[1].steps if st.kind == "trial"]
        assert [st.spec["condition"] for st in trial_steps] == ["b", "a"]

    run(tmp_path, body)


def test_three_conditions_fill_the_six_williams_rows_once_each(tmp_path: Path) -> None:
    three = {"conditions": [*study().model_dump()["conditions"], {"name": "c", "scenario": "fast"}]}

    async def body(h: Harness) -> None:
        got = [await h.sessions.enrol(study(**three), f"p{i}") for i in range(6)]
        assert sorted(s.row for s in got if s.row is not None) == list(range(6))
        assert len({tuple(s.conditions) for s in got}) == 6

    run(tmp_path, body)


def test_an_abandoned_session_stops_counting(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        p1 = await h.sessions.enrol(study(), "p1")
        p2 = await h.sessions.enrol(study(), "p2")
        p3 = await h.sessions.enrol(study(), "p3")
        assert [p1.row, p2.row, p3.row] == [0, 1, 0]
        await h.sessions.abandon(p1.id)
        # Counting: row 0 has p3, row 1 has p2: a tie, the lowest row.
        p4 = await h.sessions.enrol(study(), "p4")
        assert p4.row == 0
        await h.sessions.abandon(p2.id)
        p5 = await h.sessions.enrol(study(), "p5")
        assert p5.row == 1 and p5.number == 5

    run(tmp_path, body)


def test_a_declined_session_stops_counting(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        p1 = await h.sessions.enrol(study(), "p1")
        await h.sessions.post(p1.id, 0, {"accept": False})
        assert (await h.sessions.enrol(study(), "p2")).row == 0

    run(tmp_path, body)


def test_a_stale_active_session_stops_counting(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        quick = study(design={"stale_after": 1.0})
        p1 = await h.sessions.enrol(quick, "p1")
        assert (await h.sessions.enrol(quick, "p2")).row == 1
        await asyncio.sleep(1.2)
        h.sessions.touch(p1.id, force=True)  # p1 is still there; p2 went quiet
        p3 = await h.sessions.enrol(quick, "p3")
        assert p3.row == 1

    run(tmp_path, body)


def test_counts_take_finished_and_fresh_active_sessions_only() -> None:
    sessions = [
        (0, "finished", 0.0),
        (0, "active", 95.0),
        (1, "active", 80.0),  # stale at now = 100, stale_after = 10
        (1, "abandoned", 100.0),
        (1, "declined", 100.0),
        (None, "finished", 100.0),
        (5, "finished", 100.0),  # a row the design does not have (any more)
        (1, "active", 90.0),  # exactly stale_after old: still counts
    ]
    assert counts(2, sessions, now=100.0, stale_after=10.0) == [2, 1]
    assert counts(0, sessions, now=100.0, stale_after=10.0) == []


def test_a_participant_with_a_counting_session_is_refused(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        first = await h.sessions.enrol(study(), "p1")
        with pytest.raises(Conflict, match=f"'p1' has a session .* {first.id} \\(active\\)"):
            await h.sessions.enrol(study(), "p1")
        other = await h.sessions.enrol(study(name="other"), "p1")  # another study: fine
        assert other.number == 1
        await h.sessions.abandon(first.id)
        again = await h.sessions.enrol(study(), "p1")
        assert again.number == 2

    run(tmp_path, body)


def test_a_random_order_has_no_row_and_follows_the_seed(tmp_path: Path) -> None:
    from server.design import order_for

    async def body(h: Harness) -> None:
        rnd = study(design={"order": "random", "seed": 7})
        got = [await h.sessions.enrol(rnd, f"p{i}") for i in range(4)]
        assert all(s.row is None for s in got)
        assert [s.conditions for s in got] == [order_for(rnd, None, n) for n in range(1, 5)]

    run(tmp_path, body)


# -- the steps ---------------------------------------------------------------------------------


def test_a_wrong_step_is_409_naming_the_current_step(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(), "p1")
        msg = "step 3 is not the current step; the current step is 0 (consent)"
        with pytest.raises(Conflict) as err:
            await h.sessions.post(s.id, 3, {"accept": True})
        assert str(err.value) == msg
        s = await h.sessions.post(s.id, 0, {"accept": True})
        with pytest.raises(Conflict, match=r"step 0 is not .* the current step is 1 \(instr"):
            await h.sessions.post(s.id, 0, {"accept": True})
        assert h.sessions.get(s.id).current == 1

    run(tmp_path, body)


def test_a_body_that_does_not_fit_its_step_is_422_naming_the_field(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(), "p1")
        for bad, field in (
            ({}, "accept"),
            ({"accept": "yes"}, "accept"),
            ({"accept": True, "scripted": 1}, "scripted"),
            ({"accept": True, "answers": {}}, "answers"),
        ):
            with pytest.raises(StepError) as err:
                await h.sessions.post(s.id, 0, bad)
            assert [p["field"] for p in err.value.detail()] == [field], bad
        s = await h.sessions.post(s.id, 0, {"accept": True})
        with pytest.raises(StepError, match="ready: not a field of a instructions step"):
            await h.sessions.post(s.id, 1, {"ready": True})
        s = await h.sessions.post(s.id, 1, {})
        for bad in ({}, {"ready": False}, {"ready": True, "repeat": True}):
            with pytest.raises(StepError, match='expected \\{"ready": true\\}'):
                await h.sessions.post(s.id, 2, bad)
        assert h.sessions.get(s.id).current == 2

    run(tmp_path, body)


def test_declining_records_nothing_beyond_the_decline(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(), "p1")
        s = await h.sessions.post(s.id, 0, {"accept": False})
        assert s.state == "declined" and s.current == 0
        assert [st.state for st in s.steps] == ["declined"] + ["skipped"] * 8
        assert h.rows("SELECT * FROM trials") == []
        assert h.rows("SELECT * FROM answers") == []
        assert h.rows("SELECT * FROM session_trials") == []
        with pytest.raises(Conflict, match="is declined: its steps take no more posts"):
            await h.sessions.post(s.id, 0, {"accept": True})
        with pytest.raises(Conflict, match="only an active session is abandoned"):
            await h.sessions.abandon(s.id)

    run(tmp_path, body)


def test_reaching_a_trial_step_creates_its_trial_not_started(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(), "p1")
        assert h.rows("SELECT * FROM trials") == []
        s = await h.walk_to(s.id, "practice")
        trial = s.step.trial
        assert trial is not None and s.step.state == "current"
        rec = h.recorder.trial(trial)
        assert rec is not None and rec.state == "created" and not rec.autostart
        assert (rec.participant, rec.condition, rec.scenario_name) == ("p1", "a", "fast")
        assert rec.overrides == SHORT and rec.scenario["sim"]["duration"] == 0.2
        assert h.rows("SELECT trial, step, attempt, repeat_of FROM session_trials") == [
            (trial, 2, 1, None)
        ]
        again = await h.sessions.settle(s.id)  # settling again makes no second trial
        assert again.step.trial == trial and len(h.rows("SELECT id FROM trials")) == 1
        assert len(h.sessions._tasks) == 1  # and one wait for its end, not two

    run(tmp_path, body)


def test_ready_starts_the_trial_once_the_participant_is_connected(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "practice")
        trial = s.step.trial or ""
        with pytest.raises(Conflict, match=f"^connect to the trial first: trial {trial} has"):
            await h.sessions.post(s.id, 2, {"ready": True})
        live = h.trials.live(trial)
        assert live is not None and live.state == "created"
        live.join(participant())
        before = s.updated
        s = await h.sessions.post(s.id, 2, {"ready": True})
        assert live.state == "running" and s.current == 2
        h.recorder.flush()
        assert h.sessions.get(s.id).updated > before  # ready is activity too
        with pytest.raises(Conflict, match=f"trial {trial} is running: only a created"):
            await h.sessions.post(s.id, 2, {"ready": True})
        # The trial ends: the session moves on by itself, no read needed.
        await live.finished.wait()
        s = await h.until(s.id, lambda n: n.current == 3)
        assert s.steps[2].state == "done" and s.steps[2].completed is not None
        assert live.id not in h.sessions._watching  # its end was seen: nothing kept
        assert s.step.kind == "questionnaire" and s.step.state == "current"

    run(tmp_path, body)


def test_answers_are_checked_naming_each_bad_item_and_stored_with_their_trial(
    tmp_path: Path,
) -> None:
    async def body(h: Harness) -> None:
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "questionnaire")
        practice = s.steps[2].trial
        bad = {"mental": 52, "physical": 10, "temporal": True, "bogus": 1}
        with pytest.raises(Invalid) as err:
            await h.sessions.post(s.id, 3, {"answers": bad})
        fields = [p["field"] for p in err.value.detail()]  # type: ignore[attr-defined]
        assert set(fields) == {
            "mental",
            "temporal",
            "performance",
            "effort",
            "frustration",
            "bogus",
        }
        with pytest.raises(StepError, match="answers: expected an object"):
            await h.sessions.post(s.id, 3, {"answers": [1, 2]})
        assert h.rows("SELECT * FROM answers") == [] and h.sessions.get(s.id).current == 3
        good = dict(zip(TLX_ITEMS, (0, 5, 50, 100, 95, 55), strict=True))
        s = await h.sessions.post(s.id, 3, {"answers": good})
        assert s.current == 4 and s.steps[3].state == "done"
        stored = h.rows("SELECT session, step, questionnaire, trial, item, value FROM answers")
        assert sorted(stored) == sorted(
            (s.id, 3, "q1", practice, k, json.dumps(v)) for k, v in good.items()
        )

    run(tmp_path, body)


def test_a_whole_session_finishes_at_its_done_step(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(), "p1")
        assert progress(s) == {"trial": 0, "trials": 2}
        s = await h.walk_to(s.id, "trial")
        assert progress(s) == {"trial": 1, "trials": 2}
        s = await h.walk_to(s.id, "done")
        assert s.state == "finished" and s.current == 8 and s.scripted is False
        assert all(st.state == "done" for st in s.steps)
        assert progress(s) == {"trial": 2, "trials": 2}
        made = h.rows("SELECT condition, state FROM trials ORDER BY created")
        assert made == [("a", "finished"), ("a", "finished"), ("b", "finished")]
        assert len(h.rows("SELECT * FROM answers")) == 3 * 6
        with pytest.raises(Conflict, match="is finished"):
            await h.sessions.post(s.id, 8, {})
        view = h.sessions.view(s)
        assert view["current"]["kind"] == "done" and view["state"] == "finished"
        assert all("participant_token" not in st for st in view["steps"])

    run(tmp_path, body)


def test_an_interrupted_trial_is_offered_for_repeat_recorded_as_such(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "trial")
        first = s.step.trial or ""
        live = h.trials.live(first)
        assert live is not None
        with pytest.raises(Conflict) as err:
            await h.sessions.post(s.id, 4, {"repeat": True})
        assert str(err.value) == (
            f"step 4 (trial): trial {first} is created, not interrupted; only an interrupted "
            "trial is repeated"
        )
        live.start()
        await asyncio.to_thread(live.interrupt, "test: the server went away")
        s = await h.until(s.id, lambda n: n.step.state == "interrupted")
        assert s.current == 4 and s.step.trial == first
        with pytest.raises(Conflict, match=r"was interrupted: post .*repeat"):
            await h.sessions.post(s.id, 4, {"ready": True})
        s = await h.sessions.post(s.id, 4, {"repeat": True})
        second = s.step.trial
        assert second not in (None, first) and s.step.state == "current"
        assert h.rows("SELECT trial, attempt, repeat_of FROM session_trials WHERE step = 4") == [
            (first, 1, None),
            (second, 2, first),
        ]
        view = h.sessions.view(s)["current"]
        assert (view["trial"], view["attempt"], view["repeat_of"]) == (second, 2, first)
        assert view["trial_state"] == "created" and view["participant_token"]
        s = await h.run_trial(s)
        assert s.current == 5 and s.steps[4].state == "done"

    run(tmp_path, body)


def test_a_restart_resumes_at_the_same_step_with_the_trial_offered(tmp_path: Path) -> None:
    async def first(h: Harness) -> None:
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "trial")
        live = h.trials.live(s.step.trial or "")
        assert live is not None
        # A long trial, running when the server goes (shutdown interrupts it).
        live.start()

    run(tmp_path, first)

    async def second(h: Harness) -> None:
        (sid,) = h.sessions.ids()
        assert h.sessions.get(sid).step.state == "current"  # not settled yet
        await h.sessions.resume()
        s = h.sessions.get(sid)
        assert (s.current, s.step.kind, s.step.state) == (4, "trial", "interrupted")
        assert h.recorder.trial(s.step.trial or "").state == "interrupted"  # type: ignore[union-attr]

    run(tmp_path, second)


def test_abandoning_stops_the_live_trial(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "practice")
        live = h.trials.live(s.step.trial or "")
        assert live is not None
        s = await h.sessions.abandon(s.id)
        assert s.state == "abandoned" and live.state == "finished"
        assert h.sessions.get(s.id).current == 2  # abandoned where it was
        with pytest.raises(Conflict, match="is abandoned"):
            await h.sessions.post(s.id, 2, {"ready": True})

    run(tmp_path, body)


def test_the_weighted_tlx_asks_the_fifteen_pairs_once(tmp_path: Path) -> None:
    weighted = {"questionnaires": [{"after": "trial", "nasa_tlx": True, "weighted": True}]}

    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(**weighted), "p1")
        assert [st.spec.get("questionnaire") for st in s.steps][-2:] == ["tlx-weights", None]
        s = await h.walk_to(s.id, "done")
        pairs = h.rows("SELECT item, trial FROM answers WHERE questionnaire = 'tlx-weights'")
        assert sorted(p[0] for p in pairs) == sorted(TLX_PAIRS)
        assert {p[1] for p in pairs} == {None}

    run(tmp_path, body)


def test_listing_filters_by_study_and_state(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        a = await h.sessions.enrol(study(), "p1")
        b = await h.sessions.enrol(study(), "p2")
        c = await h.sessions.enrol(study(name="other"), "p1")
        await h.sessions.abandon(b.id)
        assert h.sessions.ids() == [c.id, a.id, b.id]  # by study, then number
        assert h.sessions.ids("quick") == [a.id, b.id]
        assert h.sessions.ids("quick", "active") == [a.id]
        assert h.sessions.ids(state="abandoned") == [b.id]
        with pytest.raises(NotFound, match="no session with id 'nope'"):
            h.sessions.get("nope")
        assert h.sessions.token_of(a.id) == a.token and h.sessions.token_of("nope") is None

    run(tmp_path, body)


def test_touch_refreshes_updated_at_most_every_few_seconds(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(), "p1")
        h.sessions.touch(s.id)
        h.recorder.flush()
        assert h.sessions.get(s.id).updated == s.updated  # just enrolled: fresh enough
        h.sessions.touch(s.id, force=True)
        h.recorder.flush()
        assert h.sessions.get(s.id).updated > s.updated
        h.sessions.touch("nope")  # a session that is not there: nothing to refresh
        await h.sessions.abandon(s.id)
        gone = h.sessions.get(s.id).updated
        h.sessions.touch(s.id, force=True)
        h.recorder.flush()
        assert h.sessions.get(s.id).updated == gone  # an abandoned session stays as it was

    run(tmp_path, body)


def test_plan_refuses_a_step_that_takes_no_post() -> None:
    from server.steps import StepRecord

    done = SessionRecord(
        "s",
        "quick",
        {},
        "p",
        "t",
        0,
        1,
        [],
        "active",
        0,
        False,
        0.0,
        0.0,
        [StepRecord(0, "done", "current", {})],
    )
    with pytest.raises(Conflict, match="step 0 \\(done\\): there is nothing to post"):
        plan(done, 0, {})


def test_the_view_has_what_the_participant_page_needs(tmp_path: Path) -> None:
    driven = {
        "conditions": [
            {"name": "a", "scenario": "fast", "overrides": SHORT, "operator": "proportional"},
            {"name": "b", "scenario": "fast", "overrides": SHORT},
        ]
    }

    async def body(h: Harness) -> None:
        s = await h.sessions.enrol(study(**driven), "p1")
        view = h.sessions.view(s)
        assert {k: view[k] for k in ("id", "study", "participant", "number", "row")} == {
            "id": s.id,
            "study": "quick",
            "participant": "p1",
            "number": 1,
            "row": 0,
        }
        assert view["order"] == ["a", "b"] and view["state"] == "active"
        assert view["scripted"] is False and view["progress"] == {"trial": 0, "trials": 2}
        assert view["current"] == view["steps"][0]
        assert (view["created"], view["updated"]) == (s.created, s.updated)
        assert view["current"]["data"] == {"title": "Quick", "text": "Do you agree?"}
        s = await h.sessions.post(s.id, 0, {"accept": True, "scripted": True})
        s = await h.sessions.post(s.id, 1, {})
        view = h.sessions.view(s)
        assert view["scripted"] is True
        step = view["current"]
        rec = h.recorder.trial(s.step.trial or "")
        assert rec is not None
        assert {k: step[k] for k in ("index", "kind", "state", "condition", "practice")} == {
            "index": 2,
            "kind": "practice",
            "state": "current",
            "condition": "a",
            "practice": True,
        }
        assert (step["trial"], step["attempt"], step["repeat_of"]) == (rec.id, 1, None)
        assert step["operator"] == "proportional"
        assert step["trial_state"] == "created" and step["participant_token"] == rec.token
        assert step["websocket"] == f"/ws/trials/{rec.id}"
        assert step["participant_connected"] is False
        later = view["steps"][6]
        assert later["kind"] == "trial" and later["trial"] is None and later["operator"] is None
        assert "participant_token" not in later and "attempt" not in later
        assert "trial" not in view["steps"][3]  # a questionnaire has no trial of its own
        live = h.trials.live(rec.id)
        assert live is not None
        live.join(participant())
        assert h.sessions.view(s)["current"]["participant_connected"] is True
        s = await h.run_trial(s)
        done = h.sessions.view(s)["steps"][2]
        assert done["state"] == "done" and done["attempt"] == 1
        assert "participant_token" not in done and "trial_state" not in done
        s = await h.walk_to(s.id, "trial")
        s = await h.sessions.abandon(s.id)
        assert "participant_token" not in h.sessions.view(s)["current"]  # not active

    run(tmp_path, body)


def test_an_evicted_trial_is_brought_back_when_the_participant_is_ready(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        h.trials.idle_evict = 0.05
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "practice")
        trial = s.step.trial or ""
        end = time.monotonic() + 10
        while any(t.id == trial for t in h.trials.all_live()):
            assert time.monotonic() < end, "the idle trial was not evicted"
            await asyncio.sleep(0.02)
        end = time.monotonic() + 10
        while h.sessions._tasks:  # the wait for its end stopped with it
            assert time.monotonic() < end, "a task still waits for an evicted trial"
            await asyncio.sleep(0.02)
        s = await h.sessions.settle(s.id)  # created, not in memory: nothing to wait for
        assert s.step.trial == trial and s.step.state == "current"
        assert not h.sessions._tasks
        live = h.trials.live(trial)  # the participant's socket revives it
        assert live is not None
        live.join(participant())
        s = await h.sessions.post(s.id, 2, {"ready": True})
        assert live.state == "running"
        s = await h.until(s.id, lambda n: n.current == 3)
        assert s.steps[2].state == "done"

    run(tmp_path, body)


def test_abandoning_stops_a_created_trial_that_left_memory(tmp_path: Path) -> None:
    async def body(h: Harness) -> None:
        h.trials.idle_evict = 0.05
        s = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "practice")
        trial = s.step.trial or ""
        end = time.monotonic() + 10
        while any(t.id == trial for t in h.trials.all_live()):
            assert time.monotonic() < end
            await asyncio.sleep(0.02)
        await h.sessions.abandon(s.id)
        rec = h.recorder.trial(trial)
        assert rec is not None and rec.state == "finished"

    run(tmp_path, body)


def test_a_session_with_a_scenario_gone_says_so_and_resume_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async def body(h: Harness) -> None:
        a = await h.walk_to((await h.sessions.enrol(study(), "p1")).id, "instructions")
        b = await h.sessions.enrol(study(), "p2")

        def gone(name: str) -> Scenario:
            raise NotFound(f"no scenario named {name!r}")

        h.sessions.scenarios = gone
        with pytest.raises(NotFound, match="no scenario named 'fast'"):
            await h.sessions.post(a.id, 1, {})
        assert h.sessions.get(a.id).current == 2  # moved on; its trial could not be made
        await h.sessions.resume()  # logs a's problem, settles b
        assert h.sessions.get(b.id).current == 0
        assert f"session {a.id}: cannot resume: no scenario named 'fast'" in caplog.messages
        h.sessions.scenarios = resolve
        await h.sessions.resume()
        fixed = h.sessions.get(a.id)
        assert fixed.step.trial is not None and fixed.step.state == "current"

    run(tmp_path, body)


def test_a_failure_after_a_trial_ended_is_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    async def body(h: Harness) -> None:
        bare = study(questionnaires=[], instructions=[])
        s = await h.walk_to((await h.sessions.enrol(bare, "p1")).id, "practice")
        live = h.trials.live(s.step.trial or "")
        assert live is not None

        def gone(name: str) -> Scenario:
            raise NotFound(f"no scenario named {name!r}")

        h.sessions.scenarios = gone  # the next trial cannot be made
        live.start()
        expected = f"session {s.id}: after trial {live.id} ended: no scenario named 'fast'"
        end = time.monotonic() + 20
        while expected not in caplog.messages:
            assert time.monotonic() < end, caplog.messages
            await asyncio.sleep(0.02)
        moved = h.sessions.get(s.id)
        assert moved.current == 2 and moved.step.kind == "trial" and moved.step.trial is None

    run(tmp_path, body)


def test_a_post_that_meets_a_full_disk_is_refused_and_nothing_of_it_is_kept(
    tmp_path: Path,
) -> None:
    from server.errors import StorageFull
    from tests.disks import small_disk

    with small_disk(tmp_path, "4m") as disk:

        async def main() -> None:
            async with harness(disk.path) as h:
                s = await h.sessions.enrol(study(), "p1")
                disk.fill()
                assert h.recorder.failure is None  # it does not know yet
                with pytest.raises(
                    StorageFull, match=rf"^cannot accept consent \(step 0 of session {s.id}\): st"
                ):
                    await h.sessions.post(s.id, 0, {"accept": True})
                with pytest.raises(
                    StorageFull, match=r"^cannot enrol 'p2' in study 'quick': storage: "
                ):
                    await h.sessions.enrol(study(), "p2")  # known now: refused at once
                with pytest.raises(StorageFull, match=rf"^cannot abandon session {s.id}: st"):
                    await h.sessions.abandon(s.id)
                disk.free()
                await asyncio.to_thread(h.recorder.flush)
                assert h.recorder.failure is None
                assert h.sessions.get(s.id).current == 0  # the refused post was dropped
                assert h.sessions.ids() == [s.id]
                s = await h.sessions.post(s.id, 0, {"accept": True})
                assert s.current == 1

        asyncio.run(main())


def test_an_inline_practice_runs_its_own_scenario(tmp_path: Path) -> None:
    warm_up = {"name": "warm-up", "scenario": "fast", "overrides": {"sim.duration": 0.1}}

    async def body(h: Harness) -> None:
        s = await h.walk_to(
            (await h.sessions.enrol(study(design={"practice": warm_up}), "p1")).id, "practice"
        )
        rec = h.recorder.trial(s.step.trial or "")
        assert rec is not None and rec.condition == "warm-up"
        assert rec.overrides == {"sim.duration": 0.1} and rec.scenario["sim"]["duration"] == 0.1

    run(tmp_path, body)
