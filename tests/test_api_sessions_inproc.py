"""Studies, sessions and a study's dataset over REST against the in-process app
(tests/apps.py): the fast tests of server/api/studies.py, sessions.py and datasets.py."""

from __future__ import annotations

import csv
import io
import shutil
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server.api.deps import SHIPPED
from tests.apps import App, in_process
from tests.servers import write_fast
from tests.test_api_studies import QUICK


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    """The in-process app with the repository's shipped studies, ``fast`` and ``quick``."""
    shutil.copytree(SHIPPED, tmp_path / "shipped")
    write_fast(tmp_path / "shipped")
    with in_process(tmp_path) as a:
        r = a.http.post("/api/studies", json=QUICK)
        assert r.status_code == 201, r.text
        yield a


def enrol(app: App, participant: str, study: str = "quick") -> dict[str, Any]:
    r = app.http.post(f"/api/studies/{study}/sessions", json={"participant": participant})
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


# -- the dataset routes -------------------------------------------------------------------------


def test_trials_csv_is_an_attachment_with_a_row_per_trial_of_the_study(app: App) -> None:
    enrol(app, "p1")
    r = app.http.get("/api/studies/quick/trials.csv")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == 'attachment; filename="quick-trials.csv"'
    header = r.text.splitlines()[0].split(",")
    assert header[:3] == ["session", "participant", "condition"], header


def test_dataset_zip_holds_the_tables_the_study_and_its_datapackage(app: App) -> None:
    enrol(app, "p1")
    r = app.http.get("/api/studies/quick/dataset.zip")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    assert r.headers["content-disposition"] == 'attachment; filename="quick-dataset.zip"'
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        names = set(z.namelist())
        assert {"trials.csv", "sessions.csv", "answers.csv", "datapackage.json"} <= names
        assert 'name = "quick"' in z.read("study.toml").decode()
        sessions = list(csv.DictReader(io.StringIO(z.read("sessions.csv").decode())))
        assert [s["participant"] for s in sessions] == ["p1"]


def test_the_report_is_a_page_with_its_own_policy(app: App) -> None:
    r = app.http.get("/api/studies/quick/report", params={"figures": "false"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/html")
    assert r.headers["content-security-policy"] == (
        "default-src 'none'; img-src data:; style-src 'unsafe-inline'; frame-ancestors 'none'"
    )
    assert r.headers["content-disposition"] == 'inline; filename="quick-report.html"'
    assert 'id="report-data"' in r.text


def test_an_unknown_study_is_404_naming_the_studies_there_are(app: App) -> None:
    for route in ("trials.csv", "dataset.zip", "report"):
        r = app.http.get(f"/api/studies/nowhere/{route}")
        assert r.status_code == 404, r.text
        detail = r.json()["detail"]
        assert detail.startswith("no study named 'nowhere' and no session of one; studies: ")
        assert "quick" in detail and "paper-replication" in detail


def test_a_deleted_study_with_sessions_is_served_as_its_sessions_hold_it(app: App) -> None:
    enrol(app, "p1")
    assert app.http.delete("/api/studies/quick").status_code == 204
    r = app.http.get("/api/studies/quick/dataset.zip")
    assert r.status_code == 200, r.text
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        assert 'title = "A quick study"' in z.read("study.toml").decode()
    assert app.http.get("/api/studies/quick/trials.csv").status_code == 200


def test_a_study_whose_scenario_is_gone_is_served_from_its_sessions(app: App) -> None:
    enrol(app, "p1")
    (app.tmp / "shipped" / "fast.toml").unlink()
    r = app.http.get("/api/studies/quick/trials.csv")
    assert r.status_code == 200, r.text
    assert r.headers["content-disposition"] == 'attachment; filename="quick-trials.csv"'


def test_the_dataset_routes_are_the_experimenters_only(app: App) -> None:
    e = enrol(app, "p1")
    for route in ("trials.csv", "dataset.zip", "report"):
        url = f"/api/studies/quick/{route}"
        assert app.http.get(url, headers={"Authorization": ""}).status_code == 401
        r = app.http.get(url, headers={"Authorization": f"Bearer {e['token']}"})
        assert r.status_code == 403


# -- the study routes ---------------------------------------------------------------------------


def problems(r: Any) -> list[dict[str, Any]]:
    assert r.status_code == 422, r.text
    out: list[dict[str, Any]] = r.json()["detail"]
    return out


def test_a_study_is_shown_with_its_title_description_conditions_json_and_toml(app: App) -> None:
    got = app.http.get("/api/studies/quick").json()
    assert set(got) == {
        "name",
        "read_only",
        "title",
        "description",
        "conditions",
        "study",
        "toml",
    }
    assert (got["name"], got["read_only"], got["title"]) == ("quick", False, "A quick study")
    assert got["conditions"] == ["a", "b"] and got["description"] == got["study"]["description"]
    assert got["study"]["name"] == "quick" and got["toml"].startswith('name = "quick"')
    shipped = app.http.get("/api/studies/paper-replication").json()
    assert shipped["read_only"] is True and shipped["conditions"] == ["no-delay", "delay"]
    r = app.http.get("/api/studies/nowhere")
    assert r.status_code == 404 and r.json() == {"detail": "no study named 'nowhere'"}


def test_a_created_study_answers_as_get_shows_it(app: App) -> None:
    r = app.http.post("/api/studies", json={**QUICK, "name": "second", "title": "Second"})
    assert r.status_code == 201, r.text
    assert r.json() == app.http.get("/api/studies/second").json()
    assert r.json()["read_only"] is False and r.json()["title"] == "Second"


def test_a_study_whose_scenario_is_gone_is_listed_as_invalid(app: App) -> None:
    (app.tmp / "shipped" / "fast.toml").unlink()
    listed = {s["name"]: s for s in app.http.get("/api/studies").json()}
    assert listed["quick"] == {
        "name": "quick",
        "read_only": False,
        "title": "",
        "conditions": [],
        "valid": False,
    }
    assert listed["paper-replication"]["valid"] is True


def test_a_study_may_come_as_toml_under_each_of_its_types(app: App) -> None:
    toml = app.http.get("/api/studies/quick").json()["toml"]
    for i, kind in enumerate(("application/toml", "text/toml; charset=utf-8", "text/plain")):
        name = f"t{i}"
        r = app.http.post(
            "/api/studies",
            content=toml.replace('name = "quick"', f'name = "{name}"'),
            headers={"content-type": kind},
        )
        assert r.status_code == 201, (kind, r.text)
        assert r.json()["name"] == name and r.json()["conditions"] == ["a", "b"]


def test_a_body_that_is_no_study_is_422_on_body_saying_what_was_expected(app: App) -> None:
    (p,) = problems(app.http.post("/api/studies/validate", content=b"{nope"))
    assert p["field"] == "body"
    assert p["message"].startswith("expected a study as JSON or TOML (application/json): ")
    (p,) = problems(
        app.http.post(
            "/api/studies/validate", content=b"= x", headers={"content-type": "application/toml"}
        )
    )
    assert p["message"].startswith("expected a study as JSON or TOML (application/toml): ")
    (p,) = problems(app.http.post("/api/studies/validate", content=b"[1]"))
    assert (p["field"], p["message"]) == ("body", "expected a JSON object (a study)")
    assert p["value"] == "list"
    (p,) = problems(
        app.http.post(
            "/api/studies/validate", content=b"\xff", headers={"content-type": "text/toml"}
        )
    )
    assert p["field"] == "body" and "(text/toml)" in p["message"]


def test_a_new_study_needs_a_name_and_a_put_one_matching_its_url(app: App) -> None:
    body = {k: v for k, v in QUICK.items() if k != "name"}
    (p,) = problems(app.http.post("/api/studies", json=body))
    assert (p["field"], p["message"]) == ("name", "a new study needs a name")
    (p,) = problems(app.http.post("/api/studies", json={**body, "name": 3}))
    assert (p["field"], p["value"]) == ("name", 3)
    r = app.http.put("/api/studies/named-by-url", json=body)
    assert r.status_code == 201 and r.json()["name"] == "named-by-url"
    r = app.http.put("/api/studies/named-by-url", json=body)
    assert r.status_code == 200
    (p,) = problems(app.http.put("/api/studies/quick", json={**QUICK, "name": "other"}))
    assert (p["field"], p["value"]) == ("name", "other")
    assert p["message"] == "must match the URL's name 'quick'"


def test_deleting_a_study_that_is_not_there_is_404_naming_it(app: App) -> None:
    r = app.http.delete("/api/studies/nowhere")
    assert r.status_code == 404 and r.json() == {"detail": "no study named 'nowhere'"}
    r = app.http.delete("/api/studies/quick")
    assert r.status_code == 204 and r.content == b""


def test_validate_answers_the_study_as_it_would_be_stored(app: App) -> None:
    r = app.http.post("/api/studies/validate", json={**QUICK, "name": "unsaved"})
    assert r.status_code == 200, r.text
    got = r.json()
    assert (got["valid"], got["problems"]) == (True, [])
    assert got["study"] == {**app.http.get("/api/studies/quick").json()["study"], "name": "unsaved"}
    assert app.http.get("/api/studies/unsaved").status_code == 404


# -- the session routes -------------------------------------------------------------------------


def as_token(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_enrolment_answers_the_session_with_its_link(app: App) -> None:
    e = enrol(app, "p1")
    assert set(e) == {
        "id",
        "study",
        "participant",
        "number",
        "order",
        "row",
        "session_url",
        "token",
    }
    assert (e["study"], e["participant"], e["number"], e["row"]) == ("quick", "p1", 1, 0)
    assert sorted(e["order"]) == ["a", "b"]
    assert e["session_url"] == f"http://127.0.0.1:8000/?session={e['id']}&token={e['token']}"
    second = enrol(app, "p2")
    assert (second["number"], second["row"]) == (2, 1) and second["order"] != e["order"]
    assert second["token"] != e["token"] and second["id"] != e["id"]


def test_enrolment_refusals_name_the_study_or_the_field(app: App) -> None:
    r = app.http.post("/api/studies/nowhere/sessions", json={"participant": "p1"})
    assert r.status_code == 404 and r.json() == {"detail": "no study named 'nowhere'"}
    for body in ({"participant": ""}, {"participant": "x" * 201}, {}):
        r = app.http.post("/api/studies/quick/sessions", json=body)
        assert r.status_code == 422, body
        assert [p["field"] for p in r.json()["detail"]] == ["participant"], r.text
    assert enrol(app, "x" * 200)["participant"] == "x" * 200
    r = app.http.post("/api/studies/quick/sessions", json={"participant": "p1", "age": 3})
    assert r.status_code == 422
    first = enrol(app, "p1")
    r = app.http.post("/api/studies/quick/sessions", json={"participant": "p1"})
    assert r.status_code == 409 and first["id"] in r.json()["detail"]
    e = enrol(app, "p9")
    r = app.http.post(
        "/api/studies/quick/sessions", json={"participant": "p2"}, headers=as_token(e["token"])
    )
    assert r.status_code == 403


def test_sessions_are_listed_by_study_and_state(app: App) -> None:
    a, b = enrol(app, "p1"), enrol(app, "p2")
    other = enrol(app, "q1", "paper-replication")
    listed = app.http.get("/api/sessions").json()
    assert [s["id"] for s in listed if s["study"] == "quick"] == [a["id"], b["id"]]
    assert other["id"] in [s["id"] for s in listed]
    quick = app.http.get("/api/sessions", params={"study": "quick"}).json()
    assert [s["participant"] for s in quick] == ["p1", "p2"]
    assert app.http.post(f"/api/sessions/{b['id']}/abandon").json()["state"] == "abandoned"
    active = app.http.get("/api/sessions", params={"study": "quick", "state": "active"}).json()
    assert [s["id"] for s in active] == [a["id"]]
    gone = app.http.get("/api/sessions", params={"state": "abandoned"}).json()
    assert [s["id"] for s in gone] == [b["id"]]
    assert app.http.get("/api/sessions", params={"study": "nowhere"}).json() == []
    r = app.http.get("/api/sessions", params={"state": "lost"})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "state"


def test_a_session_token_opens_its_own_session_and_steps_only(app: App) -> None:
    mine, other = enrol(app, "p1"), enrol(app, "p2")
    sid, tok = mine["id"], mine["token"]
    for auth in (
        {"params": {"token": tok}, "headers": {"Authorization": ""}},
        {"headers": as_token(tok)},
    ):
        r = app.http.get(f"/api/sessions/{sid}", **auth)
        assert r.status_code == 200 and r.json()["current"]["kind"] == "consent"
        assert tok not in r.text.replace(f"token={tok}", "")
    assert app.http.get(f"/api/sessions/{other['id']}", headers=as_token(tok)).status_code == 403
    assert app.http.get("/api/sessions", headers=as_token(tok)).status_code == 403
    assert app.http.post(f"/api/sessions/{sid}/abandon", headers=as_token(tok)).status_code == 403
    r = app.http.post(f"/api/sessions/{sid}/steps/0", json={"accept": True}, headers=as_token(tok))
    assert r.status_code == 200 and r.json()["current"]["kind"] == "instructions"
    r = app.http.post(
        f"/api/sessions/{other['id']}/steps/0", json={"accept": True}, headers=as_token(tok)
    )
    assert r.status_code == 403
    assert app.http.get(f"/api/sessions/{sid}", headers={"Authorization": ""}).status_code == 401
    assert app.http.get("/api/sessions/nope").status_code == 404


def test_a_step_answers_the_session_as_get_shows_it(app: App) -> None:
    e = enrol(app, "p1")
    sid = e["id"]
    r = app.http.post(
        f"/api/sessions/{sid}/steps/0", json={"accept": True}, headers=as_token(e["token"])
    )
    assert r.status_code == 200
    got = app.http.get(f"/api/sessions/{sid}", headers=as_token(e["token"])).json()
    assert r.json() == got and got["current"]["index"] == 1
    r = app.http.post(f"/api/sessions/{sid}/steps/3", json={})
    assert r.status_code == 409 and r.json() == {
        "detail": "step 3 is not the current step; the current step is 1 (instructions)"
    }
    r = app.http.post(f"/api/sessions/{sid}/steps/1", content=b"[1]")
    assert r.status_code == 422


def test_abandoning_answers_the_session_and_only_once(app: App) -> None:
    e = enrol(app, "p1")
    r = app.http.post(f"/api/sessions/{e['id']}/abandon")
    assert r.status_code == 200
    view = r.json()
    assert view["state"] == "abandoned" and view == app.http.get(f"/api/sessions/{e['id']}").json()
    assert app.http.post(f"/api/sessions/{e['id']}/abandon").status_code == 409
    assert app.http.post("/api/sessions/nope/abandon").status_code == 404


def test_trials_csv_has_the_row_of_a_session_trial(app: App) -> None:
    e = enrol(app, "p1")
    sid = e["id"]
    assert app.http.post(f"/api/sessions/{sid}/steps/0", json={"accept": True}).is_success
    view = app.http.post(f"/api/sessions/{sid}/steps/1", json={}).json()
    trial = view["current"]["trial"]
    rows = list(csv.DictReader(io.StringIO(app.http.get("/api/studies/quick/trials.csv").text)))
    assert [(r["session"], r["participant"], r["trial"]) for r in rows] == [(sid, "p1", trial)]
    assert rows[0]["condition"] == "a" and rows[0]["practice"] == "true"


def test_trials_csv_has_the_items_of_the_study_file_before_any_session(app: App) -> None:
    rated = {
        **QUICK,
        "name": "rated",
        "questionnaires": [
            {"after": "trial", "items": [{"kind": "likert", "name": "trust", "label": "Trust"}]}
        ],
    }
    assert app.http.post("/api/studies", json=rated).status_code == 201
    header = app.http.get("/api/studies/rated/trials.csv").text.splitlines()[0].split(",")
    assert header[-5:] == ["trust", "degraded", "lateness_p99", "overruns", "stale_share"], header


def test_the_404_lists_every_study_by_name_or_says_none(
    app: App, monkeypatch: pytest.MonkeyPatch
) -> None:
    names = ", ".join(s["name"] for s in app.http.get("/api/studies").json())
    r = app.http.get("/api/studies/nowhere/trials.csv")
    assert r.json() == {
        "detail": f"no study named 'nowhere' and no session of one; studies: {names}"
    }
    monkeypatch.setattr(app.server.studies, "entries", lambda: [])
    r = app.http.get("/api/studies/nowhere/report")
    assert r.status_code == 404 and r.json()["detail"].endswith("; studies: none")


def test_a_listed_session_says_who_where_and_how_far(app: App) -> None:
    before = time.time()
    e = enrol(app, "p1")
    enrol(app, "p2")
    assert app.http.post(f"/api/sessions/{e['id']}/steps/0", json={"accept": True}).is_success
    first, second = app.http.get("/api/sessions", params={"study": "quick"}).json()
    created, updated = first.pop("created"), first.pop("updated")
    assert before <= created <= updated <= time.time()
    assert first == {
        "id": e["id"],
        "study": "quick",
        "participant": "p1",
        "number": 1,
        "row": 0,
        "order": e["order"],
        "state": "active",
        "current": 1,
        "current_kind": "instructions",
        "progress": {"trial": 0, "trials": 2},
        "scripted": False,
    }
    assert (second["number"], second["row"], second["current"]) == (2, 1, 0)
    assert second["current_kind"] == "consent" and second["updated"] >= second["created"]


def test_the_session_link_is_on_the_host_the_experimenter_asked_by(app: App) -> None:
    r = app.http.post(
        "/api/studies/quick/sessions",
        json={"participant": "p1"},
        headers={"Host": "localhost:8000"},
    )
    assert r.status_code == 201, r.text
    e = r.json()
    assert e["session_url"] == f"http://localhost:8000/?session={e['id']}&token={e['token']}"


def test_who_a_session_token_opens_and_what_each_refusal_says(
    app: App, monkeypatch: pytest.MonkeyPatch
) -> None:
    sid, tok = (e := enrol(app, "p1"))["id"], e["token"]
    touched: list[str] = []
    monkeypatch.setattr(app.server.sessions, "touch", lambda s, force=False: touched.append(s))
    # The participant's look refreshes the session; the experimenter's does not.
    assert app.http.get(f"/api/sessions/{sid}").status_code == 200  # the experimenter token
    assert touched == []
    assert app.http.get(f"/api/sessions/{sid}", headers=as_token(tok)).status_code == 200
    assert touched == [sid]
    # Credentials of another scheme do not count: the link's ?token= does.
    basic = {"Authorization": "Basic dXNlcjpwdw=="}
    r = app.http.get(f"/api/sessions/{sid}", params={"token": tok}, headers=basic)
    assert r.status_code == 200 and touched == [sid, sid]
    r = app.http.get(f"/api/sessions/{sid}", headers={"Authorization": ""})
    assert r.status_code == 401
    assert r.json()["detail"] == (
        "this endpoint needs the session link's token (?token= from the link, or "
        "'Authorization: Bearer TOKEN') or the experimenter token"
    )
    long = "s" * 50  # the message names at most 40 characters of what was asked
    r = app.http.get(f"/api/sessions/{long}", headers=as_token(tok))
    assert r.status_code == 403
    assert r.json()["detail"] == (
        f"the token sent opens neither session {'s' * 40!r} nor the experimenter's routes: "
        "a session's routes take its link's token or the experimenter token"
    )
