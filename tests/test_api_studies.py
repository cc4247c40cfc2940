"""Studies and sessions over REST against a real uvicorn server (tests/servers.py): the study
routes, enrolment and balanced assignment, the session token, and the steps' answers."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.api.deps import SHIPPED
from server.questionnaires import TLX_ITEMS
from tests.servers import TOKEN, Live, recv, thread_server, write_fast

#: A study that runs in seconds: the fast kinematic scenario, trials of 0.3 s.
QUICK: dict[str, Any] = {
    "name": "quick",
    "title": "A quick study",
    "consent": "You will steer *robots*.",
    "instructions": ["Drag the blue dot onto the red one."],
    "conditions": [
        {"name": "a", "scenario": "fast", "overrides": {"sim.duration": 0.3}},
        {"name": "b", "scenario": "fast", "overrides": {"sim.duration": 0.3, "channel.delay": 0.2}},
    ],
    "design": {"order": "latin-square", "practice": "a"},
    "questionnaires": [{"after": "trial", "nasa_tlx": True}],
}


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    """A server whose shipped scenarios are the repository's and ``fast``."""
    shutil.copytree(SHIPPED, tmp_path / "shipped")
    write_fast(tmp_path / "shipped")
    with thread_server(tmp_path) as server:
        r = server.http.post("/api/studies", json=QUICK)
        assert r.status_code == 201, r.text
        yield server


def enrol(live: Live, participant: str, study: str = "quick") -> dict[str, Any]:
    r = live.http.post(f"/api/studies/{study}/sessions", json={"participant": participant})
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


def as_participant(live: Live, enrolled: dict[str, Any]) -> httpx.Client:
    """A client with no experimenter token: the session's link only."""
    return httpx.Client(base_url=live.base, params={"token": enrolled["token"]}, timeout=30)


def fields(r: httpx.Response) -> list[str]:
    assert r.status_code == 422, r.text
    return [p["field"] for p in r.json()["detail"]]


# -- studies ------------------------------------------------------------------------------------


def test_study_routes_work_as_the_scenario_routes_do(live: Live) -> None:
    http = live.http
    listed = {s["name"]: s for s in http.get("/api/studies").json()}
    assert listed["paper-replication"] == {
        "name": "paper-replication",
        "read_only": True,
        "title": "Delay and the human operator",
        "conditions": ["no-delay", "delay"],
        "valid": True,
    }
    assert listed["quick"]["read_only"] is False and listed["quick"]["conditions"] == ["a", "b"]
    assert (live.tmp / "studies" / "quick.toml").is_file()
    assert http.post("/api/studies", json=QUICK).status_code == 409
    got = http.get("/api/studies/quick").json()
    assert got["study"]["design"]["order"] == "latin-square" and 'name = "quick"' in got["toml"]
    changed = {**QUICK, "title": "Changed"}
    r = http.put("/api/studies/quick", json=changed)
    assert r.status_code == 200 and r.json()["title"] == "Changed"
    r = http.put(
        "/api/studies/from-toml",
        content=got["toml"].replace('name = "quick"', 'name = "from-toml"'),
        headers={"content-type": "application/toml"},
    )
    assert r.status_code == 201, r.text
    assert http.delete("/api/studies/from-toml").status_code == 204
    assert http.get("/api/studies/from-toml").status_code == 404
    assert (
        http.put(
            "/api/studies/paper-replication", json={**QUICK, "name": "paper-replication"}
        ).status_code
        == 403
    )
    assert http.delete("/api/studies/paper-replication").status_code == 403
    assert fields(http.put("/api/studies/bad name!", json=QUICK)) == ["name"]
    assert fields(http.put("/api/studies/other", json=QUICK)) == ["name"]  # not the URL's


def test_validate_names_every_bad_field(live: Live) -> None:
    bad = {
        **QUICK,
        "conditions": [
            {"name": "a", "scenario": "fast", "overrides": {"sim.duration": -1}},
            {"name": "b", "scenario": "nowhere"},
        ],
        "design": {"order": "latin-square", "practice": "zzz"},
    }
    got = fields(live.http.post("/api/studies/validate", json=bad))
    assert "conditions[1].scenario" in got and "design.practice" in got
    assert any(f.startswith("conditions[0].overrides.sim.duration") for f in got), got
    r = live.http.post("/api/studies/validate", json=QUICK)
    assert r.status_code == 200 and r.json()["valid"] is True and r.json()["problems"] == []
    assert fields(live.http.post("/api/studies/validate", content=b"[1, 2]")) == ["body"]
    assert (
        live.http.get("/api/studies", headers={"Authorization": "Bearer nope"}).status_code == 403
    )


# -- enrolment ----------------------------------------------------------------------------------


def test_enrolling_4_participants_in_paper_replication_gives_the_two_orders_2_times_each(
    live: Live,
) -> None:
    got = [enrol(live, f"p0{i}", "paper-replication") for i in range(1, 5)]
    orders = [tuple(e["order"]) for e in got]
    assert sorted(orders) == sorted([("no-delay", "delay"), ("delay", "no-delay")] * 2)
    assert [e["row"] for e in got] == [0, 1, 0, 1]
    first = got[0]
    assert first["session_url"] == (f"{live.base}/?session={first['id']}&token={first['token']}")
    r = live.http.post("/api/studies/paper-replication/sessions", json={"participant": "p01"})
    assert r.status_code == 409 and first["id"] in r.json()["detail"]
    r = live.http.post("/api/studies/nowhere/sessions", json={"participant": "p01"})
    assert r.status_code == 404
    assert fields(live.http.post("/api/studies/quick/sessions", json={"participant": ""})) == [
        "participant"
    ]


def test_balanced_with_one_abandoned_session(live: Live) -> None:
    p1, p2, p3 = (enrol(live, p) for p in ("p1", "p2", "p3"))
    assert [p1["row"], p2["row"], p3["row"]] == [0, 1, 0]
    r = live.http.post(f"/api/sessions/{p3['id']}/abandon")
    assert r.status_code == 200 and r.json()["state"] == "abandoned"
    assert live.http.post(f"/api/sessions/{p3['id']}/abandon").status_code == 409
    # Counting: p1 on row 0, p2 on row 1: the abandoned p3 is not there; the lowest row.
    p4 = enrol(live, "p4")
    assert p4["row"] == 0 and p4["order"] == p1["order"]
    p5 = enrol(live, "p5")
    assert p5["row"] == 1 and p5["order"] == p2["order"]
    listed = live.http.get("/api/sessions", params={"study": "quick"}).json()
    assert [s["participant"] for s in listed] == ["p1", "p2", "p3", "p4", "p5"]
    assert [s["number"] for s in listed] == [1, 2, 3, 4, 5]
    gone = live.http.get("/api/sessions", params={"state": "abandoned"}).json()
    assert [s["id"] for s in gone] == [p3["id"]]
    assert live.http.get("/api/sessions", params={"state": "lost"}).status_code == 422


# -- the session token --------------------------------------------------------------------------


def test_the_session_token_opens_its_own_session_only(live: Live) -> None:
    mine, other = enrol(live, "p1"), enrol(live, "p2")
    sid = mine["id"]
    with as_participant(live, mine) as http:
        r = http.get(f"/api/sessions/{sid}")
        assert r.status_code == 200 and r.json()["current"]["kind"] == "consent"
        assert http.get(f"/api/sessions/{other['id']}").status_code == 403
        assert http.get("/api/sessions").status_code == 401
        assert http.post(f"/api/sessions/{sid}/abandon").status_code == 401
        assert http.get("/api/trials").status_code == 401
    bearer = {"Authorization": f"Bearer {mine['token']}"}
    assert httpx.get(f"{live.base}/api/sessions/{sid}", headers=bearer).status_code == 200
    assert httpx.get(f"{live.base}/api/trials", headers=bearer).status_code == 403
    assert httpx.get(f"{live.base}/api/sessions", headers=bearer).status_code == 403
    assert httpx.get(f"{live.base}/api/sessions/{sid}").status_code == 401
    wrong = httpx.get(f"{live.base}/api/sessions/{sid}", params={"token": "nope"})
    assert wrong.status_code == 403
    nowhere = httpx.get(f"{live.base}/api/sessions/nope", params={"token": mine["token"]})
    assert nowhere.status_code == 403 and nowhere.json() == {
        "detail": wrong.json()["detail"].replace(sid, "nope")
    }
    assert live.http.get("/api/sessions/nope").status_code == 404
    assert live.http.get(f"/api/sessions/{sid}").json()["participant"] == "p1"


# -- the steps ----------------------------------------------------------------------------------


def test_wrong_step_index_is_409_saying_the_current_step(live: Live) -> None:
    e = enrol(live, "p1")
    with as_participant(live, e) as http:
        r = http.post(f"/api/sessions/{e['id']}/steps/2", json={"ready": True})
        assert r.status_code == 409
        assert r.json() == {
            "detail": "step 2 is not the current step; the current step is 0 (consent)"
        }
        assert http.post(f"/api/sessions/{e['id']}/steps/0", json={"accept": True}).is_success
        r = http.post(f"/api/sessions/{e['id']}/steps/0", json={"accept": True})
        assert r.status_code == 409 and "the current step is 1 (instructions)" in r.text


def test_bad_answers_are_422_naming_the_item_and_nothing_is_stored(live: Live) -> None:
    e = enrol(live, "p1")
    sid = e["id"]
    with as_participant(live, e) as http:
        view = walk_to(live, http, sid, "questionnaire")
        index = view["current"]["index"]
        items = [i["name"] for i in view["current"]["data"]["items"]]
        assert items == list(TLX_ITEMS)
        answers: dict[str, Any] = dict.fromkeys(TLX_ITEMS, 50)
        r = http.post(
            f"/api/sessions/{sid}/steps/{index}",
            json={"answers": {**answers, "mental": 52, "effort": "high"}},
        )
        assert fields(r) == ["mental", "effort"]
        assert "multiple of 5" in r.json()["detail"][0]["message"]
        r = http.post(f"/api/sessions/{sid}/steps/{index}", json={"answers": {"mental": 50}})
        assert fields(r) == ["physical", "temporal", "performance", "effort", "frustration"]
        r = http.post(f"/api/sessions/{sid}/steps/{index}", json={"accept": True})
        assert fields(r) == ["accept"]
        assert http.get(f"/api/sessions/{sid}").json()["current"]["index"] == index
        r = http.post(f"/api/sessions/{sid}/steps/{index}", json={"answers": answers})
        assert r.status_code == 200 and r.json()["current"]["index"] == index + 1


def test_decline_records_nothing_else(live: Live) -> None:
    e = enrol(live, "p1")
    with as_participant(live, e) as http:
        r = http.post(f"/api/sessions/{e['id']}/steps/0", json={"accept": False})
        assert r.status_code == 200
        view = r.json()
        assert view["state"] == "declined"
        assert [s["state"] for s in view["steps"]] == ["declined"] + ["skipped"] * (
            len(view["steps"]) - 1
        )
        assert http.post(f"/api/sessions/{e['id']}/steps/1", json={}).status_code == 409
    assert live.http.get("/api/trials").json() == []
    # A declined session does not count: the next participant gets its row.
    assert enrol(live, "p2")["row"] == 0


def test_a_trial_step_starts_when_the_participant_is_connected_and_ready(live: Live) -> None:
    e = enrol(live, "p1")
    sid = e["id"]
    with as_participant(live, e) as http:
        view = walk_to(live, http, sid, "practice")
        step = view["current"]
        assert step["trial_state"] == "created" and step["attempt"] == 1
        assert view["progress"] == {"trial": 0, "trials": 2}
        url = f"/api/sessions/{sid}/steps/{step['index']}"
        r = http.post(url, json={"ready": True})
        assert r.status_code == 409 and "connect to the trial first" in r.text
        trial = live.trial(step["trial"])
        assert (trial["participant"], trial["condition"], trial["state"]) == ("p1", "a", "created")
        with live.ws({"id": step["trial"]}, token=step["participant_token"]) as ws:
            assert recv(ws, "hello")["trial"] == step["trial"]
            r = http.post(url, json={"ready": True})
            assert r.status_code == 200 and r.json()["current"]["trial_state"] == "running"
            while (status := recv(ws, "status", timeout=20))["state"] == "created":
                pass
            assert status["state"] in ("running", "finished")
            live.wait_state(step["trial"], "finished")
        # The session moved on by itself, to the practice's questionnaire.
        end = time.monotonic() + 20
        while (view := http.get(f"/api/sessions/{sid}").json())["current"]["index"] == step[
            "index"
        ]:
            assert time.monotonic() < end
            time.sleep(0.05)
        assert view["current"]["kind"] == "questionnaire"
        assert view["current"]["for_step"] == step["index"]
        assert view["steps"][step["index"]]["state"] == "done"
        assert "participant_token" not in view["steps"][step["index"]]


def walk_to(live: Live, http: httpx.Client, sid: str, kind: str) -> dict[str, Any]:
    """Post each step (trials started by the experimenter) until one of ``kind``."""
    view: dict[str, Any] = http.get(f"/api/sessions/{sid}").json()
    while view["current"]["kind"] != kind:
        step = view["current"]
        url = f"/api/sessions/{sid}/steps/{step['index']}"
        if step["kind"] == "consent":
            view = http.post(url, json={"accept": True}).json()
        elif step["kind"] == "instructions":
            view = http.post(url, json={}).json()
        elif step["kind"] == "questionnaire":
            view = http.post(url, json={"answers": dict.fromkeys(TLX_ITEMS, 50)}).json()
        else:
            live.act(step["trial"], "start")
            live.wait_state(step["trial"], "finished")
            view = http.get(f"/api/sessions/{sid}").json()
    return view


def test_the_experimenter_token_works_on_session_routes(live: Live) -> None:
    e = enrol(live, "p1")
    r = live.http.post(f"/api/sessions/{e['id']}/steps/0", json={"accept": True})
    assert r.status_code == 200 and r.json()["current"]["kind"] == "instructions"
    assert r.json()["scripted"] is False
    assert TOKEN not in r.text
