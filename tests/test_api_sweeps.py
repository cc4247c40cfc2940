"""``/api/sweeps`` in the test process (tests/apps.py): a sweep posted, run in its child
process, followed to done, its results.csv and map; what is refused and how it is named (a
bad document, a scenario not in the library, too many runs, a second sweep while one runs);
what a restarted server lists. One end to end against ``hrn serve`` on 127.0.0.1."""

from __future__ import annotations

import csv
import json
import multiprocessing
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from matplotlib.image import imread

from server import sweepjobs
from server.sweepjobs import MAX_RUNNING_SWEEPS, MAX_SWEEP_RUNS, SweepJobs
from tests.apps import App, in_process
from tests.servers import TOKEN, process_server

#: Seconds a test waits for a small sweep's child process (its imports included) at most.
WAIT = 240.0
#: A sweep of four short runs of the test library's ``fast`` scenario.
SMALL: dict[str, Any] = {
    "scenario": "fast",
    "fixed": {"sim.duration": 1.0},
    "grid": {"graph.a": [1.0, 2.0], "channel.delay": [0.1, 0.2]},
}


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path) as running:
        yield running


def jobs_of(app: App) -> SweepJobs:
    return app.http.app.state.sweeps  # type: ignore[attr-defined,no-any-return]


def post(app: App, doc: Mapping[str, Any]) -> dict[str, Any]:
    r = app.http.post("/api/sweeps", json=dict(doc))
    assert r.status_code == 202, r.text
    out: dict[str, Any] = r.json()
    return out


def wait_done(app: App, sweep_id: str) -> dict[str, Any]:
    jobs_of(app).wait(sweep_id, WAIT)
    r = app.http.get(f"/api/sweeps/{sweep_id}")
    assert r.status_code == 200, r.text
    out: dict[str, Any] = r.json()
    return out


def test_a_sweep_runs_in_the_background_to_its_results_and_map(app: App, tmp_path: Path) -> None:
    started = post(app, SMALL)
    assert started["runs"] == 4 and started["state"] == "running"
    sweep_id = started["id"]
    assert sweepjobs.is_id(sweep_id)
    status = wait_done(app, sweep_id)
    assert status == {
        "id": sweep_id,
        "state": "done",
        "done": 4,
        "total": 4,
        "cached": 0,
        "rate": status["rate"],
        "eta": 0.0,
        "error": None,
        "scenario": "fast",
        "keys": ["graph.a", "channel.delay"],
        "created": status["created"],
    }
    assert status["rate"] > 0
    folder = tmp_path / "sweeps" / sweep_id  # beside the database by default
    assert {p.name for p in folder.iterdir()} >= {"request.json", "results.csv", "sweep.json"}
    request = json.loads((folder / "request.json").read_text())
    assert request["runs"] == 4 and request["workers"] == sweepjobs.SWEEP_WORKERS
    assert json.loads((folder / "sweep.json").read_text())["workers"] == sweepjobs.SWEEP_WORKERS
    r = app.http.get(f"/api/sweeps/{sweep_id}/results.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.content == (folder / "results.csv").read_bytes()
    rows = list(csv.DictReader(r.text.splitlines()))
    assert [(row["graph.a"], row["channel.delay"]) for row in rows] == [
        ("1.0", "0.1"),
        ("1.0", "0.2"),
        ("2.0", "0.1"),
        ("2.0", "0.2"),
    ]
    listed = app.http.get("/api/sweeps").json()
    assert [s["id"] for s in listed] == [sweep_id] and listed[0]["state"] == "done"
    # The map: by default arrival_time over the first two keys; or as asked.
    r = app.http.get(f"/api/sweeps/{sweep_id}/map.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    png = tmp_path / "m.png"
    png.write_bytes(r.content)
    assert imread(png).shape[1] > 300
    q = {"x": "channel.delay", "y": "", "measure": "final_max_error", "facet": "graph.a"}
    r = app.http.get(f"/api/sweeps/{sweep_id}/map.png", params=q)
    assert r.status_code == 200 and r.content != png.read_bytes()


@pytest.mark.parametrize(
    ("query", "field", "said"),
    [
        ({"measure": "nope"}, "measure", "--measure nope: not a measure of this sweep; measures:"),
        ({"x": "graph.b"}, "x", "--x graph.b: not a swept key of this sweep; keys: graph.a, "),
        ({"x": "graph.a", "y": "graph.a"}, "y", "--y graph.a: already on another axis"),
        ({"facet": "sim.seed"}, "facet", "--facet sim.seed: not a swept key"),
    ],
)
def test_a_bad_map_query_is_422_naming_it(
    app: App, query: dict[str, str], field: str, said: str
) -> None:
    sweep_id = post(app, SMALL)["id"]
    assert wait_done(app, sweep_id)["state"] == "done"
    r = app.http.get(f"/api/sweeps/{sweep_id}/map.png", params=query)
    assert r.status_code == 422, r.text
    (problem,) = r.json()["detail"]
    assert problem["field"] == field and problem["message"].startswith(said)


@pytest.mark.parametrize(
    ("doc", "field", "said"),
    [
        ({**SMALL, "scenario": "nowhere"}, "scenario", "a scenario of the server's library"),
        ({**SMALL, "scenario": "../shipped/fast"}, "scenario", "one of fast"),
        ({**SMALL, "scenario": 3}, "scenario", "a scenario of the server's library"),
        ({**SMALL, "colour": "red"}, "colour", "unknown key in a sweep"),
        ({**SMALL, "grid": {"graph.a": []}}, "grid.graph.a", "a non-empty list"),
        ({**SMALL, "grid": {"graph.a": [1.0, -2.0]}}, "graph.a", "in run 1 (graph.a = -2.0)"),
        (
            {**SMALL, "grid": {"sim.seed": list(range(MAX_SWEEP_RUNS + 1))}},
            "runs",
            f"at most {MAX_SWEEP_RUNS} runs (MAX_SWEEP_RUNS)",
        ),
    ],
)
def test_a_bad_sweep_is_422_naming_the_key_and_nothing_starts(
    app: App, tmp_path: Path, doc: dict[str, Any], field: str, said: str
) -> None:
    r = app.http.post("/api/sweeps", json=doc)
    assert r.status_code == 422, r.text
    problems = r.json()["detail"]
    assert any(p["field"] == field and said in p["message"] for p in problems), problems
    assert app.http.get("/api/sweeps").json() == []
    assert not (tmp_path / "sweeps").exists() or not list((tmp_path / "sweeps").iterdir())


def test_a_body_that_is_not_a_sweep_document_is_422(app: App) -> None:
    r = app.http.post(
        "/api/sweeps", content=b"[1, 2]", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422
    assert r.json()["detail"][0]["message"] == "expected a JSON object (a sweep)"
    toml = 'scenario = "fast"\n[fixed]\n"sim.duration" = 0.5\n[grid]\n"graph.a" = [1.0]\n'
    r = app.http.post("/api/sweeps", content=toml, headers={"content-type": "application/toml"})
    assert r.status_code == 202, r.text
    assert wait_done(app, r.json()["id"])["state"] == "done"


def test_an_unknown_sweep_is_404_and_the_routes_need_the_token(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        for path in ("/api/sweeps/0123456789ab", "/api/sweeps/..", "/api/sweeps/x/results.csv"):
            r = app.http.get(path)
            assert r.status_code == 404, path
        r = app.http.get("/api/sweeps/0123456789ab/map.png")
        assert r.status_code == 404 and r.json()["detail"] == "no sweep '0123456789ab'"
    with in_process(tmp_path, auth=False) as app:
        assert app.http.get("/api/sweeps").status_code == 401
        assert app.http.post("/api/sweeps", json=SMALL).status_code == 401
        bad = {"Authorization": "Bearer nope"}
        assert app.http.get("/api/sweeps", headers=bad).status_code == 403


def gated(
    document: Mapping[str, Any],
    base: str,
    out: str,
    workers: int,
    reports: multiprocessing.Queue[tuple[str, Any]],
) -> None:
    """The child, held until its folder has ``go`` (or ``fail``) in it: a sweep that is
    surely running while a test looks at it."""
    end = time.monotonic() + WAIT
    while time.monotonic() < end:
        if Path(out, "fail").exists():
            raise SystemExit(3)
        if Path(out, "go").exists():
            break
        time.sleep(0.02)
    reports.put(("progress", (1, 0, 2.0)))
    sweepjobs.run_child(document, base, out, workers, reports)


def _gated_app(app: App) -> SweepJobs:
    jobs = SweepJobs(app.server.settings.sweeps_folder(), target=gated)
    app.http.app.state.sweeps = jobs  # type: ignore[attr-defined]
    return jobs


def _until(check: Any) -> None:
    end = time.monotonic() + WAIT
    while not check():
        assert time.monotonic() < end, "not within WAIT"
        time.sleep(0.02)


def test_one_sweep_at_a_time_and_no_results_before_it_is_done(app: App, tmp_path: Path) -> None:
    jobs = _gated_app(app)
    first = post(app, SMALL)["id"]
    status = app.http.get(f"/api/sweeps/{first}").json()
    assert status["state"] == "running" and status["done"] == 0 and status["eta"] is None
    r = app.http.post("/api/sweeps", json=SMALL)
    assert r.status_code == 409
    assert r.json()["detail"] == (
        f"sweep {first} is running: the server runs {MAX_RUNNING_SWEEPS} sweep at a time "
        "(MAX_RUNNING_SWEEPS); wait until it is done"
    )
    for what in ("results.csv", "map.png"):
        r = app.http.get(f"/api/sweeps/{first}/{what}")
        assert r.status_code == 409
        assert r.json()["detail"] == (
            f"sweep {first} is running (0 of 4 runs); its results come when it is done"
        )
    (tmp_path / "sweeps" / first / "go").touch()
    _until(lambda: app.http.get(f"/api/sweeps/{first}").json()["done"] > 0)
    assert jobs.wait(first, WAIT).state == "done"
    assert post(app, SMALL)["id"] != first  # the next one may start


def test_a_sweep_whose_process_dies_is_failed_with_why(app: App, tmp_path: Path) -> None:
    _gated_app(app)
    sweep_id = post(app, SMALL)["id"]
    (tmp_path / "sweeps" / sweep_id / "fail").touch()
    status = wait_done(app, sweep_id)
    assert status["state"] == "failed"
    assert status["error"] == "the sweep's process ended with exit code 3"
    r = app.http.get(f"/api/sweeps/{sweep_id}/results.csv")
    assert r.status_code == 409
    assert r.json()["detail"] == (
        f"sweep {sweep_id} is failed: the sweep's process ended with exit code 3; its "
        "results come when it is done"
    )
    assert post(app, SMALL)["state"] == "running"  # a failed sweep does not hold the slot


def test_a_failure_inside_the_sweep_is_its_error(app: App, tmp_path: Path) -> None:
    # The library's scenario goes away between the request and the child's start.
    _gated_app(app)
    sweep_id = post(app, SMALL)["id"]
    (tmp_path / "shipped" / "fast.toml").rename(tmp_path / "fast.toml")
    (tmp_path / "sweeps" / sweep_id / "go").touch()
    status = wait_done(app, sweep_id)
    assert status["state"] == "failed" and status["error"].startswith("SweepError: sweep:")
    assert "fast" in status["error"]
    error = (tmp_path / "sweeps" / sweep_id / "error.txt").read_text()
    assert error == status["error"] + "\n"


def test_a_restarted_server_lists_its_sweeps_from_their_folders(tmp_path: Path) -> None:
    with in_process(tmp_path) as app:
        done = post(app, SMALL)["id"]
        assert wait_done(app, done)["state"] == "done"
        _gated_app(app)
        held = post(app, SMALL)["id"]
    # The lifespan stopped the held one: it says so.
    assert not (tmp_path / "sweeps" / held / "sweep.json").exists()
    error = (tmp_path / "sweeps" / held / "error.txt").read_text()
    assert error == sweepjobs.INTERRUPTED + "\n"
    # A folder a killed server left (no error.txt) says the same; other folders are no sweep.
    (tmp_path / "sweeps" / held / "error.txt").unlink()
    (tmp_path / "sweeps" / "not-a-sweep").mkdir()
    (tmp_path / "sweeps" / "0123456789ab").mkdir()  # no request.json
    with in_process(tmp_path) as app:
        listed = {s["id"]: s for s in app.http.get("/api/sweeps").json()}
        assert set(listed) == {done, held}
        assert listed[done]["state"] == "done" and listed[done]["done"] == 4
        assert listed[held]["state"] == "failed"
        assert listed[held]["error"] == sweepjobs.INTERRUPTED
        assert app.http.get(f"/api/sweeps/{done}/results.csv").status_code == 200


def test_the_sweeps_folder_is_its_setting(tmp_path: Path) -> None:
    with in_process(tmp_path, sweeps=tmp_path / "elsewhere") as app:
        sweep_id = post(app, SMALL)["id"]
        assert wait_done(app, sweep_id)["state"] == "done"
    assert (tmp_path / "elsewhere" / sweep_id / "results.csv").is_file()


def test_end_to_end_against_hrn_serve(tmp_path: Path) -> None:
    """A real server on 127.0.0.1: the sweep posted, polled over HTTP to done, its
    results and map fetched; a trial still runs beside it."""
    with process_server(tmp_path) as (live, _):
        r = live.http.post("/api/sweeps", json=SMALL)
        assert r.status_code == 202, r.text
        sweep_id = r.json()["id"]
        trial = live.create(overrides={"sim.duration": 0.5}, operator="proportional")
        live.act(trial["id"], "start")
        end = time.monotonic() + WAIT
        while (status := live.http.get(f"/api/sweeps/{sweep_id}").json())["state"] == "running":
            assert time.monotonic() < end, status
            time.sleep(0.1)
        assert status["state"] == "done" and status["done"] == status["total"] == 4
        live.wait_state(trial["id"], "finished")
        r = live.http.get(f"/api/sweeps/{sweep_id}/results.csv")
        assert r.status_code == 200 and len(r.text.splitlines()) == 5
        r = live.http.get(f"/api/sweeps/{sweep_id}/map.png", params={"measure": "tracking_rms"})
        assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n"
        r = live.http.get("/api/sweeps", headers={"Authorization": f"Bearer {TOKEN}x"})
        assert r.status_code == 403


def test_a_scenario_not_in_the_library_lists_the_library(app: App, tmp_path: Path) -> None:
    from tests.servers import write_fast

    write_fast(tmp_path / "user", name="other")
    r = app.http.post("/api/sweeps", json={**SMALL, "scenario": "nowhere"})
    assert r.status_code == 422
    assert r.json()["detail"] == [
        {
            "field": "scenario",
            "value": "nowhere",
            "message": "a scenario of the server's library: one of fast, other",
        }
    ]
    (tmp_path / "shipped" / "fast.toml").unlink()
    (tmp_path / "user" / "other.toml").unlink()
    r = app.http.post("/api/sweeps", json=SMALL)
    assert r.json()["detail"][0]["message"] == "a scenario of the server's library: one of none"
