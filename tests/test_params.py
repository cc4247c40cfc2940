"""Live parameters (server/params.py): the planner against the rules of a scenario file,
without a server; then the reproductions of issue 8 (item 4) against a real ``hrn serve``."""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w

from server import scenario as scenario_mod
from server.params import LINKS, MAX_LIVE_DELAY_SLOTS, PARAMS, link_values, plan
from server.scenario import Scenario, ScenarioError
from tests.servers import FAST, Live, Process, process_server, recv

PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper-delay.toml"


def file_with(key: str, value: Any, base: dict[str, Any]) -> str:
    """A scenario file: ``base`` with one field set, as someone would write it."""
    table, name = key.split(".")
    data = {**base, table: {**base.get(table, {}), name: value}}
    return tomli_w.dumps(data)


def problems(exc: ScenarioError) -> list[tuple[str, str]]:
    return [(p.field, p.message) for p in exc.problems]


#: Values that a scenario file refuses, for each live parameter.
REFUSED = [
    ("channel.delay", -0.1),
    ("channel.delay", -1e9),
    ("channel.delay", math.inf),
    ("channel.delay", math.nan),
    ("channel.delay", [0.1, 0.2]),
    ("channel.delay", [0.1, -0.2, 0.3, 0.1, 0.1, 0.1]),
    ("channel.delay", "long"),
    ("channel.delay", [0.1, "x", 0.3, 0.1, 0.1, 0.1]),
    ("operator.gain", 0),
    ("operator.gain", -2.0),
    ("operator.gain", math.inf),
    ("operator.gain", "fast"),
    ("operator.vmax", 0.0),
    ("operator.vmax", -0.2),
    ("operator.vmax", 1e308),  # pymunk: a tick would move a robot more than its radius
    ("operator.vmax", 50.0),
    ("operator.vmax", math.nan),
    ("operator.vmax", [0.2]),
]


@pytest.mark.parametrize(("key", "value"), REFUSED, ids=[f"{k}={v!r}" for k, v in REFUSED])
def test_the_planner_refuses_what_a_file_refuses_with_the_same_message(
    key: str, value: Any
) -> None:
    base = tomllib.loads(PAPER.read_text(encoding="utf-8"))
    with pytest.raises(ScenarioError) as from_file:
        scenario_mod.loads(file_with(key, value, base), source="file")
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as from_plan:
        plan(current, {key: value})
    assert problems(from_plan.value) == problems(from_file.value)
    assert from_plan.value.source == "params"


#: Values near or over the scenario's bounds, on a kinematic plant (no pymunk step rule):
#: whatever the file says of each, the planner says the same.
EDGES = [
    ("operator.vmax", 1e308),
    ("operator.vmax", 100.0),
    ("operator.vmax", 100.5),
    ("operator.gain", 1e308),
    ("operator.gain", 10_000.0),
    ("operator.gain", 1e5),
    ("operator.gain", True),
    ("operator.vmax", "0.3"),
    ("channel.delay", 0),
    ("channel.delay", 1e5),
]


@pytest.mark.parametrize(("key", "value"), EDGES, ids=[f"{k}={v!r}" for k, v in EDGES])
def test_the_planner_agrees_with_the_file_on_every_bound(key: str, value: Any) -> None:
    base = {**tomllib.loads(PAPER.read_text(encoding="utf-8")), "sim": {"plant": "kinematic"}}
    current = Scenario.parse(base)
    try:
        expected = scenario_mod.loads(file_with(key, value, base))
    except ScenarioError as exc:
        with pytest.raises(ScenarioError) as from_plan:
            plan(current, {key: value})
        assert problems(from_plan.value) == problems(exc)
        return
    try:
        planned = plan(current, {key: value})
    except ScenarioError as exc:  # only the live rule may refuse what a file accepts
        assert [p.field for p in exc.problems] == ["channel.delay"], problems(exc)
        assert "MAX_LIVE_DELAY_SLOTS" in exc.problems[0].message
        return
    assert planned.scenario == expected


def test_a_direct_channel_refuses_a_live_delay_as_its_file_does() -> None:
    base = {"channel": {"kind": "direct", "delay": 0.0}, "sim": {"plant": "kinematic"}}
    with pytest.raises(ScenarioError) as from_file:
        scenario_mod.loads(file_with("channel.delay", 0.3, base))
    with pytest.raises(ScenarioError) as from_plan:
        plan(Scenario.parse(base), {"channel.delay": 0.3})
    assert problems(from_plan.value) == problems(from_file.value)


ACCEPTED = [
    ("channel.delay", 0.0),
    ("channel.delay", 2.0),
    ("channel.delay", [0.1, 0.0, 0.3, 0.2, 0.05, 0.4]),
    ("operator.gain", 2.5),
    ("operator.vmax", 0.5),
]


@pytest.mark.parametrize(("key", "value"), ACCEPTED, ids=[f"{k}={v!r}" for k, v in ACCEPTED])
def test_the_planned_scenario_is_the_file_with_that_value(key: str, value: Any) -> None:
    base = tomllib.loads(PAPER.read_text(encoding="utf-8"))
    expected = scenario_mod.loads(file_with(key, value, base))
    current = scenario_mod.load(PAPER)
    planned = plan(current, {key: value})
    assert planned.scenario == expected
    assert planned.base is current
    (change,) = planned.changes
    table, name = key.split(".")
    assert (change.field, change.value) == (key, value)
    assert change.previous == getattr(getattr(current, table), name)


def test_every_bad_field_is_named_at_once() -> None:
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"channel.delay": [1, 2], "operator.gain": 0, "graph.a": 3})
    assert {p.field for p in exc.value.problems} == {"channel.delay", "operator.gain", "graph.a"}
    graph = next(p for p in exc.value.problems if p.field == "graph.a")
    assert graph.message.startswith("not a live parameter; allowed: channel.delay")


def test_a_live_delay_over_the_budget_is_refused_naming_the_limit() -> None:
    current = scenario_mod.load(PAPER)  # dt = 0.01 s, a ring of 6: 12 half-edges
    ticks = MAX_LIVE_DELAY_SLOTS // 12
    ok = plan(current, {"channel.delay": ticks * 0.01})
    assert ok.delays is not None and float(ok.delays.max()) == pytest.approx(ticks * 0.01)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"channel.delay": 1000.0})
    (p,) = exc.value.problems
    assert p.field == "channel.delay" and p.value == 1000.0
    assert "MAX_LIVE_DELAY_SLOTS = 12,000" in p.message and "1,200,000" in p.message
    assert "(100,000 ticks x 12 half-edges)" in p.message
    assert "longer delay in the scenario before the trial starts" in p.message
    print(f"live delay 1000 s refused: {p.message}")


def test_a_file_limit_comes_before_the_live_one() -> None:
    """A delay the file itself refuses gets the file's message; one the file allows but a
    live change may not build gets the live limit. Either way a MAX_ limit is named."""
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"channel.delay": 1e9})
    (p,) = exc.value.problems
    assert p.field == "channel.delay" and "MAX_" in p.message, p.message


def test_a_refused_plan_changes_nothing() -> None:
    current = scenario_mod.load(PAPER)
    before = current.model_dump()
    with pytest.raises(ScenarioError):
        plan(current, {"operator.gain": 2.0, "channel.delay": -1})
    assert current.model_dump() == before


def test_a_live_change_leaves_every_other_field_as_it_was() -> None:
    """A field that is None where its default is not (a rosbridge driver without poses, as a
    JSON scenario can say) stays None in the planned scenario."""
    data = {
        "sim": {"plant": "kinematic"},
        "driver": {"kind": "rosbridge", "pose_topic": None, "cmd_frame": "world"},
    }
    current = Scenario.parse(data)
    planned = plan(current, {"operator.gain": 2.0})
    assert planned.scenario.driver is not None and planned.scenario.driver.pose_topic is None
    operator = current.operator.model_copy(update={"gain": 2.0})
    assert planned.scenario == current.model_copy(update={"operator": operator})


def test_an_unknown_key_is_named_with_its_value_and_every_live_parameter() -> None:
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"graph.a": 3, "operator.gain": 0})  # the unknown key first
    assert [p.field for p in exc.value.problems] == ["graph.a", "operator.gain"]
    unknown = exc.value.problems[0]
    assert unknown.value == 3
    assert unknown.message == f"not a live parameter; allowed: {', '.join(PARAMS)}"
    assert unknown.message.startswith("not a live parameter; allowed: channel.delay, ")
    assert unknown.message.endswith(", display.command_loss, operator.gain, operator.vmax")


def small(count: int, **channel: Any) -> Scenario:
    """A kinematic scenario of ``count`` robots (one edge for 2, none for 1)."""
    return Scenario.parse(
        {
            "robots": {"count": count, "accessible": [1]},
            "channel": channel,
            "sim": {"plant": "kinematic"},
        }
    )


@pytest.mark.parametrize(
    ("current", "previous"),
    [
        (small(2, delay=[0.3]), 0.3),  # one edge
        (small(3, delay=[0.2, 0.2, 0.2]), 0.2),
        (small(3, delay=[0.1, 0.2, 0.2]), [0.1, 0.2, 0.2]),
        (small(3, delay=0.4), 0.4),
    ],
    ids=["one-edge", "all-equal", "differing", "scalar"],
)
def test_the_previous_delay_is_one_number_when_every_edge_had_it(
    current: Scenario, previous: Any
) -> None:
    (change,) = plan(current, {"channel.delay": 0.5}).changes
    assert change.previous == previous


def test_a_live_delay_on_robots_without_edges_builds_no_lines() -> None:
    planned = plan(small(1), {"channel.delay": 0.4})
    assert planned.delays is not None and planned.delays.shape == (0,)
    assert planned.scenario.channel.delay == 0.4


# -- against a real server -------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Live, Process]]:
    with process_server(tmp_path_factory.mktemp("params")) as both:
        yield both


def running(live: Live, **tables: Any) -> dict[str, Any]:
    """A trial of FAST (tables merged over it) that runs for a while, started."""
    data = {**FAST, "name": "params", "sim": {**FAST["sim"], "duration": 30.0}}
    for k, v in tables.items():
        data[k] = {**data.get(k, {}), **v}
    trial = live.create(scenario=data, operator="proportional:gain=1.0")
    live.act(trial["id"], "start")
    return trial


def frames_flow(live: Live, trial: dict[str, Any], count: int = 5) -> float:
    """Receive ``count`` frames as an observer; return the trial time of the last."""
    with live.ws(trial, role="observer") as ws:
        recv(ws, "hello")
        t = [recv(ws, "frame")["t"] for _ in range(count)]
    assert t == sorted(t) and t[-1] > t[0], t
    return float(t[-1])


def still_running(live: Live, trial: dict[str, Any]) -> dict[str, Any]:
    before = live.trial(trial["id"])
    assert before["state"] == "running", before
    frames_flow(live, trial)
    after = live.trial(trial["id"])
    assert after["state"] == "running" and after["t"] > before["t"], (before, after)
    return after


def test_a_delay_of_1e9_s_is_422_naming_the_limit_and_the_trial_runs_on(
    served: tuple[Live, Process],
) -> None:
    live, proc = served
    trial = running(live)
    time.sleep(0.2)
    r = live.http.post(f"/api/trials/{trial['id']}/params", json={"channel.delay": 1e9})
    assert r.status_code == 422, r.text
    (p,) = r.json()["detail"]
    assert p["field"] == "channel.delay" and "MAX_" in p["message"], p
    view = still_running(live, trial)
    assert view["params"]["channel.delay"] == 0.1
    assert "Traceback" not in proc.output()
    live.act(trial["id"], "stop")


def test_a_delay_of_1000_s_does_not_freeze_ticking(served: tuple[Live, Process]) -> None:
    live, _ = served
    trial = running(live)
    time.sleep(0.3)
    r = live.http.post(f"/api/trials/{trial['id']}/params", json={"channel.delay": 1000})
    assert r.status_code == 422, r.text
    assert "MAX_LIVE_DELAY_SLOTS" in r.json()["detail"][0]["message"]
    # The largest delay a live change may build is applied between two ticks.
    edges = 6
    longest = (MAX_LIVE_DELAY_SLOTS // (2 * edges)) * FAST["sim"]["dt"]
    r = live.http.post(f"/api/trials/{trial['id']}/params", json={"channel.delay": longest})
    assert r.status_code == 200, r.text
    view = still_running(live, trial)
    assert view["params"]["channel.delay"] == pytest.approx(longest)
    timing = view["timing"]
    print(
        f"live delay {longest:g} s applied: lateness max {timing['lateness_max'] * 1e3:.2f} ms, "
        f"p99 {timing['lateness_p99'] * 1e3:.2f} ms, overruns {timing['overruns']}, "
        f"resyncs {timing['resyncs']}"
    )
    assert timing["resyncs"] == 0  # never a stall of RESYNC (0.25 s)
    live.act(trial["id"], "stop")


def test_a_vmax_of_1e308_is_refused_as_the_file_refuses_it(
    served: tuple[Live, Process],
) -> None:
    live, _ = served
    trial = running(live, sim={"plant": "pymunk"})
    time.sleep(0.2)
    r = live.http.post(f"/api/trials/{trial['id']}/params", json={"operator.vmax": 1e308})
    assert r.status_code == 422, r.text
    data = {**FAST, "sim": {**FAST["sim"], "plant": "pymunk", "duration": 30.0}}
    with pytest.raises(ScenarioError) as from_file:
        Scenario.parse({**data, "operator": {**data["operator"], "vmax": 1e308}})
    assert [(p["field"], p["message"]) for p in r.json()["detail"]] == problems(from_file.value)
    view = still_running(live, trial)
    assert view["params"]["operator.vmax"] == 1.0
    live.act(trial["id"], "stop")


def test_a_negative_live_delay_is_refused_and_nothing_changes(
    served: tuple[Live, Process],
) -> None:
    live, _ = served
    trial = running(live)
    r = live.http.post(
        f"/api/trials/{trial['id']}/params", json={"operator.gain": 2.0, "channel.delay": -0.5}
    )
    assert r.status_code == 422, r.text
    assert [p["field"] for p in r.json()["detail"]] == ["channel.delay"]
    view = still_running(live, trial)
    assert view["params"]["operator.gain"] == 1.0 and view["params"]["channel.delay"] == 0.1
    assert not [e for e in live.events(trial["id"]) if e["kind"] == "param"]
    live.act(trial["id"], "stop")


# -- every link key, live (issue 11) -----------------------------------------------------------


def links_frames(live: Live, trial: dict[str, Any], count: int) -> list[dict[str, Any]]:
    """``count`` experimenter frames that carry the links block (10 a second)."""
    out: list[dict[str, Any]] = []
    with live.ws(trial, role="experimenter") as ws:
        recv(ws, "hello")
        while len(out) < count:
            frame = recv(ws, "frame")
            if "links" in frame:
                out.append(frame)
    return out


def test_a_live_loss_and_policy_change_is_applied_and_evented(
    served: tuple[Live, Process],
) -> None:
    live, _ = served
    trial = running(live)
    tid = trial["id"]
    (before,) = links_frames(live, trial, 1)
    assert before["links"]["active"] is False and before["links"]["broken"] == [False] * 6
    change = {"channel.loss": 0.3, "channel.loss_burst": 2, "channel.policy": "passive-hold"}
    r = live.http.post(f"/api/trials/{tid}/params", json=change)
    assert r.status_code == 200, r.text
    applied = r.json()["applied"]
    assert [(a["field"], a["value"], a["previous"]) for a in applied] == [
        ("channel.loss", 0.3, 0.0),
        ("channel.loss_burst", 2, 1.0),
        ("channel.policy", "passive-hold", "zero"),
    ]
    assert len({a["t"] for a in applied}) == 1 and applied[0]["t"] > 0
    params = live.trial(tid)["params"]
    assert (params["channel.loss"], params["channel.loss_burst"]) == (0.3, 2.0)
    assert params["channel.policy"] == "passive-hold"
    events = [e for e in live.events(tid) if e["kind"] == "param"]
    assert [e["field"] for e in events] == list(change)
    assert all(e["t"] == applied[0]["t"] for e in events)
    # The channel runs the link layer now: messages are lost, counted per edge.
    frames = links_frames(live, trial, 8)
    last = frames[-1]["links"]
    assert last["active"] is True and sum(map(sum, last["lost"])) > 0, last
    assert len(last["observer"]) == 6 and all(len(p) == 2 for p in last["observer"])
    assert not any(last["broken"]), last  # passive-hold keeps every edge passive
    live.act(tid, "stop")


#: Link values a live change refuses, and the key each error names.
BAD_LINKS = [
    ({"channel.loss": 1.0}, "channel.loss"),
    ({"channel.policy": "magic"}, "channel.policy"),
    ({"channel.trace": "delays.csv"}, "channel.trace"),
    ({"channel.jitter": -0.1}, "channel.jitter"),
    ({"display.delay": -1.0}, "display.delay"),
    ({"channel.delay_model": "uniform"}, "channel.delay_min"),  # needs its bounds
]


def test_a_bad_link_value_is_422_naming_the_key_and_the_trial_runs_on(
    served: tuple[Live, Process],
) -> None:
    live, proc = served
    trial = running(live)
    tid = trial["id"]
    for change, key in BAD_LINKS:
        r = live.http.post(f"/api/trials/{tid}/params", json=change)
        assert r.status_code == 422, (change, r.text)
        fields = [p["field"] for p in r.json()["detail"]]
        assert key in fields, (change, r.json())
    assert not [e for e in live.events(tid) if e["kind"] == "param"]
    view = still_running(live, trial)
    assert view["params"]["channel.loss"] == 0.0 and view["params"]["channel.policy"] == "zero"
    assert "Traceback" not in proc.output()
    live.act(tid, "stop")


def test_a_lossy_link_under_hold_gives_a_passivity_event(served: tuple[Live, Process]) -> None:
    live, _ = served
    trial = running(live, channel={"loss": 0.2, "loss_burst": 3, "policy": "hold"})
    tid = trial["id"]
    end = time.monotonic() + 20
    while True:
        found = [e for e in live.events(tid) if e["kind"] == "passivity"]
        if found:
            break
        assert time.monotonic() < end, "no passivity event in 20 s of a lossy hold"
        time.sleep(0.1)
    event = found[0]  # {wall, kind, **data}: the data is {"edge", "observer", "t"}
    assert set(event) == {"wall", "kind", "edge", "observer", "t"}
    assert event["observer"] < -1e-9 and event["t"] > 0
    i, j = map(int, event["edge"].split("-"))
    assert (i, j) in [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (1, 6)]
    # Once per crossing: an edge's passivity and restored events alternate.
    events = live.events(tid)
    for edge in {e["edge"] for e in events if e["kind"].startswith("passivity")}:
        kinds = [
            e["kind"] for e in events if e["kind"].startswith("passivity") and e["edge"] == edge
        ]
        assert kinds[::2] == ["passivity"] * len(kinds[::2]), kinds
        assert kinds[1::2] == ["passivity-restored"] * len(kinds[1::2]), kinds
    # The console sees it: some edge flagged broken in the links block, its observer < 0.
    flagged = [f for f in links_frames(live, trial, 10) if any(f["links"]["broken"])]
    assert flagged, "no frame flagged a broken edge"
    links = flagged[-1]["links"]
    for h, bad in enumerate(links["broken"]):
        if bad:
            assert min(links["observer"][h]) < 0, links
    live.act(tid, "stop")


# -- the link keys (issue 11), without a server ------------------------------------------------

#: Link values a scenario file refuses: the planner gives the file's messages.
REFUSED_LINKS = [
    ("channel.loss", 1.0),
    ("channel.loss", -0.1),
    ("channel.loss_burst", 0.5),
    ("channel.jitter", -0.01),
    ("channel.policy", "magic"),
    ("channel.delay_model", "uniform"),  # without its bounds
    ("channel.send_every", 0),
    ("channel.scaling", "maybe"),
    ("display.delay", -1.0),
    ("display.command_loss", 1.5),
    ("display.jitter", math.nan),
]


@pytest.mark.parametrize(
    ("key", "value"), REFUSED_LINKS, ids=[f"{k}={v!r}" for k, v in REFUSED_LINKS]
)
def test_the_planner_refuses_a_link_value_as_a_file_does(key: str, value: Any) -> None:
    base = tomllib.loads(PAPER.read_text(encoding="utf-8"))
    with pytest.raises(ScenarioError) as from_file:
        scenario_mod.loads(file_with(key, value, base), source="file")
    with pytest.raises(ScenarioError) as from_plan:
        plan(scenario_mod.load(PAPER), {key: value})
    assert problems(from_plan.value) == problems(from_file.value)


ACCEPTED_LINKS = [
    ("channel.loss", 0.2),
    ("channel.loss_burst", 3),
    ("channel.policy", "passive-hold"),
    ("channel.policy", ["hold", "zero", "zero", "zero", "zero", "passive-hold"]),
    ("channel.jitter", 0.05),
    ("channel.tdpa", True),
    ("channel.scaling", True),
    ("channel.send_every", 3),
    ("channel.delay_steps", [[0.0, 0.1], [2.0, 1.5]]),
    ("display.delay", 0.3),
    ("display.command_delay", 0.2),
    ("display.loss", 0.1),
]


@pytest.mark.parametrize(
    ("key", "value"), ACCEPTED_LINKS, ids=[f"{k}={v!r}" for k, v in ACCEPTED_LINKS]
)
def test_a_link_change_plans_the_file_with_that_value(key: str, value: Any) -> None:
    base = tomllib.loads(PAPER.read_text(encoding="utf-8"))
    expected = scenario_mod.loads(file_with(key, value, base))
    current = scenario_mod.load(PAPER)
    planned = plan(current, {key: value})
    assert planned.scenario == expected and planned.links
    (change,) = planned.changes
    table, name = key.split(".")
    previous = getattr(getattr(current, table), name)
    assert change.previous == previous


def test_a_model_and_its_bounds_change_together() -> None:
    current = scenario_mod.load(PAPER)
    change = {"channel.delay_model": "uniform", "channel.delay_min": 0.1, "channel.delay_max": 0.9}
    planned = plan(current, change)
    assert planned.scenario.channel.delay_model == "uniform"
    assert [c.previous for c in planned.changes] == ["constant", None, None]
    assert planned.links


def test_only_link_keys_make_a_plan_touch_the_links() -> None:
    current = scenario_mod.load(PAPER)
    assert not plan(current, {"operator.gain": 2.0}).links
    assert plan(current, {"operator.gain": 2.0, "channel.delay": 0.4}).links
    assert {k for k in PARAMS if k.split(".")[0] in ("channel", "display")} == LINKS


def test_a_trace_file_name_over_the_api_says_to_give_the_rows_inline() -> None:
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"channel.delay_model": "trace", "channel.trace": "delays.csv"})
    fields = [p.field for p in exc.value.problems]
    assert "channel.trace" in fields
    trace = next(p for p in exc.value.problems if p.field == "channel.trace")
    assert "inline" in trace.message, trace.message
    # Not also "delay_model 'trace' needs channel.trace": the trace came with the model.
    assert [p.field for p in exc.value.problems] == ["channel.trace"], problems(exc.value)
    rows = [[0.0, 0.2], [1.0, 0.6]]
    planned = plan(current, {"channel.delay_model": "trace", "channel.trace": rows})
    assert planned.scenario.channel.delay_model == "trace"


def test_a_link_whose_longest_delay_is_over_the_live_budget_names_the_key() -> None:
    """Under the link layer the budget is the longest delay any message can get: a jitter
    alone can break it (delay + 4 std), and it names the jitter."""
    current = scenario_mod.load(PAPER)  # dt = 0.01 s, 12 half-edges: 1,000 ticks at most
    ok = plan(current, {"channel.jitter": 0.1})  # 0.5 + 0.4 s: 90 ticks
    assert ok.scenario.channel.jitter == 0.1
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"channel.jitter": 3.0})  # 0.5 + 12 s: 1,250 ticks
    (p,) = exc.value.problems
    assert p.field == "channel.jitter" and p.value == 3.0
    assert "a live link whose longest delay is 1,250 ticks" in p.message
    assert "15,000 delay-line slots (1,250 ticks x 12 half-edges)" in p.message
    assert "MAX_LIVE_DELAY_SLOTS = 12,000" in p.message


def test_keys_that_fit_alone_may_not_together() -> None:
    current = scenario_mod.load(PAPER)
    alone = {"channel.delay": 5.0}  # 500 ticks, constant: 6,000 slots
    assert plan(current, alone).scenario.channel.delay == 5.0
    assert plan(current, {"channel.jitter": 1.0}).scenario.channel.jitter == 1.0  # 450 ticks
    with pytest.raises(ScenarioError) as exc:
        plan(current, {**alone, "channel.jitter": 1.5})  # 5 + 6 s: 1,100 ticks
    assert exc.value.source == "params"
    (p,) = exc.value.problems
    assert (p.field, p.value) == ("channel.delay", 5.0)
    assert "1,100 ticks" in p.message, p.message


def test_link_values_show_every_link_key() -> None:
    s = plan(scenario_mod.load(PAPER), {"channel.loss": 0.2, "display.delay": 0.3}).scenario
    values = link_values(s)
    assert list(values) == sorted(LINKS, key=list(PARAMS).index)
    assert values["channel.loss"] == 0.2 and values["display.delay"] == 0.3
    assert values["channel.policy"] == "zero" and values["channel.delay_min"] is None
    assert values["channel.delay"] == 0.5  # one number for equal per-edge values


def test_problems_come_in_the_order_of_the_keys_sent() -> None:
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(
            current,
            {
                "channel.delay": [0.1, -0.2, 0.3, 0.1, 0.1, 0.1],
                "operator.gain": 0,
                "channel.loss": 2,
            },
        )
    fields = [p.field for p in exc.value.problems]
    assert fields == ["channel.delay", "channel.delay[1]", "operator.gain", "channel.loss"]


def test_an_unknown_key_beside_good_ones_refuses_the_whole_change() -> None:
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"graph.a": 3, "operator.gain": 2.0})
    assert [p.field for p in exc.value.problems] == ["graph.a"]
    # ... and the keys after it are still checked on their own.
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"graph.a": 3, "channel.delay": 1000.0})
    assert [p.field for p in exc.value.problems] == ["graph.a", "channel.delay"]


def test_the_budget_names_the_key_over_it_alone() -> None:
    """Of two channel keys, the one that breaks the budget alone is named (not the first)."""
    current = scenario_mod.load(PAPER)
    with pytest.raises(ScenarioError) as exc:
        plan(current, {"channel.jitter": 0.1, "channel.delay": 1000.0})
    (p,) = exc.value.problems
    assert (p.field, p.value) == ("channel.delay", 1000.0)
    # Named by its own check (a constant delay alone), not the whole's (a link, with jitter).
    assert p.message.startswith("a live delay of 1000 s at sim.dt = 0.01 s"), p.message
