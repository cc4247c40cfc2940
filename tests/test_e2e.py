"""End to end against ``python -m server serve`` subprocesses: ``hrn operate`` drives a trial
to q_r; SIGKILL mid-trial leaves it ``interrupted`` with its samples; the exports equal what
``hrn run`` writes for the same scenario and the same recorded u_h."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from server import export, headless
from server.operator import Replay
from server.rows import RowLayout
from server.scenario import Scenario
from tests.servers import FAST, Process, process_server, recv, send


def test_operate_drives_a_trial_to_q_r(tmp_path: Path) -> None:
    with process_server(tmp_path) as (live, _):
        trial = live.create(participant="bot", condition="scripted")
        op = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server",
                "operate",
                trial["participant_url"],
                "--operator",
                "proportional:gain=3",
                "--json",
                "--duration",
                "60",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # Wait for the participant to join, then start as the experimenter would.
        end = time.monotonic() + 20
        while not live.trial(trial["id"])["participant_connected"]:
            assert time.monotonic() < end and op.poll() is None, (
                op.stderr.read() if op.stderr else ""
            )
            time.sleep(0.05)
        live.act(trial["id"], "start")
        out, err = op.communicate(timeout=60)
        assert op.returncode == 0, err
        report = json.loads(out)
        assert report["state"] == "finished" and report["trial"] == trial["id"]
        assert report["distance"] < 0.05  # z reached q_r within the tolerance
        assert report["commands"] > 100 and report["round_trip_p50"] is not None
        assert report["ping_p99"] is not None and not report["errors"]
        view = live.wait_state(trial["id"], "finished")
        assert view["metrics"]["z_arrival_time"] is not None
        cmds = live.http.get(f"/api/trials/{trial['id']}/commands").json()
        assert len(cmds) == report["commands"]


def test_sigkill_leaves_the_trial_interrupted_with_its_samples(tmp_path: Path) -> None:
    proc = Process(tmp_path)
    base = {"Authorization": "Bearer test-experimenter-token"}
    import httpx

    try:
        with httpx.Client(base_url=proc.base, headers=base, timeout=30) as http:
            done = http.post(
                "/api/trials", json={"scenario": "fast", "overrides": {"sim.duration": 0.3}}
            ).json()
            http.post(f"/api/trials/{done['id']}/start")
            running = http.post(
                "/api/trials",
                json={
                    "scenario": "fast",
                    "operator": "proportional",
                    "overrides": {"sim.duration": 60.0},
                },
            ).json()
            http.post(f"/api/trials/{running['id']}/start")
            time.sleep(2.0)
            seen = http.get(f"/api/trials/{running['id']}").json()
            assert seen["state"] == "running" and seen["t"] > 1.0
            assert http.get(f"/api/trials/{done['id']}").json()["state"] == "finished"
        proc.kill()
    finally:
        proc.stop()
    again = Process(tmp_path)
    try:
        with httpx.Client(base_url=again.base, headers=base, timeout=30) as http:
            view = http.get(f"/api/trials/{running['id']}").json()
            assert view["state"] == "interrupted"
            csv = http.get(f"/api/trials/{running['id']}/samples.csv").text.splitlines()
            rows = np.array([[float(v) for v in line.split(",")] for line in csv[1:]])
            # Every sample up to the last batch: at most 1 s lost before the kill, which
            # came after the GET above saw t.
            assert len(rows) >= round((seen["t"] - 1.0) / 0.01)
            assert np.allclose(rows[:, 0], np.arange(len(rows)) * 0.01)  # no hole
            assert view["ticks"] == len(rows)
            events = http.get(f"/api/trials/{running['id']}/events").json()
            assert events[-1]["kind"] == "interrupted"
            summary = http.get(f"/api/trials/{running['id']}/summary.json").json()
            assert summary["ticks"] == len(rows) and summary["metrics"]["contacts"] is None
            finished = http.get(f"/api/trials/{done['id']}").json()
            assert finished["state"] == "finished" and finished["ticks"] == 30
            assert http.get(f"/api/trials/{done['id']}/summary.json").json()["ticks"] == 30
    finally:
        again.stop()


def test_exports_equal_hrn_run_for_the_same_u_h(tmp_path: Path) -> None:
    overrides = {"channel.delay": 0.2, "sim.duration": 1.5}
    with process_server(tmp_path) as (live, _):
        trial = live.create(overrides=overrides)
        tid = trial["id"]
        with live.ws(trial) as p:
            recv(p, "hello")
            live.act(tid, "start")
            # Commands with short decimals: the CSV's 12 digits give them back exactly, so a
            # replay applies the very same u_h. Gaps longer than the dead-man give zeros.
            plan = [(0.1, -0.05)] * 10 + [(-0.2, 0.1)] * 10 + [(0.0, 0.3)] * 5
            for seq, (vx, vy) in enumerate(plan):
                send(p, type="command", seq=seq, vx=vx, vy=vy)
                time.sleep(0.03)
        view = live.wait_state(tid, "paused")
        assert view["pause_reason"] == "disconnect"
        live.act(tid, "stop")
        csv = live.http.get(f"/api/trials/{tid}/samples.csv").content
        summary = live.http.get(f"/api/trials/{tid}/summary.json").content
    (tmp_path / "live").mkdir()
    (tmp_path / "live" / "samples.csv").write_bytes(csv)
    ticks = json.loads(summary)["ticks"]
    assert ticks > 50
    scenario = Scenario.parse(
        {
            **FAST,
            "channel": {**FAST["channel"], "delay": 0.2},
            "sim": {**FAST["sim"], "duration": 1.5},
        }
    )
    result = headless.run(
        scenario,
        operator=Replay(tmp_path / "live" / "samples.csv"),
        duration=ticks * scenario.sim.dt,
    )
    headless.write(result, tmp_path / "run")
    # A live trial's rows also carry D, zshown and uhsent (any link could have been switched
    # on): without links, D is 0, the participant was shown z and the robots got the
    # command as sent; every other column is hrn run's, to the digit.
    header, rows = export.read_samples(tmp_path / "live" / "samples.csv")
    assert header == RowLayout(6, ("D", "zshown", "uhsent")).columns()
    rl = RowLayout.of_columns(header)
    assert rl.D is not None and rl.zshown is not None and rl.uhsent is not None
    assert (rows[:, rl.D] == 0).all() and (rows[:, rl.zshown] == rows[:, rl.z]).all()
    assert (rows[:, rl.uhsent] == rows[:, rl.u_h]).all()
    extra = ("D", "zshown_x", "zshown_y", "uhsent_x", "uhsent_y")
    plain = [c for c in header if c not in extra]
    lines = [line.split(",") for line in csv.decode().splitlines()]
    keep = [header.index(c) for c in plain]
    trimmed = "".join(",".join(cells[i] for i in keep) + "\n" for cells in lines)
    assert (tmp_path / "run" / "samples.csv").read_text() == trimmed
    # The server's summary is hrn run's plus how its real-time loop kept time (last).
    served = json.loads(summary)
    timing = served.pop("timing")
    assert timing["ticks"] == ticks and timing["resyncs"] >= 0, timing
    assert (tmp_path / "run" / "summary.json").read_bytes() == export.summary_json(served).encode(
        "utf-8"
    )
    assert export.summary_json({**served, "timing": timing}).encode("utf-8") == summary
    u = result.rows[:, 3:5]
    assert (np.abs(u).sum(axis=1) > 0).sum() > 20  # the commands did drive the trial


def test_a_graceful_shutdown_leaves_a_running_trial_interrupted(tmp_path: Path) -> None:
    import httpx

    headers = {"Authorization": "Bearer test-experimenter-token"}
    proc = Process(tmp_path)
    try:
        with httpx.Client(base_url=proc.base, headers=headers, timeout=30) as http:
            trial = http.post("/api/trials", json={"scenario": "fast"}).json()
            http.post(f"/api/trials/{trial['id']}/start")
            time.sleep(0.6)
    finally:
        proc.stop()  # SIGTERM: uvicorn's shutdown runs the lifespan's end
    again = Process(tmp_path)
    try:
        with httpx.Client(base_url=again.base, headers=headers, timeout=30) as http:
            view = http.get(f"/api/trials/{trial['id']}").json()
            assert view["state"] == "interrupted" and view["ticks"] > 30
            csv = http.get(f"/api/trials/{trial['id']}/samples.csv").text.splitlines()
            assert len(csv) - 1 == view["ticks"]  # nothing lost on a graceful stop
            events = http.get(f"/api/trials/{trial['id']}/events").json()
            assert events[-1]["kind"] == "interrupted"
            assert "shut down" in events[-1]["reason"]
    finally:
        again.stop()


def test_serve_refuses_per_message_deflate(tmp_path: Path) -> None:
    from websockets.sync.client import connect

    with process_server(tmp_path) as (live, _):
        trial = live.create()
        url = f"{live.ws_base}/ws/trials/{trial['id']}?role=observer&token=test-experimenter-token"
        with connect(url, compression="deflate") as ws:  # the client offers deflate
            assert recv(ws, "hello")["role"] == "observer"
            assert ws.response is not None
            assert "Sec-WebSocket-Extensions" not in ws.response.headers


def test_settings_come_from_the_environment(monkeypatch: object) -> None:
    import pytest

    from server.api.deps import Settings

    mp = monkeypatch
    assert isinstance(mp, pytest.MonkeyPatch)
    for k, v in {
        "HRN_HOST": "127.0.0.2",
        "HRN_PORT": "8123",
        "HRN_SCENARIOS": "/tmp/s",
        "HRN_DB": "/tmp/x.db",
        "HRN_TOKEN": "tok",
    }.items():
        mp.setenv(k, v)
    s = Settings.from_env(port=9000)
    assert (s.host, s.port, str(s.scenarios), str(s.db), s.token) == (
        "127.0.0.2",
        9000,
        "/tmp/s",
        "/tmp/x.db",
        "tok",
    )
    mp.setenv("HRN_PORT", "eighty")
    with pytest.raises(ValueError, match="HRN_PORT"):
        Settings.from_env()
    mp.setenv("HRN_PORT", "8123")
    mp.delenv("HRN_TOKEN")
    assert Settings.from_env().token != Settings.from_env().token  # fresh and random
