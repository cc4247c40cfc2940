"""Trials on real robots through real servers: each driver's protocol peer (tests/peers) on
127.0.0.1 simulates the robots; the server builds the driver from the trial's ``[driver]``
table, as it would for a lab's robots.

- a ``closed`` trial driven by a scripted operator reaches q_r with the peer's robots, through
  a ``hrn serve`` subprocess, for each driver;
- a peer that drops mid-trial: nothing but zero reaches the robots, the trial is paused with
  the reason on the console (status, log, events) and resumes once the driver is healthy;
  an experimenter's pause stays the experimenter's;
- a start on unreachable robots is a 503 naming the driver and the address; two trials on
  the same robots are refused; an error in the tick, a SIGTERM: the robots get zero;
- ``hrn run`` on a ``[driver]`` scenario paces in real time on the robots.
"""

from __future__ import annotations

import asyncio
import io
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.sync.client import ClientConnection

from server import headless
from server.client import Report, operate
from server.drivers import session
from server.operator import Proportional
from server.recorder import Recorder
from server.registry import Trials
from server.scenario import Scenario
from tests.peers.plants import KINDS, Lab, lab
from tests.servers import Live, free_port, process_server, recv, thread_server

OFFSETS = np.array([[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]])
Q0 = np.array([1.0, 1.0])
ETA0 = Q0 + OFFSETS
Q_R = (0.75, 0.8)
TOLERANCE = 0.05
#: The peers' robots get a 0.3 m/s speed limit and 1 m/s^2 (the [driver] defaults).


def scenario(table: dict[str, Any], duration: float = 30.0) -> dict[str, Any]:
    """Three robots 0.32 m from q_r, strongly coupled: q_r in about 5 s on the robots."""
    return {
        "name": "robots",
        "robots": {
            "count": 3,
            "initial": list(Q0),
            "accessible": [2],
            "offsets": OFFSETS.tolist(),
        },
        "graph": {"a": 3.0, "b": 1.0},
        "channel": {"kind": "scattering", "delay": 0.1},
        "reference": {"position": list(Q_R), "tolerance": TOLERANCE},
        "sim": {"dt": 0.02, "duration": duration, "plant": "kinematic"},
        "operator": {"gain": 1.5, "vmax": 0.3},
        "driver": table,
    }


def wait_for(condition: Callable[[], bool], timeout: float = 5.0, every: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(every)
    return condition()


def moving(lb: Lab) -> bool:
    return bool(np.abs(lb.robots.state()[2]).max() > 1e-3)


def status_until(ws: ClientConnection, state: str, timeout: float = 10.0) -> dict[str, Any]:
    """The next ``status`` message whose state is ``state`` (others skipped)."""
    end = time.monotonic() + timeout
    while True:
        msg = recv(ws, "status", timeout=max(0.05, end - time.monotonic()))
        if msg["state"] == state:
            return msg


def running_and_moving(live: Live, tid: str, lb: Lab) -> None:
    assert wait_for(lambda: live.trial(tid)["t"] > 0.4 and moving(lb), 10.0), live.trial(tid)


def started_on(live: Live, lb: Lab) -> str:
    """A trial on the lab's robots, driven by a proportional operator, started and moving."""
    tid: str = live.create(scenario(lb.table), operator="proportional")["id"]
    live.act(tid, "start")
    running_and_moving(live, tid, lb)
    return tid


def zero_after(lb: Lab, since: float) -> bool:
    """Whether every robot got a zero command after ``since`` (time.monotonic) and moves
    no more."""
    log = lb.robots.received(since)
    last: dict[int, tuple[float, float]] = {}
    for _, i, vx, vy in log:
        last[i] = (vx, vy)
    return len(last) == lb.robots.count and all(v == (0.0, 0.0) for v in last.values())


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    with thread_server(tmp_path) as server:
        yield server


# -- a closed trial reaches q_r, through hrn serve, with a scripted operator -----------------


@pytest.mark.parametrize("kind", KINDS)
def test_closed_trial_through_hrn_serve_reaches_q_r(kind: str, tmp_path: Path) -> None:
    with lab(kind, ETA0) as lb, process_server(tmp_path) as (live, proc):
        trial = live.create(scenario(lb.table, duration=8.0), participant="bot")
        tid = trial["id"]
        assert trial["driver"] == {
            "kind": kind,
            "mode": "closed",
            "address": session.describe(Scenario.parse(scenario(lb.table)).driver),  # type: ignore[arg-type]
            "health": None,
        }
        out: dict[str, Report | BaseException] = {}

        def drive() -> None:
            try:
                out["report"] = asyncio.run(
                    operate(trial["participant_url"], "proportional:gain=1.5", duration=30)
                )
            except BaseException as exc:  # shown by the assertion below
                out["report"] = exc

        operator = threading.Thread(target=drive, daemon=True)
        operator.start()
        assert wait_for(lambda: live.trial(tid)["participant_connected"], 10.0)
        view = live.act(tid, "start")  # connects to the peer, then starts
        assert view["state"] == "running" and view["driver"]["health"]["ok"], view
        operator.join(30)
        report = out.get("report")
        assert isinstance(report, Report), report
        assert report.state == "finished" and report.commands > 100
        summary = live.http.get(f"/api/trials/{tid}/summary.json").json()
        metrics = summary["metrics"]
        assert metrics["arrival_time"] is not None, metrics  # every q_i within tolerance
        # The trial's record holds the initial positions measured on the robots.
        initial = np.array(summary["scenario"]["robots"]["initial"])
        np.testing.assert_allclose(initial, np.tile(Q0, (3, 1)), atol=1e-5)
        stored = live.trial(tid)
        assert stored["state"] == "finished"
        # The peer's robots really are at q_r, and were zeroed at the end.
        true_q = lb.robots.state()[0] - OFFSETS
        assert np.linalg.norm(true_q - np.array(Q_R), axis=1).max() < 2 * TOLERANCE
        assert not lb.robots.state()[2].any()
        # The participant's superseded commands are counted at most once a second and at
        # its disconnect, which comes after the finish: the trial's own last event is it.
        kinds = [(e["kind"], e.get("event")) for e in live.events(tid) if e["kind"] != "superseded"]
        assert ("driver", "ready") in kinds and kinds[-1] == ("finish", None)
        print(f"{kind}: closed trial via hrn serve: arrival at {metrics['arrival_time']:.2f} s")
        assert "Traceback" not in proc.output()


# -- a peer that drops mid-trial ---------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_peer_drop_zeroes_pauses_with_the_reason_and_reconnection_resumes(
    kind: str,
    live: Live,
    caplog: pytest.LogCaptureFixture,
    record_property: Callable[[str, object], None],
) -> None:
    with lab(kind, ETA0) as lb:
        trial = live.create(scenario(lb.table), operator="proportional")
        tid = trial["id"]
        with live.ws(trial, "experimenter") as ws:
            recv(ws, "hello")
            live.act(tid, "start")
            running_and_moving(live, tid, lb)
            # The driver may notice the drop before drop() returns: time it from before.
            wall_drop = time.time()
            lb.peer.drop(0.6)  # returns once the link is down
            # From here on: a command sent just before the drop may still land before it.
            wall0, mono0 = time.time(), time.monotonic()
            paused = status_until(ws, "paused")
            reason = paused["reason"]
            assert reason.startswith("driver: "), reason
            assert "link lost: " in reason or "s old (limit 0.2 s)" in reason, reason
            resumed = status_until(ws, "running")
            assert resumed["reason"] == "driver: healthy again"
        # The driver's own events are drained and stored on their own schedule: a loaded
        # machine may record the link's return after the resume was announced.
        wanted = {"ready", "unhealthy", "healthy"}
        if kind != "udp":
            wanted |= {"link-lost", "link-restored"}

        def driver_events() -> set[str]:
            return {e["event"] for e in live.events(tid) if e["kind"] == "driver"}

        wait_for(lambda: wanted <= driver_events(), 10.0)
        events = live.events(tid)
        pause = next(e for e in events if e["kind"] == "pause")
        assert pause["by"] == "driver" and pause["reason"] == reason
        resume = next(e for e in events if e["kind"] == "resume")
        driver = [e for e in events if e["kind"] == "driver"]
        seen = {e["event"] for e in driver}
        assert {"ready", "unhealthy", "healthy"} <= seen, seen
        if kind != "udp":  # a silent UDP bridge is noticed by its stale poses
            assert {"link-lost", "link-restored"} <= seen, seen
        # From the drop to the resume, nothing but zero reached the robots.
        resumed_mono = mono0 + (resume["wall"] - wall0)
        between = [e for e in lb.robots.received(mono0) if e[0] < resumed_mono - 0.005]
        assert between, "the reconnected driver sent nothing before the resume"
        assert all(vx == 0.0 and vy == 0.0 for _, _, vx, vy in between), between[:5]
        assert wait_for(lambda: moving(lb), 5.0)  # and they move again after it
        # The console (status above), the log and the trial's events said why.
        logged = [r.getMessage() for r in caplog.records if r.name == "server.drivers.watch"]
        assert any(f"trial {tid} paused at t = " in m for m in logged), logged
        bad = next(
            e for e in driver if e["event"] in ("link-lost", "unhealthy") and e["at"] >= wall_drop
        )
        zeroed = bad["at"] - wall_drop
        paused_after = pause["wall"] - wall_drop
        record_property("link_loss_to_zeroed_ms", round(zeroed * 1e3, 1))
        record_property("link_loss_to_paused_ms", round(paused_after * 1e3, 1))
        print(
            f"{kind}: drop -> driver zeroed the commands {zeroed * 1e3:.1f} ms, "
            f"-> trial paused {paused_after * 1e3:.1f} ms, "
            f"resumed {(resume['wall'] - wall0) * 1e3:.0f} ms after the drop"
        )
        assert paused_after < 1.0
        view = live.act(tid, "stop")
        assert view["state"] == "finished"
        assert zero_after(lb, time.monotonic() - 0.5)


def test_an_experimenters_pause_stays_through_a_driver_drop(live: Live) -> None:
    with lab("rosbridge", ETA0) as lb:
        tid = started_on(live, lb)
        since, wall = time.monotonic(), time.time()
        view = live.act(tid, "pause")
        assert view["state"] == "paused" and view["pause_reason"] == "pause"
        assert wait_for(lambda: zero_after(lb, since), 2.0)  # a pause zeroes the robots
        lb.peer.drop(0.4)

        def seen(event: str) -> bool:
            return any(e.get("event") == event and e["at"] >= wall for e in live.events(tid))

        assert wait_for(lambda: seen("link-lost"), 3.0)
        assert wait_for(lambda: seen("healthy"), 5.0)
        time.sleep(0.5)  # longer than the settle time: the driver must not resume it
        view = live.trial(tid)
        assert view["state"] == "paused" and view["pause_reason"] == "pause"
        assert view["driver"]["health"]["ok"]
        assert not moving(lb)
        live.act(tid, "resume")
        assert wait_for(lambda: moving(lb), 5.0)
        kinds = [
            (e["kind"], e.get("by") or e.get("event") or e.get("reason")) for e in live.events(tid)
        ]
        pauses = [k for k in kinds if k[0] == "pause"]
        assert pauses == [("pause", "experimenter")], kinds
        assert ("driver", "link-lost") in kinds and ("resume", "resume") in kinds
        assert kinds.index(("driver", "link-lost")) < kinds.index(("resume", "resume"))
        live.act(tid, "stop")


def test_an_estop_zeroes_the_robots_and_the_driver_does_not_resume_it(live: Live) -> None:
    with lab("udp", ETA0) as lb:
        tid = started_on(live, lb)
        since = time.monotonic()
        assert live.act(tid, "estop")["pause_reason"] == "estop"
        assert wait_for(lambda: zero_after(lb, since), 1.0)
        time.sleep(0.3)
        assert live.trial(tid)["state"] == "paused" and not moving(lb)
        live.act(tid, "stop")


# -- starting: clear refusals ----------------------------------------------------------------


def test_a_start_on_unreachable_robots_is_503_naming_the_driver_and_the_address(
    live: Live, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(session, "READY_TIMEOUT", 1.0)
    port = free_port()
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    busy = taken.getsockname()[1]
    try:
        cases = [
            (
                {"kind": "rosbridge", "mode": "closed", "url": f"ws://127.0.0.1:{port}"},
                [f"rosbridge driver at ws://127.0.0.1:{port}", "connection refused"],
            ),
            (
                {"kind": "udp", "mode": "closed", "send_port": port, "listen_port": busy},
                [f"udp driver (commands to 127.0.0.1:{port}", f"127.0.0.1:{busy}"],
            ),
            (
                {"kind": "udp", "mode": "closed", "send_port": port, "listen_port": 0},
                ["not ready after 1 s", "no pose yet from robot 1"],
            ),
            (
                {"kind": "omni-serial", "mode": "closed", "port": "/nonexistent/rfcomm7"},
                ["omni-serial driver on /nonexistent/rfcomm7", "link lost: "],
            ),
        ]
        for table, words in cases:
            trial = live.create(scenario(table))
            t0 = time.monotonic()
            r = live.http.post(f"/api/trials/{trial['id']}/start")
            elapsed = time.monotonic() - t0
            assert r.status_code == 503, r.text
            detail = r.json()["detail"]
            for w in words:
                assert w in detail, detail
            assert elapsed < 3.0, elapsed  # bounded by READY_TIMEOUT, never a hang
            assert live.trial(trial["id"])["state"] == "created"
            unavailable = [e for e in live.events(trial["id"]) if e.get("event") == "unavailable"]
            assert unavailable and words[0] in unavailable[0]["message"]
    finally:
        taken.close()


def test_autostart_connects_when_the_participant_arrives(live: Live) -> None:
    with lab("omni-serial", ETA0) as lb:
        trial = live.create(scenario(lb.table), autostart=True)
        assert live.trial(trial["id"])["state"] == "created"
        with live.ws(trial) as p:
            assert recv(p, "hello")["state"] == "created"
            assert status_until(p, "running")["reason"] == "start"
            view = live.trial(trial["id"])
            assert view["driver"]["health"]["ok"] and view["driver"]["mode"] == "closed"
        live.act(trial["id"], "stop")


def test_a_cancelled_start_closes_what_it_opened(tmp_path: Path) -> None:
    with lab("rosbridge", ETA0) as lb:

        async def main() -> None:
            recorder = Recorder(tmp_path / "hrn.db")
            trials = Trials(recorder)
            try:
                s = Scenario.parse(scenario(lb.table))
                trial = await trials.create(s, "robots", {}, None, None, "proportional", False)
                start = asyncio.create_task(trial.begin())
                await asyncio.sleep(0.001)  # connecting in its worker thread
                start.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await start
                assert trial.state == "created" and trial.robots is None
                for _ in range(500):  # the attempt ends, and what it opened is closed
                    if len(lb.peer.received("unadvertise")) == 3:
                        break
                    await asyncio.sleep(0.01)
                assert len(lb.peer.received("unadvertise")) == 3
            finally:
                await trials.shutdown()
                recorder.close()

        asyncio.run(main())
        assert not lb.robots.state()[2].any()


def test_measured_poses_outside_the_field_are_refused_naming_the_field(live: Live) -> None:
    shifted = ETA0 + np.array([5.0, 0.0])  # a motion-capture frame that is not the field's
    with lab("udp", shifted) as lb:
        trial = live.create(scenario(lb.table))
        r = live.http.post(f"/api/trials/{trial['id']}/start")
        assert r.status_code == 422, r.text
        problems = r.json()["detail"]
        assert len(problems) == 3  # one per robot, each with the measured position
        assert all(p["field"] == f"robots.initial (robot {i})" for i, p in enumerate(problems, 1))
        assert "must start inside the field" in problems[0]["message"]
        np.testing.assert_allclose(problems[0]["value"], [6.2, 1.0], atol=1e-3)
        assert live.trial(trial["id"])["state"] == "created"
        assert not lb.robots.state()[2].any()


def test_two_trials_on_the_same_robots_cannot_run_at_once(live: Live) -> None:
    with lab("rosbridge", ETA0) as lb:
        first = live.create(scenario(lb.table), operator="proportional")
        second = live.create(scenario(lb.table), operator="proportional")
        live.act(first["id"], "start")
        r = live.http.post(f"/api/trials/{second['id']}/start")
        assert r.status_code == 409, r.text
        assert f"trial {first['id']} (running) drives the same robots" in r.json()["detail"]
        assert "/robot1/cmd_vel" in r.json()["detail"]
        live.act(first["id"], "stop")
        assert live.act(second["id"], "start")["state"] == "running"
        live.act(second["id"], "stop")


def test_mirror_mode_sends_the_simulated_trials_velocities(live: Live) -> None:
    with lab("udp", ETA0, mode="mirror") as lb:
        trial = live.create(scenario(lb.table, duration=1.0), operator="proportional")
        tid = trial["id"]
        live.act(tid, "start")
        assert live.trial(tid)["driver"]["mode"] == "mirror"
        live.wait_state(tid, "finished")
        summary = live.http.get(f"/api/trials/{tid}/summary.json").json()
        assert summary["scenario"]["robots"]["initial"] == list(Q0)  # mirror: as given
        moved = [e for e in lb.robots.received() if e[2] or e[3]]
        assert moved, "no velocity reached the robots"
        assert not lb.robots.state()[2].any()  # zero at the end


# -- errors and shutdown zero the robots -------------------------------------------------------


def test_an_error_in_the_tick_zeroes_the_robots_and_interrupts_the_trial(
    live: Live, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"n": 0}
    command = Proportional.command

    def broken(self: Proportional, t: float, z: Any, q_r: Any) -> tuple[float, float]:
        calls["n"] += 1
        if calls["n"] > 40:
            raise RuntimeError("operator model broke")
        return command(self, t, z, q_r)

    monkeypatch.setattr(Proportional, "command", broken)
    with lab("udp", ETA0) as lb:
        trial = live.create(scenario(lb.table), operator="proportional")
        tid = trial["id"]
        live.act(tid, "start")
        assert wait_for(lambda: calls["n"] > 40, 5.0)
        view = live.wait_state(tid, "interrupted", timeout=5.0)
        assert view["ticks"] == 40
        assert not lb.robots.state()[2].any()
        assert zero_after(lb, 0.0)
        last = live.events(tid)[-1]
        assert last["kind"] == "interrupted" and "operator model broke" in last["reason"]


def test_sigterm_zeroes_the_robots(
    tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    with lab("rosbridge", ETA0) as lb:
        with process_server(tmp_path) as (live, proc):
            tid = started_on(live, lb)
            sent = time.monotonic()
            proc.proc.terminate()
            proc.proc.wait(15)
            output = proc.output()
        assert zero_after(lb, sent), lb.robots.received(sent)[-6:]
        assert not moving(lb)
        first_zero = min(e[0] for e in lb.robots.received(sent) if e[2] == 0.0 and e[3] == 0.0)
        record_property("sigterm_to_zero_ms", round((first_zero - sent) * 1e3, 1))
        print(f"SIGTERM -> first zero at the peer {(first_zero - sent) * 1e3:.1f} ms")
        assert first_zero - sent < 1.0
        recorder = Recorder(tmp_path / "hrn.db")
        try:
            events = recorder.events(tid)
        finally:
            recorder.close()
        pause = next(e for e in events if e["kind"] == "pause")
        assert pause["by"] == "server" and "shutting down" in pause["reason"]
        assert events[-1]["kind"] == "interrupted"
        assert f"server.registry: trial {tid}: robots zeroed, trial paused" in output, output
        assert "Traceback" not in output, output


# -- hrn run on robots ------------------------------------------------------------------------


def test_hrn_run_paces_a_driver_scenario_in_real_time_on_the_robots(tmp_path: Path) -> None:
    with lab("udp", ETA0) as lb:
        path = tmp_path / "robots.toml"
        path.write_text(Scenario.parse(scenario(lb.table, duration=7.0)).to_toml())
        t0 = time.monotonic()
        res = subprocess.run(
            [sys.executable, "-m", "server", "run", str(path), "--out", str(tmp_path / "out")],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        elapsed = time.monotonic() - t0
        assert res.returncode == 0, res.stderr
        assert elapsed >= 7.0  # real time: 350 ticks of 20 ms
        assert "ready; running 350 ticks in real time" in res.stderr
        assert "robots zeroed, link closed" in res.stderr
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["metrics"]["arrival_time"] is not None
        np.testing.assert_allclose(
            summary["scenario"]["robots"]["initial"], np.tile(Q0, (3, 1)), atol=1e-5
        )
        rows = (tmp_path / "out" / "samples.csv").read_text().splitlines()
        assert len(rows) == 351
        assert not lb.robots.state()[2].any()
        true_q = lb.robots.state()[0] - OFFSETS
        assert np.linalg.norm(true_q - np.array(Q_R), axis=1).max() < 2 * TOLERANCE
        # --no-driver: the simulation alone, as fast as the machine allows.
        out = tmp_path / "sim"
        sim = subprocess.run(
            [sys.executable, "-m", "server", "run", str(path), "--no-driver", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=30,
            check=False,
        )
        assert sim.returncode == 0 and "real time" not in sim.stderr, sim.stderr


def test_a_headless_run_holds_its_time_while_the_robots_are_stopped() -> None:
    with lab("rosbridge", ETA0) as lb:
        s = Scenario.parse(scenario(lb.table, duration=2.0))
        log = io.StringIO()
        out: dict[str, Any] = {}

        def go() -> None:
            out["result"] = headless.run_on_robots(s, log=log)

        t0 = time.monotonic()
        thread = threading.Thread(target=go, daemon=True)
        thread.start()
        assert wait_for(lambda: moving(lb), 10.0)
        lb.peer.drop(0.5)
        thread.join(20)
        elapsed = time.monotonic() - t0
        result = out["result"]
        assert len(result.rows) == 100  # every tick, none skipped while stopped
        np.testing.assert_allclose(np.diff(result.rows[:, 0]), 0.02)
        text = log.getvalue()
        assert "robots stopped: link lost: " in text and "driver healthy again: going on" in text
        assert elapsed > 2.0 + 0.5  # the trial time stood still while the link was down
        assert not lb.robots.state()[2].any()


def test_hrn_run_on_unreachable_robots_says_which(tmp_path: Path) -> None:
    port = free_port()
    table = {"kind": "rosbridge", "mode": "closed", "url": f"ws://127.0.0.1:{port}"}
    path = tmp_path / "robots.toml"
    path.write_text(Scenario.parse(scenario(table)).to_toml())
    res = subprocess.run(
        [sys.executable, "-m", "server", "run", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert res.returncode == 1
    assert f"error: rosbridge driver at ws://127.0.0.1:{port}: not ready after 5 s" in res.stderr
    assert "connection refused" in res.stderr
