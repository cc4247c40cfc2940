"""The console's Sweeps view (web/js/sweeps.js) in Chromium against a real server: the tab
and a reload keep it; a bad value shown at its field; a small sweep run from the form,
followed to done in the table and the progress bar, its map drawn and redrawn for another
measure and as lines."""

from __future__ import annotations

from pathlib import Path

from playwright.sync_api import Page

from tests.browser.conftest import Server
from tests.browser.support import image

#: A small, quick sweep: 2 x 2 runs of 20 s of paper-delay, kinematic.
VALUES1 = "0.5, 1"
VALUES2 = "0.5, 2"
#: Milliseconds a sweep of the form may take at most (its child process' imports included).
SWEEP_WAIT = 240_000


def sweeps(page: Page, server: Server) -> Page:
    page.goto(f"{server.url}/experimenter?token={server.token}#sweeps")
    page.wait_for_selector("#sw-scenario option[value='paper-delay']", state="attached")
    return page


def test_the_tab_opens_the_view_and_a_reload_keeps_it(server: Server, page: Page) -> None:
    page.goto(f"{server.url}/experimenter?token={server.token}")
    page.wait_for_selector("#tf-scenario option[value='paper-delay']", state="attached")
    assert page.locator("#sweeps-view").is_hidden()
    page.click("#tab-sweeps")
    page.wait_for_selector("#sw-scenario option[value='paper-delay']", state="attached")
    assert page.locator("#trials-view").is_hidden() and page.locator("#studies-view").is_hidden()
    assert page.get_attribute("#tab-sweeps", "aria-selected") == "true"
    assert page.get_attribute("#tab-trials", "aria-selected") == "false"
    page.reload()
    page.wait_for_selector("#sw-scenario option[value='paper-delay']", state="attached")
    assert page.locator("#sweeps-view").is_visible()
    page.click("#tab-studies")
    assert page.locator("#sweeps-view").is_hidden() and page.locator("#studies-view").is_visible()
    page.click("#tab-sweeps")
    page.click("#tab-trials")
    assert page.locator("#sweeps-view").is_hidden() and page.locator("#trials-view").is_visible()


def test_a_bad_value_is_shown_at_its_field(server: Server, page: Page) -> None:
    sweeps(page, server)
    page.fill("#sw-key1", "graph.a")
    page.fill("#sw-values1", "1, -2")
    page.fill("#sw-key2", "")
    page.fill("#sw-values2", "")
    assert page.inner_text("#sw-count") == "2 runs"
    page.click("#sw-run")
    error = page.locator("#sw-values1-error")
    error.wait_for()
    assert "graph.a" in error.inner_text() and "in run 1 (graph.a = -2)" in error.inner_text()
    assert page.get_attribute("#sw-values1", "aria-invalid") == "true"
    # Checked in the page before it is sent: a duration that is not a number.
    page.fill("#sw-values1", "1")
    page.fill("#sw-duration", "soon")
    page.click("#sw-run")
    page.wait_for_selector("#sw-duration-error:not([hidden])")
    assert page.inner_text("#sw-duration-error") == "a duration in seconds, > 0"
    assert page.locator("#sw-values1-error").is_hidden()
    assert server.http.get("/api/sweeps").json() == []


def test_a_sweep_from_the_form_runs_to_its_map(server: Server, page: Page, tmp_path: Path) -> None:
    sweeps(page, server)
    page.select_option("#sw-scenario", "paper-delay")
    page.fill("#sw-key1", "channel.delay")
    page.fill("#sw-values1", VALUES1)
    page.fill("#sw-key2", "graph.a")
    page.fill("#sw-values2", VALUES2)
    page.fill("#sw-duration", "20")
    assert page.inner_text("#sw-count") == "4 runs"
    page.click("#sw-run")
    page.wait_for_selector("#sweeps-table tbody tr[aria-selected='true']")
    sweep_id = page.get_attribute("#sweeps-table tbody tr[aria-selected='true']", "data-sweep")
    assert sweep_id and page.inner_text("#sweep-id") == sweep_id
    page.wait_for_selector("#sweep-state[data-state='done']", timeout=SWEEP_WAIT)
    assert page.inner_text("#sweep-info").startswith("paper-delay: 4 of 4 runs")
    assert page.get_attribute("#sweep-progress", "value") == "4"
    row = page.locator(f"#sweeps-table tbody tr[data-sweep='{sweep_id}']")
    assert row.locator("td").nth(2).inner_text() == "channel.delay \u00d7 graph.a"
    assert row.locator("td").nth(4).inner_text() == "4/4"
    # The map: arrival_time first, across and up the two keys; then another measure.
    page.wait_for_function("() => document.getElementById('sweep-map').naturalWidth > 300")
    assert page.input_value("#map-measure") == "arrival_time"
    assert (page.input_value("#map-x"), page.input_value("#map-y")) == ("channel.delay", "graph.a")
    first = page.get_attribute("#sweep-map", "src")
    page.select_option("#map-measure", "final_max_error")
    page.wait_for_function(
        "(first) => { const i = document.getElementById('sweep-map');"
        " return i.src !== first && i.complete && i.naturalWidth > 300; }",
        arg=first,
    )
    assert page.get_attribute("#sweep-map", "alt") == (
        "map of final_max_error over channel.delay and graph.a"
    )
    shot = page.screenshot(path=str(tmp_path / "sweeps.png"))
    box = page.locator("#sweep-map").bounding_box()
    assert box is not None and box["width"] > 300
    # The map's pixels are drawn (viridis cells), not a blank image.
    crop = image(shot)[round(box["y"]) : round(box["y"] + box["height"]), round(box["x"]) :]
    assert len({tuple(p) for p in crop.reshape(-1, 3)[::7]}) > 50
    # Lines when "Up" is none.
    page.select_option("#map-y", "")
    page.wait_for_function(
        "() => document.getElementById('sweep-map').alt === "
        "'map of final_max_error over channel.delay'"
    )
    assert page.locator("#map-error").is_hidden()
    got = server.http.get(f"/api/sweeps/{sweep_id}/results.csv")
    assert got.status_code == 200 and len(got.text.splitlines()) == 5
