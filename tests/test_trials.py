"""``/api/trials`` in the test process (tests/apps.py): create, list, run, live parameters,
emergency stops, and what a trial's data reads back as."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import degraded
from server.export import csv_header
from server.recorder import COMMANDS_OFFSET_MAX, COMMANDS_PAGE_MAX
from server.rows import RowLayout
from tests.apps import BASE, App, in_process
from tests.servers import FAST, write_fast

SHORT = {"sim.duration": 0.3}


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path) as running:
        yield running


def _problems(r: Any) -> list[dict[str, Any]]:
    assert r.status_code == 422, r.text
    detail: list[dict[str, Any]] = r.json()["detail"]
    return detail


def _gone(app: App, trial: str) -> None:
    """Wait until the finished trial is no longer held live (its view is the stored one)."""
    end = time.monotonic() + 10
    while app.server.trials.live(trial) is not None:
        assert time.monotonic() < end, "the finished trial stayed live"
        time.sleep(0.02)


def test_a_new_trial_is_201_with_its_links_and_its_live_view(app: App) -> None:
    r = app.http.post(
        "/api/trials",
        json={"scenario": "fast", "participant": "p01", "condition": "delay"},
    )
    assert r.status_code == 201
    view = r.json()
    rec = app.server.recorder.trial(view["id"])
    assert rec is not None
    assert view == {
        "id": rec.id,
        "scenario": "fast",
        "participant": "p01",
        "condition": "delay",
        "operator": None,
        "overrides": {},
        "created": rec.created,
        "duration": 4.0,
        "dt": 0.01,
        "participant_url": f"{BASE}/?trial={rec.id}&token={rec.token}",
        "observer_url": f"{BASE}/experimenter?trial={rec.id}&role=observer&token="
        + rec.observer_token,
        "websocket": f"/ws/trials/{rec.id}",
        "state": "created",
        "started": None,
        "ended": None,
        "t": 0.0,
        "ticks": 0,
        "control": "human",
        "pause_reason": None,
        "participant_connected": False,
        "driver": None,
        "clients": 0,
        "timing": view["timing"],
        "degraded": None,  # judged once the trial has ended
        "metrics": view["metrics"],
        "params": {
            "channel.delay": 0.1,
            # Every link key is live (issue 11): each at its default.
            "channel.delay_model": "constant",
            "channel.delay_min": None,
            "channel.delay_max": None,
            "channel.delay_walk": None,
            "channel.delay_period": 1.0,
            "channel.delay_steps": None,
            "channel.trace": None,
            "channel.jitter": 0.0,
            "channel.loss": 0.0,
            "channel.loss_burst": 1.0,
            "channel.send_every": 1,
            "channel.policy": "zero",
            "channel.scaling": False,
            "channel.tdpa": False,
            "display.delay": 0.0,
            "display.jitter": 0.0,
            "display.loss": 0.0,
            "display.command_delay": 0.0,
            "display.command_jitter": 0.0,
            "display.command_loss": 0.0,
            "operator.gain": 3.0,
            "operator.vmax": 1.0,
        },
    }
    assert view["timing"]["ticks"] == 0
    # one GET, compared with its own timing: the participant's frame clock runs before the
    # start, so a second GET can count one more frame with no tick (``no_tick``)
    got = app.trial(rec.id)
    assert got == {**view, "timing": got["timing"]}
    assert got["timing"]["ticks"] == 0


def test_overrides_and_an_operator_model_are_kept(app: App) -> None:
    view = app.create(overrides={"channel.delay": 0.2}, operator="proportional")
    assert view["overrides"] == {"channel.delay": 0.2} and view["operator"] == "proportional"
    assert view["params"]["channel.delay"] == 0.2 and view["control"] == "model"


def test_an_inline_scenario_is_named_by_its_name_or_inline(app: App) -> None:
    doc = {k: v for k, v in FAST.items() if k != "name"}
    assert app.create({**doc, "name": "mine"})["scenario"] == "mine"
    assert app.create(doc)["scenario"] == "inline"


def test_an_unknown_scenario_is_422_naming_the_available_ones(app: App) -> None:
    write_fast(app.tmp / "shipped", "other")
    r = app.http.post("/api/trials", json={"scenario": "nope"})
    assert _problems(r) == [
        {
            "field": "scenario",
            "value": "nope",
            "message": "no scenario of that name; available: fast, other",
        }
    ]


def test_with_no_scenario_at_all_the_answer_says_none(tmp_path: Path) -> None:
    (tmp_path / "shipped").mkdir()
    with in_process(tmp_path) as app:
        r = app.http.post("/api/trials", json={"scenario": "fast"})
        assert _problems(r)[0]["message"] == "no scenario of that name; available: none"


def test_a_trial_body_with_an_unknown_field_is_422(app: App) -> None:
    r = app.http.post("/api/trials", json={"scenario": "fast", "colour": "red"})
    assert [p["field"] for p in _problems(r)] == ["colour"]
    long = "x" * 201
    r = app.http.post("/api/trials", json={"scenario": "fast", "participant": long})
    assert [p["field"] for p in _problems(r)] == ["participant"]


def test_an_unknown_trial_is_404_everywhere(app: App) -> None:
    gone = {"detail": "no trial with id 'nope'"}
    for method, path in [
        ("GET", "/api/trials/nope"),
        ("POST", "/api/trials/nope/start"),
        ("POST", "/api/trials/nope/stop"),
        ("POST", "/api/trials/nope/estop"),
        ("GET", "/api/trials/nope/events"),
        ("GET", "/api/trials/nope/commands"),
        ("GET", "/api/trials/nope/samples.csv"),
        ("GET", "/api/trials/nope/summary.json"),
    ]:
        r = app.http.request(method, path)
        assert (r.status_code, r.json()) == (404, gone), (method, path)
    r = app.http.post("/api/trials/nope/params", json={"operator.gain": 1.0})
    assert (r.status_code, r.json()) == (404, gone)


def test_the_lifecycle_and_what_each_state_allows(app: App) -> None:
    created = app.create()
    tid = created["id"]
    running = app.act(tid, "start")
    assert running["state"] == "running" and running["started"] is not None
    assert running["participant_url"] == created["participant_url"]  # every answer links
    paused = app.act(tid, "pause")
    assert paused["state"] == "paused" and paused["pause_reason"] is not None
    assert app.act(tid, "resume")["state"] == "running"
    stopped = app.act(tid, "stop")
    assert stopped["state"] == "finished" and stopped["ended"] is not None
    _gone(app, tid)
    for action in ("start", "pause", "resume", "stop", "estop"):
        r = app.http.post(f"/api/trials/{tid}/{action}")
        assert r.status_code == 409, action
        assert r.json() == {"detail": f"trial {tid} is finished: it cannot run any more"}
    kinds = [e["kind"] for e in app.http.get(f"/api/trials/{tid}/events").json()]
    assert kinds[0] == "created" and "start" in kinds and kinds.count("pause") == 1


def test_a_finished_trial_reads_back_from_the_database(app: App) -> None:
    tid = app.create(overrides=SHORT, operator="proportional")["id"]
    app.act(tid, "start")
    live = app.wait_state(tid, "finished")
    assert live["metrics"]["samples"] == 30  # measured as it ran
    _gone(app, tid)
    view = app.trial(tid)
    rec = app.server.recorder.trial(tid)
    assert rec is not None and rec.summary is not None
    assert view["state"] == "finished" and view["ticks"] == 30 == rec.ticks
    assert view["t"] == pytest.approx(0.3, abs=1e-12)
    assert view["metrics"] == json.loads(rec.summary)["metrics"]
    assert view["timing"] == rec.timing and view["timing"]["ticks"] == 30
    assert (view["control"], view["pause_reason"], view["params"]) == (None, None, None)
    assert (view["participant_connected"], view["clients"], view["driver"]) == (False, 0, None)
    assert (view["started"], view["ended"]) == (rec.started, rec.ended)
    assert view["participant_url"] == live["participant_url"]


def _stored_copy(app: App, tid: str, state: str = "interrupted") -> str:
    """A trial of the database that no process runs: a copy of ``tid``'s record, as a
    previous server process leaves one."""
    rec = app.server.recorder.trial(tid)
    assert rec is not None
    old = dataclasses.replace(
        rec, id=f"old-{tid}", state=state, token=f"t-{tid}", observer_token=f"o-{tid}"
    )
    app.server.recorder.create_trial(old)
    app.server.recorder.flush()
    return old.id


def test_the_trials_list_marks_a_trial_degraded_once_it_ended(app: App) -> None:
    tid = app.create(overrides=SHORT, operator="proportional")["id"]
    waiting = app.create()["id"]
    app.act(tid, "start")
    running = {t["id"]: t for t in app.http.get("/api/trials").json()}
    assert running[waiting]["degraded"] is None  # not started: unknown
    app.wait_state(tid, "finished")
    _gone(app, tid)
    rec = app.server.recorder.trial(tid)
    assert rec is not None and rec.timing is not None
    reasons = rec.timing["degraded"]
    assert isinstance(reasons, list) and reasons == degraded.reasons(rec.timing)
    listed = {t["id"]: t for t in app.http.get("/api/trials").json()}
    assert listed[tid]["degraded"] == app.trial(tid)["degraded"] == reasons
    assert listed[tid]["timing"] == rec.timing
    summary = app.http.get(f"/api/trials/{tid}/summary.json").json()
    assert summary["timing"] == rec.timing
    assert {"stale_share", "human_ticks", "frame_latency_p50", "observer_frame_share"} <= set(
        summary["timing"]
    )
    interrupted = _stored_copy(app, tid)
    assert app.trial(interrupted)["degraded"] is None  # no timing: unknown
    app.server.recorder.update_trial(interrupted, timing=rec.timing)
    app.server.recorder.flush()
    assert app.trial(interrupted)["degraded"] == reasons  # as recorded
    # A trial of an older database: its timing lacks the new numbers and the reasons; it
    # is judged by the numbers it has.
    old = _stored_copy(app, interrupted, state="finished")
    app.server.recorder.update_trial(
        old, timing={"ticks": 100, "overruns": 5, "resyncs": 0, "lateness_p99": 1e-3}
    )
    app.server.recorder.flush()
    assert app.trial(old)["degraded"] == [
        "5 overruns in 100 ticks (5.000%) is over DEGRADED_OVERRUN_SHARE = 1%"
    ]


def test_a_stored_trial_that_never_finished_has_no_metrics(app: App) -> None:
    old = _stored_copy(app, app.create()["id"])
    view = app.trial(old)
    assert (view["state"], view["metrics"], view["ticks"], view["t"]) == (
        "interrupted",
        None,
        0,
        0.0,
    )
    assert (view["timing"], view["params"], view["control"]) == (None, None, None)
    r = app.http.post(f"/api/trials/{old}/start")
    assert r.status_code == 409
    assert r.json() == {"detail": f"trial {old} is interrupted: it cannot run any more"}


def test_a_stored_trial_on_robots_shows_its_driver_without_health(app: App) -> None:
    doc = {**FAST, "driver": {"kind": "udp", "mode": "mirror"}}
    created = app.create(doc)
    robots = {
        "kind": "udp",
        "mode": "mirror",
        "address": "udp driver (commands to 127.0.0.1:9870, poses on 127.0.0.1:9871)",
        "health": None,
    }
    assert created["driver"] == robots  # live, not started: no health yet
    old = _stored_copy(app, created["id"])
    assert app.trial(old)["driver"] == robots


def test_the_list_filters_by_participant_condition_and_live_state(app: App) -> None:
    a = app.create(participant="p01", condition="delay")["id"]
    b = app.create(participant="p01", condition="none")["id"]
    c = app.create(participant="p02", condition="delay")["id"]
    app.act(b, "start")
    app.act(b, "pause")

    def ids(**query: str) -> list[str]:
        return [t["id"] for t in app.http.get("/api/trials", params=query).json()]

    assert ids() == [a, b, c]
    assert ids(participant="p01") == [a, b]
    assert ids(condition="delay") == [a, c]
    assert ids(participant="p01", condition="none") == [b]
    assert ids(state="paused") == [b]  # the live state, not the stored one
    assert ids(state="created") == [a, c]
    assert app.http.get("/api/trials", params={"state": "asleep"}).status_code == 422
    assert app.http.get("/api/trials").json()[1]["params"] is not None  # live views


def test_live_parameters_are_applied_and_answered(app: App) -> None:
    tid = app.create()["id"]
    r = app.http.post(f"/api/trials/{tid}/params", json={"operator.gain": 1.5})
    assert r.status_code == 200
    body = r.json()
    assert body["id"] == tid and [a["field"] for a in body["applied"]] == ["operator.gain"]
    assert app.trial(tid)["params"]["operator.gain"] == 1.5
    per_edge = [0.1, 0.2, 0.1, 0.3, 0.1, 0.1]
    r = app.http.post(f"/api/trials/{tid}/params", json={"channel.delay": per_edge})
    assert r.status_code == 200, r.text
    assert app.trial(tid)["params"]["channel.delay"] == pytest.approx(per_edge)
    r = app.http.post(f"/api/trials/{tid}/params", json={"operator.gain": -1})
    assert [p["field"] for p in _problems(r)] == ["operator.gain"]
    assert app.trial(tid)["params"]["operator.gain"] == 1.5
    events = app.http.get(f"/api/trials/{tid}/events").json()
    assert [e["kind"] for e in events].count("param") == 2


def test_an_emergency_stop_pauses_a_trial_with_reason_estop(app: App) -> None:
    tid = app.create()["id"]
    app.act(tid, "start")
    view = app.act(tid, "estop")
    assert (view["state"], view["pause_reason"]) == ("paused", "estop")
    assert "estop" in [e["kind"] for e in app.http.get(f"/api/trials/{tid}/events").json()]


def test_the_emergency_stop_of_every_trial_names_those_it_stopped(app: App) -> None:
    running, paused, idle = (app.create()["id"] for _ in range(3))
    app.act(running, "start")
    app.act(paused, "start")
    app.act(paused, "pause")
    r = app.http.post("/api/estop")
    assert r.status_code == 200 and r.json() == {"stopped": [running, paused]}
    assert app.trial(running)["pause_reason"] == "estop"
    assert app.trial(idle)["state"] == "created"
    assert app.http.post("/api/estop").json() == {"stopped": [running, paused]}  # paused ones


def _commands(app: App, tid: str, count: int) -> None:
    for seq in range(count):
        app.server.recorder.command(tid, 1.0 + seq, 0.01 * seq, seq, (0.5, 0.0), (0.4, 0.0), "ok")


def test_commands_come_a_page_at_a_time_with_a_link_to_the_next(app: App) -> None:
    tid = app.create()["id"]
    _commands(app, tid, 5)
    r = app.http.get(f"/api/trials/{tid}/commands", params={"limit": 2})
    assert [c["seq"] for c in r.json()] == [0, 1]
    assert r.headers["link"] == (f'<{BASE}/api/trials/{tid}/commands?offset=2&limit=2>; rel="next"')
    r = app.http.get(f"/api/trials/{tid}/commands", params={"offset": 4, "limit": 2})
    assert [c["seq"] for c in r.json()] == [4] and "link" not in r.headers
    first = app.http.get(f"/api/trials/{tid}/commands").json()[0]
    assert first == {
        "wall": 1.0,
        "t": 0.0,
        "seq": 0,
        "vx": 0.5,
        "vy": 0.0,
        "ux": 0.4,
        "uy": 0.0,
        "status": "ok",
    }
    for bad in ({"limit": COMMANDS_PAGE_MAX + 1}, {"limit": 0}, {"offset": -1}):
        assert app.http.get(f"/api/trials/{tid}/commands", params=bad).status_code == 422
    # An offset past SQLite's 64-bit integers (schemathesis found it: it was a 500).
    for offset in (COMMANDS_OFFSET_MAX + 1, 2**64):
        r = app.http.get(f"/api/trials/{tid}/commands", params={"offset": offset})
        assert r.status_code == 422 and "offset" in r.text
    r = app.http.get(f"/api/trials/{tid}/commands", params={"offset": COMMANDS_OFFSET_MAX})
    assert r.status_code == 200 and r.json() == []


def test_a_full_page_of_the_default_size_links_on(app: App) -> None:
    tid = app.create()["id"]
    _commands(app, tid, 3)
    r = app.http.get(f"/api/trials/{tid}/commands", params={"limit": 3})
    assert r.headers["link"].endswith('?offset=3&limit=3>; rel="next"')


def test_the_samples_of_a_finished_trial_are_its_csv(app: App) -> None:
    tid = app.create(overrides=SHORT, operator="proportional")["id"]
    app.act(tid, "start")
    app.wait_state(tid, "finished")
    r = app.http.get(f"/api/trials/{tid}/samples.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.headers["content-disposition"] == f'attachment; filename="{tid}-samples.csv"'
    live = RowLayout(6, ("D", "zshown", "uhsent"))  # a live trial's rows carry the link extras
    assert r.text.startswith(csv_header(live))
    rows = list(csv.reader(io.StringIO(r.text)))
    assert [float(r[0]) for r in rows[1:]] == pytest.approx([0.01 * k for k in range(30)])
    stored = np.concatenate(list(app.server.recorder.sample_chunks(tid, live)))
    assert np.allclose(np.array(rows[1:], dtype=float), stored[:, : len(rows[0])], rtol=1e-11)


def test_the_summary_is_the_one_hrn_run_writes(app: App) -> None:
    tid = app.create(overrides=SHORT, operator="proportional")["id"]
    app.act(tid, "start")
    app.wait_state(tid, "finished")
    r = app.http.get(f"/api/trials/{tid}/summary.json")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.headers["content-disposition"] == f'attachment; filename="{tid}-summary.json"'
    rec = app.server.recorder.trial(tid)
    assert rec is not None and r.json() == json.loads(str(rec.summary))


def test_links_follow_an_allowed_host_header(app: App) -> None:
    r = app.http.post("/api/trials", json={"scenario": "fast"}, headers={"host": "localhost:9"})
    assert r.json()["participant_url"].startswith("http://localhost:9/?trial=")
    tid = r.json()["id"]
    r = app.http.post(f"/api/trials/{tid}/pause", headers={"host": "localhost:9"})
    assert r.status_code == 409  # created: not running, so not paused
    r = app.http.post(f"/api/trials/{tid}/start", headers={"host": "localhost:9"})
    assert r.json()["observer_url"].startswith("http://localhost:9/experimenter?trial=")
    app.act(tid, "stop")


def test_one_edge_has_one_delay(app: App) -> None:
    doc = {
        **FAST,
        "robots": {"count": 2, "accessible": [1]},
        "graph": {"a": 2.0, "b": 1.0, "edges": [[1, 2]]},
    }
    assert app.create(doc)["params"]["channel.delay"] == 0.1


def test_a_start_on_robots_that_are_not_ready_is_503_naming_them(
    app: App, monkeypatch: pytest.MonkeyPatch
) -> None:
    from server.drivers import session

    monkeypatch.setattr(session, "READY_TIMEOUT", 0.2)
    doc = {**FAST, "driver": {"kind": "omni-serial", "port": "/nonexistent/rfcomm7"}}
    tid = app.create(doc)["id"]
    r = app.http.post(f"/api/trials/{tid}/start")
    assert r.status_code == 503
    assert r.json()["detail"].startswith(
        f"cannot start trial {tid}: omni-serial driver on /nonexistent/rfcomm7: "
    )
    assert app.trial(tid)["state"] == "created"


# -- emergency stops through the worker pool: sent at once, awaited together --------------------


def _workers_of(app: App, trials: list[str]) -> list[Any]:
    pool = app.server.trials.pool
    assert pool is not None
    indices = {app.trial(t)["timing"]["worker"] for t in trials}
    return [w for w in pool.workers if w.index in indices]


def _when(check: Any, then: Any, bound: float = 20.0) -> Any:
    """A thread that runs ``then()`` once ``check()`` holds (or after ``bound`` s, so that
    the request it waits for ends either way); its ``seen`` says whether it held."""
    import threading

    seen: list[bool] = []

    def watch() -> None:
        end = time.monotonic() + bound
        while not check() and time.monotonic() < end:
            time.sleep(0.005)
        seen.append(bool(check()))
        then()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread, seen


def test_the_estop_of_every_trial_is_sent_to_every_worker_before_any_answers(
    app: App,
) -> None:
    import os
    import signal

    trials = [app.create(overrides={"sim.duration": 30.0})["id"] for _ in range(4)]
    for t in trials:
        app.act(t, "start")
    workers = _workers_of(app, trials)
    assert len(workers) == 2  # the pool's two workers, two trials each
    # Each has stepped before its worker is stopped (on a loaded machine a start's first
    # tick can come after the SIGSTOP, and its estop would land at t = 0).
    end = time.monotonic() + 10
    while any(app.trial(t)["t"] == 0 for t in trials) and time.monotonic() < end:
        time.sleep(0.01)
    pids = [w.pid for w in workers]
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)

    def continued() -> None:
        for pid in pids:
            os.kill(pid, signal.SIGCONT)

    # Stopped workers answer nothing: all four estops in flight at once, or the POST
    # would wait for the first before it sent the second.
    thread, seen = _when(lambda: sum(len(w._replies) for w in workers) == 4, continued)
    r = app.http.post("/api/estop")
    thread.join()
    assert seen == [True]
    assert r.status_code == 200 and r.json() == {"stopped": trials}
    for t in trials:
        view = app.trial(t)
        assert (view["state"], view["pause_reason"]) == ("paused", "estop")
        (estop,) = [
            e for e in app.http.get(f"/api/trials/{t}/events").json() if e["kind"] == "estop"
        ]
        assert estop["was"] == "running" and estop["t"] > 0


def test_a_worker_killed_during_an_estop_answers_503_and_the_trial_is_interrupted(
    app: App,
) -> None:
    import os
    import signal

    doomed = app.create(overrides={"sim.duration": 30.0})["id"]
    app.act(doomed, "start")
    end = time.monotonic() + 20
    while app.trial(doomed)["timing"]["ticks"] < 50:  # two batches stored
        assert time.monotonic() < end, "no batch from the worker"
        time.sleep(0.02)
    (worker,) = _workers_of(app, [doomed])
    pid = worker.pid
    os.kill(pid, signal.SIGSTOP)
    thread, seen = _when(lambda: len(worker._replies) == 1, lambda: os.kill(pid, signal.SIGKILL))
    r = app.http.post(f"/api/trials/{doomed}/estop")
    thread.join()
    assert seen == [True]
    why = f"worker {worker.index} died (exit code -9)"
    assert r.status_code == 503, r.text
    assert r.json()["detail"] == f"cannot emergency-stop trial {doomed}: {why}; it is interrupted"
    view = app.trial(doomed)
    assert view["state"] == "interrupted"
    events = app.http.get(f"/api/trials/{doomed}/events").json()
    assert [e["kind"] for e in events][-1] == "interrupted" and events[-1]["reason"] == why
    rows = app.http.get(f"/api/trials/{doomed}/samples.csv").text.splitlines()
    assert len(rows) - 1 == view["ticks"] >= 50  # nothing stored is lost
    # The estop of all no longer finds it; a trial on the replacement stops.
    other = app.create(overrides={"sim.duration": 30.0})["id"]
    app.act(other, "start")
    assert app.http.post("/api/estop").json() == {"stopped": [other]}


def test_an_estop_of_all_with_a_worker_killed_answers_503_naming_it_and_the_stopped(
    app: App,
) -> None:
    import os
    import signal

    doomed, spared = (app.create(overrides={"sim.duration": 30.0})["id"] for _ in range(2))
    app.act(doomed, "start")
    app.act(spared, "start")
    (worker,) = _workers_of(app, [doomed])
    assert _workers_of(app, [spared])[0] is not worker
    pid = worker.pid
    os.kill(pid, signal.SIGSTOP)
    thread, seen = _when(lambda: len(worker._replies) == 1, lambda: os.kill(pid, signal.SIGKILL))
    r = app.http.post("/api/estop")
    thread.join()
    assert seen == [True]
    why = f"worker {worker.index} died (exit code -9)"
    assert r.status_code == 503, r.text
    assert r.json() == {
        "detail": f"cannot emergency-stop trial {doomed}: {why}; it is interrupted",
        "stopped": [spared],
    }
    assert app.trial(doomed)["state"] == "interrupted"
    assert app.trial(spared)["pause_reason"] == "estop"
