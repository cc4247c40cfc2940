"""``hrn operate SESSION_URL`` against ``python -m server serve`` subprocesses: a whole
session walked headless, with the answers given; a server killed mid-trial and started
again resumes the session at the same step, the interrupted trial offered and repeated."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from server.questionnaires import TLX_ITEMS
from tests.servers import Live, Process, process_server

GAIN = "proportional:gain=3"
#: Trials of 0.4 s, each condition with its operator model; the practice runs 2 s (long
#: enough to kill the server in the middle of it).
SCRIPTED: dict[str, Any] = {
    "name": "scripted",
    "title": "A scripted study",
    "consent": "Agree?",
    "instructions": ["One page."],
    "conditions": [
        {"name": "a", "scenario": "fast", "overrides": {"sim.duration": 0.4}, "operator": GAIN},
        {
            "name": "b",
            "scenario": "fast",
            "overrides": {"sim.duration": 0.4, "channel.delay": 0.2},
            "operator": GAIN,
        },
    ],
    "design": {
        "order": "latin-square",
        "practice": {
            "name": "practice",
            "scenario": "fast",
            "overrides": {"sim.duration": 2.0},
            "operator": GAIN,
        },
    },
    "questionnaires": [
        {"after": "trial", "nasa_tlx": True},
        {
            "after": "study",
            "items": [
                {"kind": "likert", "name": "enjoyed", "label": "I enjoyed it", "points": 5},
                {"kind": "text", "name": "remarks", "label": "Remarks"},
            ],
        },
    ],
}


def operate(url: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server", "operate", url, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def enrol(live: Live, participant: str, study: dict[str, Any] = SCRIPTED) -> dict[str, Any]:
    if live.http.get(f"/api/studies/{study['name']}").status_code == 404:
        r = live.http.post("/api/studies", json=study)
        assert r.status_code == 201, r.text
    r = live.http.post(f"/api/studies/{study['name']}/sessions", json={"participant": participant})
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


def rows(db: Path, sql: str, *args: Any) -> list[tuple[Any, ...]]:
    with contextlib.closing(sqlite3.connect(db)) as conn:
        return list(conn.execute(sql, args).fetchall())


def test_hrn_operate_drives_a_whole_session(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        e = enrol(live, "p01")
        given = {"mental": 35, "frustration": 80, "enjoyed": 4, "not-an-item": 1}
        done = operate(e["session_url"], "--answers", json.dumps(given))
        assert done.returncode == 0, done.stderr
        lines = [json.loads(line) for line in done.stdout.splitlines()]
        kinds = [line.get("kind") for line in lines[:-1]]
        assert kinds == [
            "consent",
            "instructions",
            "practice",
            "questionnaire",
            "trial",
            "questionnaire",
            "trial",
            "questionnaire",
            "questionnaire",
        ]
        assert lines[-1] == {
            "session": e["id"],
            "state": "finished",
            "progress": {"trial": 2, "trials": 2},
        }
        trials = [line for line in lines if line.get("kind") in ("practice", "trial")]
        assert [t["condition"] for t in trials] == ["practice", *e["order"]]
        assert all(t["state"] == "finished" and t["operator"] == GAIN for t in trials)
        assert all(t["commands"] > 10 and not t["errors"] for t in trials)
        view = live.http.get(f"/api/sessions/{e['id']}").json()
        assert view["state"] == "finished" and view["scripted"] is True
        stored = {t["id"]: t for t in live.http.get("/api/trials").json()}
        assert {t["trial"] for t in trials} == set(stored)
        assert all(t["participant"] == "p01" for t in stored.values())
        db = tmp_path / "hrn.db"
        tlx = rows(db, "SELECT item, value FROM answers WHERE questionnaire = 'q1'")
        assert len(tlx) == 3 * 6
        expected = {**dict.fromkeys(TLX_ITEMS, 50), "mental": 35, "frustration": 80}
        assert all(json.loads(v) == expected[k] for k, v in tlx)
        after = dict(rows(db, "SELECT item, value FROM answers WHERE questionnaire = 'q2'"))
        assert after == {"enjoyed": "4", "remarks": '""'}  # the text item at its midpoint


def test_a_session_without_an_operator_model_says_how_to_give_one(tmp_path: Path) -> None:
    bare = {
        **SCRIPTED,
        "name": "bare",
        "conditions": [{"name": "a", "scenario": "fast", "overrides": {"sim.duration": 0.3}}],
        "design": {"order": "fixed"},
    }
    with process_server(tmp_path) as (live, _):
        e = enrol(live, "p01", bare)
        refused = operate(e["session_url"])
        assert refused.returncode == 1
        assert "no operator model: give --operator, or an operator to the study's" in (
            refused.stderr
        )
        done = operate(e["session_url"], "--operator", GAIN)
        assert done.returncode == 0, done.stderr
        assert live.http.get(f"/api/sessions/{e['id']}").json()["state"] == "finished"
        bad = operate(e["session_url"].replace("token=", "token=x"))
        assert bad.returncode == 1 and "403" in bad.stderr


def test_a_restart_mid_session_resumes_at_the_same_step_with_the_trial_offered(
    tmp_path: Path,
) -> None:
    first = Process(tmp_path)
    try:
        http = httpx.Client(
            base_url=first.base,
            headers={"Authorization": "Bearer test-experimenter-token"},
            timeout=30,
        )
        live = Live(first.base, tmp_path, http)
        e = enrol(live, "p01")
        sid = e["id"]
        http.post(f"/api/sessions/{sid}/steps/0", json={"accept": True}).raise_for_status()
        view = http.post(f"/api/sessions/{sid}/steps/1", json={}).json()
        practice = view["current"]
        assert practice["kind"] == "practice" and practice["trial_state"] == "created"
        live.act(practice["trial"], "start")
        time.sleep(0.3)
        assert live.trial(practice["trial"])["state"] == "running"
        first.kill()  # SIGKILL mid-trial: no shutdown code runs
        http.close()
    finally:
        first.stop()

    # The same database, the same port: the participant's link works again.
    again = Process(tmp_path, port=first.port)
    try:
        with httpx.Client(
            base_url=again.base,
            headers={"Authorization": "Bearer test-experimenter-token"},
            timeout=30,
        ) as http:
            resumed(Live(again.base, tmp_path, http), e, practice)
    finally:
        again.stop()


def resumed(live: Live, e: dict[str, Any], practice: dict[str, Any]) -> None:
    """After the restart: the session where it was, its trial interrupted and repeated."""
    sid, tmp_path = e["id"], live.tmp
    view = live.http.get(f"/api/sessions/{sid}").json()
    assert view["state"] == "active"
    step = view["current"]
    assert (step["index"], step["kind"], step["state"]) == (2, "practice", "interrupted")
    assert step["trial"] == practice["trial"] and step["attempt"] == 1
    assert live.trial(practice["trial"])["state"] == "interrupted"
    assert [s["state"] for s in view["steps"][:2]] == ["done", "done"]
    # The headless participant repeats it and goes on to the end.
    done = operate(e["session_url"])
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert lines[0] == {"step": 2, "kind": "practice", "repeat": practice["trial"]}
    view = live.http.get(f"/api/sessions/{sid}").json()
    assert view["state"] == "finished"
    again = view["steps"][2]
    assert again["attempt"] == 2 and again["repeat_of"] == practice["trial"]
    assert live.trial(again["trial"])["state"] == "finished"
    made = rows(
        tmp_path / "hrn.db",
        "SELECT step, attempt, repeat_of FROM session_trials WHERE session = ? "
        "ORDER BY step, attempt",
        sid,
    )
    assert made[:2] == [(2, 1, None), (2, 2, practice["trial"])]
    assert [m[0] for m in made[2:]] == [4, 6]
