"""The experimenter console in Chromium against a real server: the token asked once, a trial
created from the form and driven from its participant link in a second page, the live view,
controls and the Escape emergency stop, live parameters, a bad scenario edit shown at its
field, and a finished trial's metrics, figures and downloads."""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
from playwright.sync_api import BrowserContext, Page
from websockets.exceptions import ConnectionClosed

from tests.browser.conftest import FAST, TOKEN, Server
from tests.browser.support import RED, ROBOT, count_near, field_pixel, near, pixel
from tests.servers import recv, send

FIELD = (3.5, 2.5)
Q_R = (0.55, 0.60)
#: The live view's margin (web/js/experimenter.js).
MARGIN = 12
ROOT = Path(__file__).resolve().parents[2]


def console(page: Page, server: Server) -> Page:
    """The console opened with the token in the link, as hrn serve prints it."""
    page.goto(f"{server.url}/experimenter?token={server.token}")
    page.wait_for_selector("#tf-scenario option[value='paper-delay']", state="attached")
    return page


def select(page: Page, trial: str) -> None:
    page.wait_for_selector(f"tr[data-trial='{trial}'] button")
    page.click(f"tr[data-trial='{trial}'] button")
    page.wait_for_function(f"() => window.hrnExperimenter.selected === '{trial}'")


def test_token_is_asked_once(server: Server, page: Page) -> None:
    page.goto(f"{server.url}/experimenter")
    dialog = page.locator("#token-dialog")
    assert dialog.is_visible()
    page.fill("#token-input", "wrong")
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#token-error:not([hidden])")
    assert "not the experimenter token" in page.inner_text("#token-error")
    page.fill("#token-input", TOKEN)
    page.click("#token-form button[type=submit]")
    page.wait_for_selector("#tf-scenario option[value='paper-delay']", state="attached")
    assert not dialog.is_visible()
    page.reload()  # kept in this browser: not asked again
    page.wait_for_selector("#tf-scenario option[value='paper-delay']", state="attached")
    assert not page.locator("#token-dialog").is_visible()


def test_create_open_link_start_and_see_it_move(
    server: Server, page: Page, context: BrowserContext
) -> None:
    console(page, server)
    page.select_option("#tf-scenario", "paper-delay")
    page.fill("#tf-participant", "p42")
    page.fill("#tf-condition", "delay")
    page.fill(
        "#tf-overrides",
        "sim.plant = kinematic\nsim.duration = 120\ngraph.a = 2\ngraph.b = 1\n"
        "operator.vmax = 0.5\nchannel.delay = 0.8",
    )
    page.click("#tf-create")
    page.wait_for_selector("#tf-link:not([hidden])")
    link = page.input_value("#tf-url")
    assert "token=" in link and "trial=" in link
    tid = link.split("trial=")[1].split("&")[0]
    view = server.trial(tid)
    assert (view["participant"], view["condition"], view["state"]) == ("p42", "delay", "created")
    assert view["overrides"]["channel.delay"] == 0.8
    page.click("#tf-copy")
    page.wait_for_function("() => document.getElementById('tf-copied').textContent !== ''")
    # The participant opens the link in a second page.
    participant = context.new_page()
    participant.goto(link)
    participant.wait_for_function("() => window.hrnParticipant && window.hrnParticipant.hello")
    page.wait_for_function("() => window.hrnExperimenter.selected !== null")
    page.wait_for_function(f"() => window.hrnExperimenter.selected === '{tid}'")
    page.wait_for_function("() => !document.getElementById('act-start').disabled")
    page.click("#act-start")
    participant.wait_for_function("() => window.hrnParticipant.state === 'running'")
    page.wait_for_function("() => document.getElementById('trial-state').textContent === 'running'")
    # The experimenter sees every robot move as the participant drags.
    page.wait_for_function("() => window.hrnExperimenter.frame && window.hrnExperimenter.frame.eta")
    start = page.evaluate("window.hrnExperimenter.frame.z")
    participant.mouse.move(640, 400)
    participant.mouse.down()
    participant.mouse.move(540, 460, steps=5)
    page.wait_for_function(
        f"() => Math.hypot(window.hrnExperimenter.frame.z[0] - {start[0]}, "
        f"window.hrnExperimenter.frame.z[1] - {start[1]}) > 0.3"
    )
    frame: dict[str, Any] = page.evaluate("window.hrnExperimenter.frame")
    assert len(frame["eta"]) == 6 and len(frame["q"]) == 6 and frame["energy"]["S0"] > 0
    assert frame["z"][0] < start[0] and frame["z"][1] < start[1]
    participant.mouse.up()
    # The live view: q_r's red dot where the field's geometry puts it, and the robots drawn.
    shot = page.screenshot()
    box = page.locator("#live-view").bounding_box()
    assert box is not None
    inner = (box["x"] + 1, box["y"] + 1, box["width"] - 2, box["height"] - 2)  # its border
    x, y = field_pixel(inner, FIELD, MARGIN, Q_R)
    assert near(pixel(shot, x, y), RED), pixel(shot, x, y)
    assert count_near(shot, ROBOT, tol=6) > 100
    # The live plots have data, and the controls follow the state.
    assert page.evaluate("window.hrnExperimenter.plots.error.t.length") > 3
    assert page.is_disabled("#act-start") and page.is_enabled("#act-pause")
    page.click("#act-pause")
    page.wait_for_function(
        "() => document.getElementById('trial-state').textContent.startsWith('paused')"
    )
    participant.wait_for_function("() => window.hrnParticipant.state === 'paused'")
    assert "paused the trial" in participant.inner_text("#overlay")
    page.click("#act-resume")
    server.wait_state(tid, "running")
    page.click("#act-stop")
    server.wait_state(tid, "finished")
    participant.wait_for_function("() => window.hrnParticipant.state === 'finished'")
    participant.close()


def test_escape_is_an_emergency_stop(server: Server, page: Page) -> None:
    trial = server.create(operator="proportional:gain=1.0,vmax=0.5")
    console(page, server)
    server.act(trial["id"], "start")
    select(page, trial["id"])
    page.wait_for_function(
        "() => window.hrnExperimenter.frame && window.hrnExperimenter.frame.t > 0.2"
    )
    page.locator("#tf-participant").focus()  # wherever the focus is
    page.keyboard.press("Escape")
    view = server.wait_state(trial["id"], "paused", timeout=5)
    assert view["pause_reason"] == "estop"
    page.wait_for_function(
        "() => document.getElementById('trial-state').textContent === 'paused (estop)'"
    )
    page.wait_for_function(
        f"() => document.getElementById('estop-status').textContent.includes('{trial['id']}')"
    )
    server.act(trial["id"], "stop")


def test_a_degraded_trial_is_marked_in_the_trials_list(
    server: Server, page: Page, tmp_path: Path
) -> None:
    """A participant that sends one command and stops: its command goes stale 0.25 s later
    (display.deadman), on most of the trial's ticks, and the ended trial is degraded."""
    stale = server.create(overrides={**FAST, "sim.duration": 3.0}, participant="gone-quiet")
    waiting = server.create(participant="not-yet")
    with server.ws(stale) as ws:
        recv(ws, "hello")
        server.act(stale["id"], "start")
        send(ws, type="command", seq=1, vx=0.1, vy=0.0)
        while recv(ws, "frame")["seq"] != 1:  # applied; no command follows
            pass
        # Pings keep the participant connected (the heartbeat), frames are read as they come.
        # The server closes the socket once the trial has ended, which can be before the
        # API reports it finished (that waits for its summary's commit).
        end, pinged = time.monotonic() + 20, 0.0
        with contextlib.suppress(ConnectionClosed):
            while (view := server.trial(stale["id"]))["state"] != "finished":
                assert time.monotonic() < end, view["state"]
                if time.monotonic() - pinged > 0.2:
                    send(ws, type="ping")
                    pinged = time.monotonic()
                recv(ws)
    view = server.wait_state(stale["id"], "finished")
    assert view["degraded"] and any("DEGRADED_STALE_SHARE" in r for r in view["degraded"])
    assert view["timing"]["stale_share"] > 0.5
    console(page, server)
    row = f"tr[data-trial='{stale['id']}']"
    page.wait_for_selector(f"{row}[data-degraded] .degraded-mark")
    mark = page.locator(f"{row} .degraded-mark")
    assert mark.inner_text() == "⚠"
    label = mark.get_attribute("aria-label") or ""
    assert label.startswith("degraded: ") and "DEGRADED_STALE_SHARE" in label
    assert mark.get_attribute("title") == label
    assert page.locator(f"{row} td[data-state]").inner_text().startswith("finished")
    other = page.locator(f"tr[data-trial='{waiting['id']}']")
    assert other.get_attribute("data-degraded") is None  # not judged: no mark
    assert other.locator(".degraded-mark").count() == 0
    page.locator("#trials-table").screenshot(path=str(tmp_path / "degraded.png"))
    print(f"screenshot: {tmp_path / 'degraded.png'}")
    server.act(waiting["id"], "stop")


def test_live_delay_change_and_a_bad_one_at_its_field(server: Server, page: Page) -> None:
    trial = server.create(operator="proportional:gain=1.0,vmax=0.5")
    console(page, server)
    server.act(trial["id"], "start")
    select(page, trial["id"])
    page.wait_for_function("() => document.getElementById('p-delay').value === '0.5'")
    page.fill("#p-delay", "1.0")
    page.click("button[data-param='channel.delay']")
    page.wait_for_function(
        "() => document.getElementById('p-delay-error').textContent.startsWith('set')"
    )
    assert server.trial(trial["id"])["params"]["channel.delay"] == 1.0
    page.fill("#p-delay", "-1")
    page.click("button[data-param='channel.delay']")
    page.wait_for_function(
        "() => document.getElementById('p-delay-error').textContent.includes('>= 0')"
    )
    assert page.get_attribute("#p-delay", "aria-invalid") == "true"
    assert server.trial(trial["id"])["params"]["channel.delay"] == 1.0
    page.fill("#p-gain", "fast")
    page.click("button[data-param='operator.gain']")
    assert "expected a number" in page.inner_text("#p-gain-error")
    server.act(trial["id"], "stop")


def test_bad_scenario_edit_shows_the_error_at_its_field(server: Server, page: Page) -> None:
    console(page, server)
    page.click("#scenario-list button:text-is('paper-delay')")
    page.wait_for_selector("#editor:not([hidden])")
    page.click("#editor summary:text-is('[channel]')")
    page.fill("#sc-channel-delay", "-1")
    page.click("#editor summary:text-is('[robots]')")
    page.fill("#sc-robots-radius", "0")
    page.click("#editor-validate")
    error = page.locator("#sc-channel-delay-error")
    error.wait_for()
    assert "channel.delay: must be >= 0" in error.inner_text() and "(got -1)" in error.inner_text()
    assert page.get_attribute("#sc-channel-delay", "aria-invalid") == "true"
    assert "robots.radius: must be > 0" in page.inner_text("#sc-robots-radius-error")
    assert page.locator("#sc-graph-a-error").is_hidden()  # only the bad fields
    # A cross-field check (an accessible robot that does not exist) lands at its field too.
    page.fill("#sc-channel-delay", "0.5")
    page.fill("#sc-robots-radius", "0.06")
    page.fill("#sc-robots-accessible", "[3, 9]")
    page.click("#editor-validate")
    page.locator("#sc-robots-accessible-error").wait_for()
    assert "robots.accessible" in page.inner_text("#sc-robots-accessible-error")
    assert page.locator("#sc-channel-delay-error").is_hidden()
    # A field that is not JSON is refused before it is sent, at the field too.
    page.fill("#sc-channel-delay", "[0.5,")
    page.click("#editor-validate")
    assert "expected a number" in page.inner_text("#sc-channel-delay-error")
    # A shipped scenario is read-only: saving under its name says so at the name.
    page.fill("#sc-channel-delay", "1.0")
    page.fill("#sc-robots-accessible", "[3, 4]")
    page.click("#editor-save")
    page.wait_for_selector("#sc-name-error:not([hidden])")
    assert "read-only" in page.inner_text("#sc-name-error")
    # Under a new name it saves, and the trial form offers it.
    page.fill("#sc-name", "slow-link")
    page.click("#editor-save")
    page.wait_for_function(
        "() => document.getElementById('editor-status').textContent.includes('Saved')"
    )
    page.wait_for_selector("#tf-scenario option[value='slow-link']", state="attached")
    got = server.http.get("/api/scenarios/slow-link").json()
    assert got["scenario"]["channel"]["delay"] == 1.0 and got["read_only"] is False


def test_a_bad_override_shows_at_the_overrides(server: Server, page: Page) -> None:
    console(page, server)
    page.fill("#tf-overrides", "channel.delay = -2")
    page.click("#tf-create")
    page.wait_for_selector("#tf-overrides-error:not([hidden])")
    assert "channel.delay" in page.inner_text("#tf-overrides-error")
    assert page.locator("#tf-link").is_hidden()
    page.fill("#tf-overrides", "this is not an override")
    page.click("#tf-create")
    assert "expected field = value" in page.inner_text("#tf-overrides-error")


def test_figures_and_downloads_of_a_finished_trial(
    server: Server, page: Page, tmp_path: Path
) -> None:
    fast = {**dict(FAST), "sim.duration": 3.0}
    a = server.create(operator="proportional:gain=1.0,vmax=0.5", overrides=fast,
                      condition="delay")  # fmt: skip
    b = server.create(scenario="paper-no-delay", operator="proportional:gain=1.0,vmax=0.5",
                      overrides=fast, condition="no-delay")  # fmt: skip
    for t in (a, b):
        server.act(t["id"], "start")
    for t in (a, b):
        server.wait_state(t["id"], "finished")
    console(page, server)
    select(page, a["id"])
    page.wait_for_selector("#figures figure[data-figure='energy'] img")
    for name in ("trajectories", "positions", "input", "energy"):
        img = page.locator(f"#figures figure[data-figure='{name}'] img")
        assert img.evaluate("i => i.complete && i.naturalWidth > 400"), name
    assert page.inner_text("#metrics").count("—") < 8  # metrics beside them
    page.select_option("#compare-with", b["id"])
    page.wait_for_selector("#figures figure[data-figure='compare'] img")
    with page.expect_download() as dl:
        page.click("#downloads button:text-is('samples.csv')")
    path = tmp_path / "samples.csv"
    dl.value.save_as(path)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("t,z_x,z_y,uh_x,uh_y") and len(lines) == 301
    with page.expect_download() as dl:
        page.click("#downloads button:text-is('compare.png')")
    dl.value.save_as(tmp_path / "compare.png")
    assert (tmp_path / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figures_rest_and_hrn_plot_of_a_server_trial(server: Server, tmp_path: Path) -> None:
    trial = server.create(operator="proportional:gain=1.0,vmax=0.5",
                          overrides={**dict(FAST), "sim.duration": 2.0})  # fmt: skip
    tid = trial["id"]
    r = server.http.get(f"/api/trials/{tid}/figures/trajectories.png")
    assert r.status_code == 409 and "no samples yet" in r.json()["detail"]
    server.act(tid, "start")
    server.wait_state(tid, "finished")
    r = server.http.get(f"/api/trials/{tid}/figures/trajectories.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n" and len(r.content) > 20_000
    listed = server.http.get(f"/api/trials/{tid}/figures").json()
    names = ["trajectories", "positions", "input", "energy", "operator"]
    assert [f["name"] for f in listed] == names
    r = server.http.get(f"/api/trials/{tid}/figures/nope.png")
    assert r.status_code == 404 and "there are trajectories" in r.json()["detail"]
    assert server.http.get("/api/trials/000000000000/figures/input.png").status_code == 404
    r = server.http.get(f"/api/trials/{tid}/compare/{tid}.png")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"
    assert httpx.get(f"{server.url}/api/trials/{tid}/figures/input.png").status_code == 401
    bad = {"Authorization": "Bearer wrong"}
    assert (
        httpx.get(f"{server.url}/api/trials/{tid}/figures/input.png", headers=bad).status_code
        == 403
    )
    # hrn plot with a trial id fetches it from the server.
    out = tmp_path / "figs"
    started = time.monotonic()
    res = subprocess.run(
        [sys.executable, "-m", "server", "plot", tid, "--compare", tid, "--out", str(out),
         "--server", server.url, "--token", server.token],
        cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "compare.png",
        "energy.png",
        "input.png",
        "positions.png",
        "trajectories.png",
    ]
    assert time.monotonic() - started < 60
    res = subprocess.run(
        [sys.executable, "-m", "server", "plot", tid, "--server", server.url, "--token", "wrong"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert res.returncode == 1 and "HTTP 403" in res.stderr


def test_a_person_drives_a_trial_to_q_r_and_downloads_its_figures(
    server: Server, page: Page, context: BrowserContext, tmp_path: Path
) -> None:
    """The issue's "done when", end to end: the console creates and starts a trial, the
    participant page drives it to q_r with the mouse (a hand closing the loop on z as a
    person would: drag toward the red dot, less as it gets near), every robot arrives,
    and the console downloads the figures."""
    q_r = (2.1, 1.2)
    console(page, server)
    page.select_option("#tf-scenario", "paper-delay")
    page.fill("#tf-participant", "p99")
    page.fill("#tf-condition", "delay")
    page.fill(
        "#tf-overrides",
        "sim.plant = kinematic\nsim.duration = 120\ngraph.a = 4\ngraph.b = 2\n"
        f"operator.vmax = 0.5\nreference.position = [{q_r[0]}, {q_r[1]}]\n"
        "reference.tolerance = 0.08",
    )
    page.click("#tf-create")
    page.wait_for_selector("#tf-link:not([hidden])")
    link = page.input_value("#tf-url")
    tid = link.split("trial=")[1].split("&")[0]
    hand = context.new_page()
    hand.goto(link)
    hand.wait_for_function("() => window.hrnParticipant && window.hrnParticipant.hello")
    page.wait_for_function("() => !document.getElementById('act-start').disabled")
    page.click("#act-start")
    hand.wait_for_function("() => window.hrnParticipant.state === 'running'")
    scale = min((1280 - 48) / FIELD[0], (800 - 48) / FIELD[1])  # px per m on the page
    hand.mouse.move(640, 400)
    hand.mouse.down()
    end = time.monotonic() + 60
    next_check = 0.0
    settled_until: float | None = None
    # Keep closing the loop until every robot has stayed at q_r for 2 s, and stop the trial
    # with the hand still on it: a release first would leave the network coasting, and
    # arrival counts only if the robots are still inside at the end.
    while settled_until is None or time.monotonic() < settled_until:
        z = hand.evaluate("window.hrnParticipant.frame.z")
        dx, dy = 2.0 * (q_r[0] - z[0]), 2.0 * (q_r[1] - z[1])  # metres to drag, gain 1/s
        s = (dx * dx + dy * dy) ** 0.5
        if s > 0.5:
            dx, dy = dx * 0.5 / s, dy * 0.5 / s
        hand.mouse.move(640 + dx * scale, 400 - dy * scale)
        if time.monotonic() > next_check:
            next_check = time.monotonic() + 0.5
            arrived = (server.trial(tid)["metrics"] or {}).get("arrival_time") is not None
            if not arrived:
                settled_until = None
            elif settled_until is None:
                settled_until = time.monotonic() + 2.0
        assert time.monotonic() < end, f"not every robot reached q_r: {server.trial(tid)}"
        hand.wait_for_timeout(50)
    page.click("#act-stop")
    hand.mouse.up()
    view = server.wait_state(tid, "finished")
    assert view["metrics"]["arrival_time"] is not None
    assert view["metrics"]["final_max_error"] < 0.08
    hand.wait_for_function("() => window.hrnParticipant.state === 'finished'")
    hand.close()
    page.wait_for_selector("#figures figure[data-figure='trajectories'] img")
    for name in ("trajectories", "positions", "input", "energy"):
        with page.expect_download() as dl:
            page.click(f"#downloads button:text-is('{name}.png')")
        path = tmp_path / f"{name}.png"
        dl.value.save_as(path)
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000


def test_the_links_panel_flags_a_broken_edge_and_sets_the_links(server: Server, page: Page) -> None:
    """A lossy link under ``hold``: the console's links panel turns an edge red (with the
    server's passivity event), its controls switch the policy live, and a bad value is shown
    at its control with nothing changed."""
    lossy = {**FAST, "channel.loss": 0.2, "channel.loss_burst": 3, "channel.policy": "hold"}
    trial = server.create(operator="proportional:gain=1.0,vmax=0.5", overrides=lossy)
    tid = trial["id"]
    console(page, server)
    server.act(tid, "start")
    select(page, tid)
    page.wait_for_selector("#links-table tbody tr[data-edge='1-2']")
    assert page.locator("#links-table tbody tr").count() == 6
    page.wait_for_selector("#links-table tr.broken", timeout=20_000)
    broken = page.locator("#links-table tr.broken th").first.inner_text()
    assert page.locator("#links-alarm").is_visible()
    assert broken in page.inner_text("#links-alarm")
    assert "link layer on" in page.inner_text("#links-state")
    events = server.http.get(f"/api/trials/{tid}/events").json()
    assert any(e["kind"] == "passivity" for e in events), events
    row = page.locator("#links-table tr.broken").first
    observer = row.locator("td").first.inner_text()  # "w_i / w_j"
    assert "-" in observer, observer
    page.screenshot(path=str(server.tmp / "links-panel.png"))
    # The controls show the live values; a bad one is refused at its control.
    page.click("#links-controls summary")
    assert page.input_value("#l-channel-policy") == "hold"
    assert page.input_value("#l-channel-loss") == "0.2"
    page.fill("#l-channel-loss", "2")
    page.click("#links-apply")
    page.wait_for_function(
        "() => document.getElementById('l-channel-loss-error').textContent"
        ".startsWith('channel.loss:')"
    )
    assert page.get_attribute("#l-channel-loss", "aria-invalid") == "true"
    assert server.trial(tid)["params"]["channel.loss"] == 0.2
    # Policy passive-hold, loss back to 0.2: applied live, one param event each.
    page.fill("#l-channel-loss", "0.2")
    page.select_option("#l-channel-policy", "passive-hold")
    page.click("#links-apply")
    page.wait_for_function(
        "() => document.getElementById('links-said').textContent.startsWith('set at t =')"
    )
    assert server.trial(tid)["params"]["channel.policy"] == "passive-hold"
    params = [
        e for e in server.http.get(f"/api/trials/{tid}/events").json() if e["kind"] == "param"
    ]
    assert [(e["field"], e["value"], e["previous"]) for e in params] == [
        ("channel.policy", "passive-hold", "hold"),  # in the panel's order
        ("channel.loss", 0.2, 0.2),
    ]
    server.act(tid, "stop")


def test_the_live_view_and_a_replay_follow_a_moving_reference(server: Server, page: Page) -> None:
    """A ``steps`` reference: the console's red dot (and its tolerance ring) is where the
    frame's q_r puts it after the jump; a finished trial's replay (its samples.csv) ends with
    the recorded last q_r."""
    steps = {"reference.motion": "steps", "reference.interval": 1.0, "reference.moves": 1}
    trial = server.create(overrides={**FAST, **steps, "sim.duration": 2.0})
    tid = trial["id"]
    console(page, server)
    select(page, tid)
    server.act(tid, "start")
    page.wait_for_function(
        "() => window.hrnExperimenter.frame && window.hrnExperimenter.frame.t > 1.2"
    )
    drawn = page.evaluate(
        "() => { const a = window.hrnExperimenter; a.dirty = true;"
        " return new Promise((ok) => requestAnimationFrame(() => requestAnimationFrame("
        " () => ok({f: a.frame, at: a.view.referenceAt}))));"
        " }"
    )
    frame = drawn["f"]
    assert frame["qr"] is not None and 0.3 - 1e-9 <= math.dist(frame["qr"], Q_R) <= 0.5 + 1e-9
    # Where the field's geometry puts the moved q_r on the live view's canvas.
    c = page.locator("#ex-dynamic").bounding_box()
    assert c is not None
    x, y = field_pixel((0.0, 0.0, c["width"], c["height"]), FIELD, MARGIN, tuple(frame["qr"]))
    assert math.dist(drawn["at"], (x, y)) < 1e-6, (drawn["at"], (x, y))
    shot = page.screenshot()
    assert near(pixel(shot, c["x"] + x, c["y"] + y), RED), pixel(shot, c["x"] + x, c["y"] + y)
    x0, y0 = field_pixel((c["x"], c["y"], c["width"], c["height"]), FIELD, MARGIN, Q_R)
    assert not near(pixel(shot, x0, y0), RED, tol=60)  # not at the start any more
    server.wait_state(tid, "finished")
    last = server.last_row(tid)
    page.reload()
    select(page, tid)
    page.wait_for_function(
        f"() => window.hrnExperimenter.frame && window.hrnExperimenter.frame.t >= {last['t']}"
    )
    replayed = page.evaluate("window.hrnExperimenter.frame.qr")
    assert tuple(replayed) == (last["qr_x"], last["qr_y"])


def test_recorded_rows_become_frames_with_q_r_and_errors_are_against_it(
    server: Server, page: Page
) -> None:
    """web/js/recorded.js in the page: rows read by column name, ``qr`` only from qr
    columns, every stride-th row and the last; the error against the frame's q_r, else the
    reference given."""
    console(page, server)
    got = page.evaluate(
        """async () => {
        const m = await import("/web/js/recorded.js");
        const summary = {scenario: {robots: {count: 1, offsets: [[0.5, 0]]}}, metrics: {s0: 2}};
        const head = "t,z_x,z_y,uh_x,uh_y,q1_x,q1_y,xi1_x,xi1_y";
        const moving = [head + ",qr_x,qr_y,S_rob,S_ch,W", "0,1,1,0,0,1,2,0,0,3,4,5,6,7",
                        "0.1,1,1,0,0,1,2,0,0,8,9,5,6,7", "0.2,1,1,0,0,1,2,0,0,10,11,5,6,7"];
        const still = [head + ",S_rob,S_ch,W", "0,1,1,0,0,1,2,0,0,5,6,7"];
        return {
            moving: m.recordedFrames(summary, moving.join("\\n"), 2),
            still: m.recordedFrames(summary, still.join("\\n"), 1),
            empty: m.recordedFrames(summary, head, 1),
            against: m.errors({z: [1, 1], q: [[1, 2]], qr: [0, 1]}, [5, 5]),
            fixed: m.errors({z: [1, 1], q: [[4, 6]]}, [1, 2]),
            none: m.errors({z: [1, 1], q: [[4, 5]]}, null),
        };
    }"""
    )
    assert [f["t"] for f in got["moving"]] == [0, 0.2, 0.2]  # rows 1, 3, then the last
    assert [f["qr"] for f in got["moving"]] == [[3, 4], [10, 11], [10, 11]]
    first = got["moving"][0]
    assert first["q"] == [[1, 2]] and first["eta"] == [[1.5, 2]] and first["z"] == [1, 1]
    assert first["energy"] == {"S_rob": 5, "S_ch": 6, "W": 7, "S0": 2}
    assert "qr" not in got["still"][0] and got["empty"] == []
    assert got["against"] == [1, math.sqrt(2)] and got["fixed"] == [1, 5]
    assert got["none"] is None
