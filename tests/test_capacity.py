"""Admission control (server/capacity.py): the limit from --max-trials or the measured costs,
the count of places held, the 503 of a start beyond it (REST, autostart, a study session's
ready) with running / limit / source, and the load view. The real-server test is
tests/test_capacity_server.py."""

from __future__ import annotations

import itertools
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server import capacity
from server.capacity import (
    BUDGET,
    CLIENTS,
    INPROCESS_BUDGET,
    SEND_COST,
    WARN_SHARE,
    AtCapacity,
    Capacity,
    Costs,
    count,
    limit_for,
    measure,
)
from server.errors import Unavailable
from tests.apps import App, in_process, message


def costs(step: float, fanout: float) -> Costs:
    """Costs that take ``step`` and ``fanout`` core-seconds a second (dt 10 ms, 60 Hz)."""
    c = Costs(tick=step * 0.01, dt=0.01, frame=fanout / 60 - CLIENTS * SEND_COST, rate=60.0)
    assert c.frame > 0
    return c


#: Costs whose limits are easy to check by hand: stepping 1% of a core, the frames 3%.
COSTS = costs(0.01, 0.03)
#: An operator-driven trial that runs for a minute (stopped by each test).
LONG = {"scenario": "fast", "operator": "proportional", "overrides": {"sim.duration": 60.0}}


# -- the rule ---------------------------------------------------------------------------------


def test_the_costs_per_second_are_the_tick_over_dt_and_the_frames_at_the_rate() -> None:
    c = Costs(tick=2e-4, dt=0.01, frame=1e-5, rate=50.0)
    assert c.step == pytest.approx(0.02)
    assert c.fanout == pytest.approx(50.0 * (1e-5 + CLIENTS * SEND_COST))
    assert c.as_dict() == {
        "tick": 2e-4,
        "dt": 0.01,
        "frame": 1e-5,
        "rate": 50.0,
        "step": c.step,
        "fanout": c.fanout,
    }
    assert COSTS.step == pytest.approx(0.01) and COSTS.fanout == pytest.approx(0.03)


def test_the_api_process_bounds_the_limit_when_the_frames_cost_most() -> None:
    # API: 0.6 / 0.03 = 20; machine: 0.6 * 8 / 0.04 = 120; workers: 0.6 * 8 / 0.01 = 480.
    assert BUDGET == 0.6
    assert limit_for(COSTS, workers=8, cores=8) == 20


def test_the_machine_bounds_the_limit_when_api_and_workers_share_few_cores() -> None:
    # API: 0.6 / 0.03 = 20; machine: 0.6 * 2 / 0.12 = 10; workers: 0.6 * 2 / 0.09 = 13.3.
    assert limit_for(costs(0.09, 0.03), workers=2, cores=2) == 10
    # One more worker than cores steps on the cores there are.
    assert limit_for(costs(0.09, 0.03), workers=3, cores=2) == 10


def test_the_workers_bound_the_limit_when_stepping_costs_most() -> None:
    heavy = Costs(tick=5e-3, dt=0.01, frame=1e-6, rate=1.0)  # step 0.5, fanout 0.00036
    # workers: 0.6 * w / 0.5; machine: 0.6 * 8 / 0.50036 = 9.59
    assert limit_for(heavy, workers=1, cores=8) == 1  # 1.2
    assert limit_for(heavy, workers=3, cores=8) == 3  # 3.6
    assert limit_for(heavy, workers=16, cores=8) == 9  # the machine: 9.58
    assert limit_for(heavy, workers=16, cores=4) == limit_for(heavy, workers=4, cores=4) == 4


def test_in_process_trials_share_one_core_with_a_smaller_budget() -> None:
    # 0.3 / (0.03 + 0.01) = 7.5, whatever the cores.
    assert INPROCESS_BUDGET == 0.3
    assert limit_for(COSTS, workers=0, cores=8) == 7
    # One worker on one core: the machine's 0.6 / 0.04 = 15, the worker's budget, not 7.
    assert limit_for(COSTS, workers=1, cores=1) == 15
    assert limit_for(COSTS, workers=-1, cores=1) == 7


def test_the_limit_is_never_below_one_trial() -> None:
    slow = Costs(tick=1.0, dt=0.01, frame=1.0, rate=60.0)
    assert limit_for(slow, workers=0, cores=1) == 1
    assert limit_for(slow, workers=4, cores=4) == 1
    # No core count (os.cpu_count() None) counts as one core.
    assert limit_for(costs(0.09, 0.03), workers=2, cores=0) == 5  # 0.6 / 0.12


@pytest.mark.parametrize(
    "bad",
    [
        Costs(0.0, 0.01, 1e-5, 60.0),
        Costs(1e-4, 0.01, -1.0, 60.0),
        Costs(-1e-4, 0.01, 1e-5, 60.0),
        Costs(1e-4, 0.01, -CLIENTS * SEND_COST, 60.0),  # fanout exactly 0
    ],
)
def test_costs_that_take_no_time_are_refused(bad: Costs) -> None:
    with pytest.raises(ValueError, match="expected a tick and a frame that take time"):
        limit_for(bad, 2, 2)


def test_the_constants_say_what_the_docs_say() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "server.md").read_text()
    for name, value in (
        ("BUDGET", BUDGET),
        ("INPROCESS_BUDGET", INPROCESS_BUDGET),
        ("CLIENTS", CLIENTS),
        ("WARN_SHARE", WARN_SHARE),
    ):
        assert f"`{name} = {value:g}`" in text, name
    assert f"`SEND_COST = {SEND_COST * 1e6:g} µs`" in text


# -- the measurement --------------------------------------------------------------------------


def test_the_measurement_times_ticks_and_frames_of_the_shipped_scenario() -> None:
    ticks = itertools.count()

    def clock() -> float:  # each call 1 ms later: every round is 1 ms long
        return next(ticks) * 1e-3

    c = measure(clock=clock)
    assert c.tick == pytest.approx(1e-3 / capacity.PROBE_TICKS)
    assert c.frame == pytest.approx(1e-3 / capacity.PROBE_TICKS)
    assert (c.dt, c.rate) == (0.01, 60.0)  # paper-delay's
    assert capacity.PROBE.name == "paper-delay.toml" and capacity.PROBE.is_file()


def test_the_measurement_takes_the_median_round() -> None:
    # Rounds of 1, 9, 2, 8, 3 units (ticks), then 1, 1, 1, 50, 1 (frames): the medians.
    times = iter(
        itertools.accumulate([0, 1, 0, 9, 0, 2, 0, 8, 0, 3, 0, 1, 0, 1, 0, 1, 0, 50, 0, 1])
    )
    c = measure(clock=lambda: float(next(times)))
    assert c.tick == pytest.approx(3 / capacity.PROBE_TICKS)
    assert c.frame == pytest.approx(1 / capacity.PROBE_TICKS)


def test_a_real_measurement_gives_positive_costs() -> None:
    c = measure()
    assert 0 < c.tick < c.dt and 0 < c.frame < 1.0
    assert limit_for(c, 2, 2) >= 1


# -- Capacity ---------------------------------------------------------------------------------


def test_max_trials_is_the_limit_and_nothing_is_measured() -> None:
    def never() -> Costs:
        raise AssertionError("measured although --max-trials was given")

    c = Capacity.of(3, workers=2, cores=2, measured=never)
    assert (c.limit, c.source, c.workers, c.cores, c.costs) == (3, "--max-trials", 2, 2, None)


def test_without_max_trials_the_limit_is_measured() -> None:
    c = Capacity.of(None, workers=8, cores=8, measured=lambda: COSTS)
    assert (c.limit, c.source, c.costs, c.workers, c.cores) == (20, "measured", COSTS, 8, 8)
    assert Capacity.of(None, 0, 2, measured=lambda: COSTS).limit == 7


def test_a_limit_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="capacity limit 0: expected at least 1 trial"):
        Capacity(0, "measured", 1, 1)


@pytest.mark.parametrize(
    ("limit", "warn_at"), [(1, 1), (2, 1), (4, 3), (5, 4), (10, 8), (11, 8), (40, 32)]
)
def test_the_console_warns_from_warn_share_of_the_limit(limit: int, warn_at: int) -> None:
    c = Capacity(limit, "--max-trials", 1, 1)
    assert c.warn_at == warn_at
    assert c.level(warn_at - 1) == "ok"
    assert c.level(warn_at) == ("high" if warn_at < limit else "full")
    assert c.level(limit - 1) == ("high" if limit - 1 >= warn_at else "ok")
    assert c.level(limit) == c.level(limit + 1) == "full"


def test_admit_refuses_at_the_limit_naming_running_limit_and_source() -> None:
    c = Capacity(2, "--max-trials", 1, 1)
    c.admit("t1", 0)
    c.admit("t1", 1)
    with pytest.raises(AtCapacity) as refused:
        c.admit("t9", 2)
    exc = refused.value
    assert isinstance(exc, Unavailable) and exc.status == 503
    assert str(exc) == (
        "cannot start trial t9: the server is at capacity: 2 trials running or paused, the "
        "limit is 2 (--max-trials); stop one, or try again when one has ended"
    )
    assert exc.extra() == {"running": 2, "limit": 2, "source": "--max-trials"}
    assert (exc.trial, exc.running, exc.limit, exc.source) == ("t9", 2, 2, "--max-trials")
    with pytest.raises(AtCapacity, match="3 trials running or paused, the limit is 2"):
        c.admit("t9", 3)


def test_a_measured_limit_says_so_and_how_to_set_it() -> None:
    c = Capacity(1, "measured", 1, 1, COSTS)
    with pytest.raises(AtCapacity) as refused:
        c.admit("x", 1)
    assert str(refused.value) == (
        "cannot start trial x: the server is at capacity: 1 trial running or paused, the limit "
        "is 1 (measured at start-up; --max-trials sets it); stop one, or try again when one "
        "has ended"
    )
    assert refused.value.extra()["source"] == "measured"


def test_count_holds_running_paused_and_connecting_trials() -> None:
    assert count([]) == {"running": 0, "paused": 0, "starting": 0}
    states = [
        ("running", False),
        ("paused", False),
        ("paused", False),
        ("created", True),
        ("created", True),
        ("created", False),
        ("finished", False),
        ("interrupted", False),
    ]
    assert count(states) == {"running": 1, "paused": 2, "starting": 2}


def test_the_view_is_the_load_and_where_its_limit_came_from() -> None:
    c = Capacity(5, "measured", 2, 4, COSTS)
    counts = {"running": 3, "paused": 1, "starting": 0}
    assert c.view(4, counts, clients=7) == {
        "running": 4,
        "limit": 5,
        "source": "measured",
        "level": "high",
        "warn_at": 4,
        "warn_share": WARN_SHARE,
        "workers": 2,
        "cores": 4,
        "states": counts,
        "clients": 7,
        "measured": COSTS.as_dict(),
    }
    assert Capacity(5, "--max-trials", 0, 1).view(0, counts, 0)["measured"] is None


# -- the server: every path that starts a trial -----------------------------------------------


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path, max_trials=2) as a:
        yield a


def _start(app: App, trial: str) -> Any:
    return app.http.post(f"/api/trials/{trial}/start")


def test_a_start_beyond_max_trials_is_503_and_the_running_go_on(app: App) -> None:
    a, b, c = (app.create(**LONG)["id"] for _ in range(3))
    app.act(a, "start")
    app.act(b, "start")
    r = _start(app, c)
    assert r.status_code == 503
    assert r.json() == {
        "detail": f"cannot start trial {c}: the server is at capacity: 2 trials running or "
        "paused, the limit is 2 (--max-trials); stop one, or try again when one has ended",
        "running": 2,
        "limit": 2,
        "source": "--max-trials",
    }
    assert app.trial(c)["state"] == "created"
    assert [app.trial(t)["state"] for t in (a, b)] == ["running", "running"]
    # A paused trial keeps its place, and resuming it is never refused.
    app.act(a, "pause")
    assert _start(app, c).status_code == 503
    assert app.act(a, "resume")["state"] == "running"
    # Once one ends, the place is free.
    app.act(b, "stop")
    assert app.act(c, "start")["state"] == "running"
    assert app.http.get("/api/load").json()["running"] == 2
    for t in (a, c):
        app.act(t, "stop")


def test_the_load_counts_the_places_and_says_where_the_limit_came_from(app: App) -> None:
    r = app.http.get("/api/load")
    assert r.status_code == 200
    body = r.json()
    assert {k: body[k] for k in ("running", "limit", "source", "level", "warn_at")} == {
        "running": 0,
        "limit": 2,
        "source": "--max-trials",
        "level": "ok",
        "warn_at": 1,
    }
    assert body["measured"] is None and body["workers"] == app.server.settings.worker_count()
    a = app.create(**LONG)["id"]
    app.act(a, "start")
    app.act(a, "pause")
    with app.ws({"id": a}, role="observer"):
        body = app.http.get("/api/load").json()
        assert body["states"] == {"running": 0, "paused": 1, "starting": 0}
        assert (body["running"], body["level"], body["clients"]) == (1, "high", 1)
    app.act(a, "stop")
    assert app.http.get("/api/load").json()["running"] == 0
    assert app.http.get("/api/load", headers={"Authorization": "Bearer x"}).status_code == 403


def test_an_autostart_at_capacity_waits_created_and_says_why(app: App) -> None:
    a, b = (app.create(**LONG)["id"] for _ in range(2))
    app.act(a, "start")
    app.act(b, "start")
    waiting = app.create("fast", autostart=True)
    with app.ws(waiting) as ws:
        message(ws, "hello")
        while "capacity" not in (status := message(ws, "status"))["reason"]:
            pass
        assert status["state"] == "created"
        assert status["reason"].startswith(f"waiting: cannot start trial {waiting['id']}: ")
        assert app.trial(waiting["id"])["state"] == "created"
        events = app.http.get(f"/api/trials/{waiting['id']}/events").json()
        (event,) = [e for e in events if e["kind"] == "at-capacity"]
        assert (event["running"], event["limit"], event["source"]) == (2, 2, "--max-trials")
        assert event["reason"] == status["reason"].removeprefix("waiting: ")
        # The experimenter frees a place and starts it.
        app.act(a, "stop")
        assert app.act(waiting["id"], "start")["state"] == "running"
    for t in (b, waiting["id"]):
        app.act(t, "stop")


def test_a_server_without_max_trials_measures_its_limit(tmp_path: Path) -> None:
    with in_process(tmp_path) as a:
        body = a.http.get("/api/load").json()
        assert body["source"] == "measured" and body["limit"] >= 1
        assert body["measured"]["dt"] == 0.01 and body["measured"]["tick"] > 0


def test_a_study_session_ready_at_capacity_is_503(tmp_path: Path) -> None:
    from server.api.deps import SHIPPED
    from tests.servers import write_fast
    from tests.test_api_studies import QUICK

    shutil.copytree(SHIPPED, tmp_path / "shipped")
    write_fast(tmp_path / "shipped")
    with in_process(tmp_path, max_trials=1) as app:
        assert app.http.post("/api/studies", json=QUICK).status_code == 201
        busy = app.create(**LONG)["id"]
        app.act(busy, "start")
        r = app.http.post("/api/studies/quick/sessions", json={"participant": "p1"})
        sid = r.json()["id"]
        app.http.post(f"/api/sessions/{sid}/steps/0", json={"accept": True})
        view = app.http.post(f"/api/sessions/{sid}/steps/1", json={}).json()
        step = view["current"]
        assert step["kind"] == "practice"
        with app.ws({"id": step["trial"]}, token=step["participant_token"]) as ws:
            message(ws, "hello")
            r = app.http.post(f"/api/sessions/{sid}/steps/{step['index']}", json={"ready": True})
            assert r.status_code == 503
            assert (r.json()["running"], r.json()["limit"]) == (1, 1)
            assert f"cannot start trial {step['trial']}: the server is at capacity" in r.text
            assert app.trial(step["trial"])["state"] == "created"
            app.act(busy, "stop")
            r = app.http.post(f"/api/sessions/{sid}/steps/{step['index']}", json={"ready": True})
            assert r.status_code == 200, r.text


def test_the_openapi_declares_the_503_at_capacity_on_the_routes_that_start(app: App) -> None:
    doc = app.http.get("/openapi.json").json()
    start = doc["paths"]["/api/trials/{trial}/start"]["post"]["responses"]["503"]
    assert start["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/Unavailable"
    }
    assert "at capacity" in start["description"]
    ready = doc["paths"]["/api/sessions/{session}/steps/{index}"]["post"]["responses"]["503"]
    assert "at capacity" in ready["description"]
    stop = doc["paths"]["/api/trials/{trial}/stop"]["post"]["responses"]["503"]
    assert "at capacity" not in stop["description"]
    assert stop["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/Error"}
    schema = doc["components"]["schemas"]["Unavailable"]
    assert set(schema["properties"]) == {"detail", "running", "limit", "source"}
    assert "/api/load" in doc["paths"]


def test_the_measurement_steps_a_live_trial_and_encodes_both_roles(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from server.broadcast import Frames
    from server.simulation import Simulation

    steps: list[tuple[bool, bool]] = []
    encoded: list[str] = []
    step, participant, observer = Simulation.step, Frames.participant, Frames.observer

    def spy_step(self: Simulation, u: Any, row: Any = None) -> Any:
        steps.append((self.layout.zshown is not None, row is not None and len(row) > 1))
        return step(self, u, row)

    def spy_participant(self: Frames, *args: Any) -> Any:
        encoded.append("participant")
        return participant(self, *args)

    def spy_observer(self: Frames, *args: Any) -> Any:
        encoded.append("observer")
        return observer(self, *args)

    monkeypatch.setattr(Simulation, "step", spy_step)
    monkeypatch.setattr(Frames, "participant", spy_participant)
    monkeypatch.setattr(Frames, "observer", spy_observer)
    measure()
    # A live simulation (its rows carry zshown), each tick into a row of its own.
    n = capacity.PROBE_WARMUP + capacity.PROBE_ROUNDS * capacity.PROBE_TICKS
    assert steps == [(True, True)] * n
    assert encoded == ["participant", "observer"] * capacity.PROBE_ROUNDS * capacity.PROBE_TICKS
