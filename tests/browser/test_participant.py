"""The participant page in Chromium against a real server: a drag moves z toward the drag,
release (or losing focus) stops the input, the arrow keys steer, a reload mid-trial
resumes it, the page shows no robots and no condition, and q_r's red dot is where the
field's geometry puts it."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from playwright.sync_api import BrowserContext, Page, WebSocket

from tests.browser.conftest import FAST, VIEWPORT, Server
from tests.browser.support import BLUE, RED, ROBOT, count_near, field_pixel, near, pixel

#: The paper's field, q_r and start (scenarios/paper-delay.toml), and the page's margin.
FIELD = (3.5, 2.5)
Q_R = (0.55, 0.60)
START = (2.6, 1.6)
MARGIN = 24
SCREEN = (0.0, 0.0, float(VIEWPORT["width"]), float(VIEWPORT["height"]))


def open_running(server: Server, page: Page, **body: Any) -> dict[str, Any]:
    """A trial opened on the participant page and started; returns its view."""
    trial = server.create(**body)
    page.goto(trial["participant_url"])
    page.wait_for_function("() => window.hrnParticipant && window.hrnParticipant.hello !== null")
    server.act(trial["id"], "start")
    page.wait_for_function("() => window.hrnParticipant.state === 'running'")
    return trial


def z_of(server: Server, trial: str) -> tuple[float, float]:
    row = server.last_row(trial)
    return row["z_x"], row["z_y"]


def wait_moving(server: Server, trial: str, since: tuple[float, float], dist: float) -> None:
    end = time.monotonic() + 8
    while math.dist(z_of(server, trial), since) < dist:
        assert time.monotonic() < end, f"z did not move {dist} m"
        time.sleep(0.1)


def test_drag_moves_z_toward_the_drag_and_release_stops_it(server: Server, page: Page) -> None:
    trial = open_running(server, page)
    tid = trial["id"]
    z0 = z_of(server, tid)
    # Press in the middle, drag 100 px left and 60 px down: toward -x and -y in metres.
    page.mouse.move(640, 400)
    page.mouse.down()
    page.mouse.move(540, 460, steps=6)
    wait_moving(server, tid, z0, 0.25)
    z1 = z_of(server, tid)
    moved = (z1[0] - z0[0], z1[1] - z0[1])
    drag = (-100.0, -60.0)  # y up in metres
    cos = (moved[0] * drag[0] + moved[1] * drag[1]) / (math.hypot(*moved) * math.hypot(*drag))
    assert cos > 0.98, (moved, cos)
    # u_h = drag_gain (1/s) * the drag in metres of the field (under the 0.5 m/s limit).
    row = server.row_now(tid)
    scale = min((SCREEN[2] - 2 * MARGIN) / FIELD[0], (SCREEN[3] - 2 * MARGIN) / FIELD[1])
    expected = (drag[0] / scale, drag[1] / scale)
    assert math.isclose(row["uh_x"], expected[0], rel_tol=1e-6), (row, expected)
    assert math.isclose(row["uh_y"], expected[1], rel_tol=1e-6), (row, expected)
    # A drag longer than vmax / gain is capped at vmax, in the drag's direction.
    page.mouse.move(240, 460, steps=4)
    row = server.row_now(tid)
    assert math.isclose(math.hypot(row["uh_x"], row["uh_y"]), 0.5, rel_tol=1e-9)
    page.mouse.up()
    row = server.row_now(tid)
    assert (row["uh_x"], row["uh_y"]) == (0.0, 0.0)
    after = server.rows(tid, row["t"], row["t"] + 0.5)
    assert all(r["uh_x"] == 0.0 and r["uh_y"] == 0.0 for r in after)  # and it stays zero
    # z goes on only as the network settles: pulled back toward the robots behind it.
    back = (after[-1]["z_x"] - after[0]["z_x"], after[-1]["z_y"] - after[0]["z_y"])
    assert back[0] * drag[0] + back[1] * drag[1] <= 0.0, back
    commands = server.http.get(f"/api/trials/{tid}/commands").json()
    assert (commands[-1]["vx"], commands[-1]["vy"]) == (0.0, 0.0), commands[-1]
    assert commands[-1]["status"] == "ok"
    server.act(tid, "stop")


def test_losing_focus_releases_the_drag(server: Server, page: Page) -> None:
    trial = open_running(server, page)
    tid = trial["id"]
    page.mouse.move(640, 400)
    page.mouse.down()
    page.mouse.move(700, 400, steps=4)
    end = time.monotonic() + 5
    while server.row_now(tid)["uh_x"] <= 0:
        assert time.monotonic() < end, "the drag never reached the server"
        time.sleep(0.05)
    page.evaluate("window.dispatchEvent(new Event('blur'))")  # the window lost focus
    row = server.row_now(tid)
    assert (row["uh_x"], row["uh_y"]) == (0.0, 0.0)
    page.mouse.up()
    server.act(tid, "stop")


def test_arrow_keys_steer(server: Server, page: Page) -> None:
    trial = open_running(server, page)
    tid = trial["id"]
    page.locator("#stage").focus()
    z0 = z_of(server, tid)
    page.keyboard.down("ArrowLeft")
    wait_moving(server, tid, z0, 0.1)
    row = server.row_now(tid)
    assert row["uh_x"] < 0 and abs(row["uh_y"]) < 1e-12
    assert math.isclose(row["uh_x"], -0.25, rel_tol=1e-9)  # half the 0.5 m/s limit
    page.keyboard.up("ArrowLeft")
    assert server.row_now(tid)["uh_x"] == 0.0
    server.act(tid, "stop")


def test_reload_mid_trial_resumes_it(server: Server, page: Page) -> None:
    trial = open_running(server, page)
    tid = trial["id"]
    page.mouse.move(640, 400)
    page.mouse.down()
    page.mouse.move(560, 400, steps=4)
    z0 = z_of(server, tid)
    wait_moving(server, tid, z0, 0.1)
    page.mouse.up()
    t_before = server.trial(tid)["t"]
    page.reload()
    page.wait_for_function(
        "() => window.hrnParticipant && window.hrnParticipant.state === 'running'"
    )
    view = server.wait_state(tid, "running")
    assert view["participant_connected"] is True
    assert view["t"] >= t_before
    events = [e["kind"] for e in server.http.get(f"/api/trials/{tid}/events").json()]
    assert "rejoin" in events
    # The rejoined page got z's trail so far, and steers again.
    assert page.evaluate("window.hrnParticipant.trail.points.length") > 2
    z1 = z_of(server, tid)
    page.mouse.move(640, 400)
    page.mouse.down()
    page.mouse.move(640, 330, steps=4)  # up: +y
    wait_moving(server, tid, z1, 0.1)
    z2 = z_of(server, tid)
    assert z2[1] > z1[1]
    page.mouse.up()
    server.act(tid, "stop")
    page.wait_for_function("() => window.hrnParticipant.state === 'finished'")
    assert page.locator("#overlay-title").inner_text() == "Finished"


def test_no_robots_no_condition_and_the_red_dot_at_q_r(server: Server, page: Page) -> None:
    received: list[dict[str, Any]] = []

    def on_ws(ws: WebSocket) -> None:
        ws.on("framereceived", lambda payload: received.append(json.loads(payload)))

    page.on("websocket", on_ws)
    trial = server.create(participant="p-secret", condition="delay-secret")
    page.goto(trial["participant_url"])
    page.wait_for_function("() => window.hrnParticipant && window.hrnParticipant.hello !== null")
    assert "Waiting for the experimenter" in page.locator("#overlay").inner_text()
    server.act(trial["id"], "start")
    page.wait_for_function(
        "() => window.hrnParticipant.frame && window.hrnParticipant.frame.t > 0.3"
    )
    page.wait_for_timeout(2700)  # the brief "Running" card has faded
    shot = page.screenshot()
    # Nothing about the condition or the participant, anywhere on the page or the wire.
    text = page.locator("body").inner_text()
    assert "delay-secret" not in text and "p-secret" not in text
    assert page.locator("#condition").is_hidden()
    hello = next(m for m in received if m["type"] == "hello")
    assert "condition" not in hello and "participant" not in hello and "robots" not in hello
    assert hello["display"]["robots"] is False and hello["display"]["condition"] is False
    frames = [m for m in received if m["type"] == "frame"]
    assert frames and all("q" not in f and "eta" not in f and "xi" not in f for f in frames)
    # The red dot at q_r's pixel, the blue dot at z's; no robot drawn.
    x, y = field_pixel(SCREEN, FIELD, MARGIN, Q_R)
    assert near(pixel(shot, x, y), RED), pixel(shot, x, y)
    zx, zy = field_pixel(SCREEN, FIELD, MARGIN, tuple(frames[-1]["z"]))
    assert near(pixel(shot, zx, zy), BLUE, tol=60), pixel(shot, zx, zy)
    assert count_near(shot, ROBOT, tol=6) < 20
    # Nor far from it: a few dot radii away there is no red.
    assert not near(pixel(shot, x + 20, y), RED, tol=60)
    server.act(trial["id"], "stop")


def test_a_wrong_link_says_so(server: Server, page: Page) -> None:
    trial = server.create()
    page.goto(f"{server.url}/?trial={trial['id']}&token=not-the-token")
    page.wait_for_function(
        "() => document.getElementById('overlay-title').textContent === 'Cannot join this trial'"
    )
    assert "token" in page.locator("#overlay-text").inner_text()
    page.goto(f"{server.url}/")
    assert "trial link" in page.locator("#overlay-title").inner_text()


def test_an_idle_page_keeps_the_heartbeat(server: Server, page: Page) -> None:
    """No input for several heartbeats: the page pings, so the trial does not take it for a
    frozen page (which the server disconnects after ``heartbeat`` s of silence)."""
    sent: list[dict[str, Any]] = []

    def on_socket(ws: WebSocket) -> None:
        ws.on("framesent", lambda payload: sent.append(json.loads(payload)))

    page.on("websocket", on_socket)
    trial = open_running(server, page)
    heartbeat = page.evaluate("window.hrnParticipant.hello.heartbeat")
    assert heartbeat == 1.0
    page.wait_for_timeout(4000 * heartbeat)  # (Playwright delivers the socket events meanwhile)
    view = server.http.get(f"/api/trials/{trial['id']}").json()
    assert view["state"] == "running" and view["participant_connected"] is True, view
    assert sum(m["type"] == "ping" for m in sent) >= 8, sent[-5:]
    kinds = [e["kind"] for e in server.http.get(f"/api/trials/{trial['id']}/events").json()]
    assert "disconnect" not in kinds, kinds
    server.act(trial["id"], "stop")


def test_frames_arrive_late_by_the_display_delay(
    server: Server, page: Page, context: BrowserContext
) -> None:
    """Under ``display.delay`` the participant's page gets (and draws) the state of a tick
    that is late by the delay: each participant frame's trial time, against the server's
    current tick when it left (the observers' frames, which always carry the newest tick,
    interpolated at the frame's send time), is late by the delay to within a tick plus a
    frame period."""
    delay, dt, rate = 0.5, 0.01, 60.0  # paper-delay: dt = 0.01 s; display.rate 60 Hz
    seen: dict[str, list[dict[str, Any]]] = {"participant": [], "observer": []}

    def recorder(role: str) -> Any:
        def on_ws(ws: WebSocket) -> None:
            def got(payload: str | bytes) -> None:
                msg = json.loads(payload)
                if msg["type"] == "frame":
                    seen[role].append(msg)

            ws.on("framereceived", got)

        return on_ws

    trial = server.create(overrides={**FAST, "display.delay": delay})
    watcher = context.new_page()
    watcher.on("websocket", recorder("observer"))
    watcher.goto(trial["observer_url"])
    page.on("websocket", recorder("participant"))
    page.goto(trial["participant_url"])
    page.wait_for_function("() => window.hrnParticipant && window.hrnParticipant.hello !== null")
    server.act(trial["id"], "start")
    page.wait_for_function(
        "() => window.hrnParticipant.frame && window.hrnParticipant.frame.t > 1.5"
    )
    watcher.wait_for_timeout(300)
    server.act(trial["id"], "stop")
    ts = np.array([f["ts"] for f in seen["observer"]])
    now = np.array([f["t"] for f in seen["observer"]])
    assert len(ts) > 60 and bool(np.all(np.diff(ts) > 0)), len(ts)
    late = [
        float(np.interp(f["ts"], ts, now)) - f["t"]
        for f in seen["participant"]
        if ts[0] <= f["ts"] <= ts[-1] and f["t"] > 0.2  # shown tick 0 until a frame arrives
    ]
    assert len(late) > 30, len(late)
    tol = dt + 1 / rate
    assert all(abs(x - delay) <= tol for x in late), (min(late), max(late))
    # What the page drew last is such a late frame, never a newer state.
    drawn = page.evaluate("window.hrnParticipant.frame.t")
    assert drawn in [f["t"] for f in seen["participant"]]
    print(f"display delay {delay} s: frames late by {min(late):.3f}..{max(late):.3f} s")
    watcher.close()


#: A steps reference that jumps at t = 3.5 s and 7 s (after the "Running" card has faded).
STEPS = {"reference.motion": "steps", "reference.interval": 3.5, "reference.moves": 2}


def test_the_red_dot_moves_with_a_steps_reference(
    server: Server, page: Page, tmp_path: Path
) -> None:
    """A ``steps`` reference: hello says q_r moves, the frames carry it, and the red dot is
    drawn where the server's recorded q_r puts it, before the first jump and after it (read
    from the page's drawing and from the screenshot's pixels), the old place then empty."""
    received: list[dict[str, Any]] = []

    def on_ws(ws: WebSocket) -> None:
        ws.on("framereceived", lambda payload: received.append(json.loads(payload)))

    page.on("websocket", on_ws)
    trial = open_running(server, page, overrides={**FAST, **STEPS})
    tid = trial["id"]
    hello = next(m for m in received if m["type"] == "hello")
    assert hello["reference_moves"] is True and tuple(hello["reference"]) == Q_R
    shots: list[tuple[tuple[float, float], bytes, list[float]]] = []
    for after in (2.8, 4.0):  # before the jump at 3.5 s, then after it
        page.wait_for_function(
            f"() => window.hrnParticipant.frame && window.hrnParticipant.frame.t > {after}"
        )
        # What the page drew last, and the q_r its frame carried, in one evaluation.
        drawn = page.evaluate(
            "() => { const a = window.hrnParticipant; a.dirty = true;"
            " return new Promise((ok) => requestAnimationFrame(() => requestAnimationFrame("
            " () => ok({t: a.frame.t, qr: a.frame.qr, at: a.view.referenceAt}))));"
            " }"
        )
        shot = page.screenshot(path=tmp_path / f"after-{after}.png")
        assert (drawn["t"] < 3.5) == (after < 3.5), drawn  # either side of the jump
        shots.append((tuple(drawn["qr"]), shot, drawn["at"]))
    (before, shot0, at0), (after_jump, shot1, at1) = shots
    # The frames' q_r is the server's: the recorded qr columns at the jump.
    rows = server.rows(tid, 3.3, 3.7)
    recorded = sorted({(r["qr_x"], r["qr_y"]) for r in rows}, key=lambda p: p != Q_R)
    assert len(recorded) == 2 and recorded[0] == before, recorded  # (samples.csv: 12 digits)
    assert math.dist(recorded[1], after_jump) < 1e-9, (recorded, after_jump)
    jump = math.dist(before, after_jump)
    assert 0.3 - 1e-9 <= jump <= 0.5 + 1e-9, jump  # the default jump = [0.3, 0.5] m
    # Drawn where the field's geometry puts q_r (computed here, not by the page).
    for qr, shot, at in ((before, shot0, at0), (after_jump, shot1, at1)):
        x, y = field_pixel(SCREEN, FIELD, MARGIN, qr)
        assert math.dist((x, y), at) < 1e-6, (qr, at, (x, y))
        assert near(pixel(shot, x, y), RED), (qr, pixel(shot, x, y))
    # After the jump the old place is empty (no red there) and the new one red.
    x0, y0 = field_pixel(SCREEN, FIELD, MARGIN, before)
    assert not near(pixel(shot1, x0, y0), RED, tol=60), pixel(shot1, x0, y0)
    x1, y1 = field_pixel(SCREEN, FIELD, MARGIN, after_jump)
    assert not near(pixel(shot0, x1, y1), RED, tol=60), pixel(shot0, x1, y1)
    frames = [m for m in received if m["type"] == "frame"]
    assert all("qr" in f for f in frames)
    server.act(tid, "stop")
