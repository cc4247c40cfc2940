"""The console's Studies view in Chromium against a real server: the studies listed, a bad
study edit shown at its field (and a cross check at its condition), a copy saved under a new
name, enrolling a participant (the copyable link opens that session; the same participant
twice is refused at the field), the sessions of the study with their step and state, live,
starting a session's waiting trial, and abandoning one."""

from __future__ import annotations

from typing import Any

from playwright.sync_api import Page

from tests.browser.conftest import Server
from tests.browser.test_session import quick_study


def studies(page: Page, server: Server) -> Page:
    """The console's Studies view, opened with the token in the link."""
    page.goto(f"{server.url}/experimenter?token={server.token}#studies")
    page.wait_for_selector('#study-list li[data-study="paper-replication"]')
    return page


def open_study(page: Page, name: str) -> None:
    page.click(f'#study-list li[data-study="{name}"] button')
    page.wait_for_function(
        "(name) => document.getElementById('study-editor-title').textContent === `Edit ${name}`",
        arg=name,
    )


def test_the_tabs_switch_views_and_a_reload_keeps_studies(server: Server, page: Page) -> None:
    page.goto(f"{server.url}/experimenter?token={server.token}")
    page.wait_for_selector("#tf-scenario option[value='paper-delay']", state="attached")
    assert page.locator("#studies-view").is_hidden()
    page.click("#tab-studies")
    page.wait_for_selector('#study-list li[data-study="paper-replication"]')
    assert page.locator("#trials-view").is_hidden()
    tags = page.inner_text('#study-list li[data-study="paper-replication"] .tags')
    assert tags == "shipped"
    page.reload()
    page.wait_for_selector('#study-list li[data-study="paper-replication"]')
    assert page.locator("#trials-view").is_hidden()
    page.click("#tab-trials")
    assert page.locator("#studies-view").is_hidden() and page.locator("#trials-view").is_visible()


def test_a_bad_study_edit_shows_the_error_at_its_field(server: Server, page: Page) -> None:
    studies(page, server)
    open_study(page, "paper-replication")
    page.click("#study-editor summary:text-is('[design]')")
    page.fill("#st-design-order", "zigzag")
    page.click("#study-validate")
    error = page.locator("#st-design-order-error")
    error.wait_for()
    assert "design.order" in error.inner_text() and '(got "zigzag")' in error.inner_text()
    assert page.get_attribute("#st-design-order", "aria-invalid") == "true"
    assert page.locator("#st-conditions-error").is_hidden()  # only the bad field
    # A condition naming a scenario that does not exist: at the conditions.
    page.fill("#st-design-order", "latin-square")
    conditions = page.input_value("#st-conditions").replace('"paper-delay"', '"no-such"')
    page.fill("#st-conditions", conditions)
    page.click("#study-validate")
    page.locator("#st-conditions-error").wait_for()
    assert "conditions[1].scenario" in page.inner_text("#st-conditions-error")
    assert page.locator("#st-design-order-error").is_hidden()
    # JSON that does not parse is refused before it is sent, at its field.
    page.fill("#st-questionnaires", "[{")
    page.click("#study-validate")
    assert "expected" in page.inner_text("#st-questionnaires-error")
    page.fill("#st-questionnaires", '[{"after": "trial", "nasa_tlx": true}]')
    # A shipped study is read-only: saving under its name says so at the name.
    page.fill("#st-conditions", conditions.replace('"no-such"', '"paper-delay"'))
    page.click("#study-save")
    page.wait_for_selector("#st-name-error:not([hidden])")
    assert "read-only" in page.inner_text("#st-name-error")
    # The instructions are pages separated by a line ---: a third one added.
    pages = page.input_value("#st-instructions")
    assert pages.count("\n---\n") == 1 and pages.startswith("## The task")
    page.fill("#st-instructions", pages + "\n\n---\n\n## Ready?\n\nPress *Begin*.")
    # Under a new name it saves, and the list has it as yours.
    page.fill("#st-name", "my-replication")
    page.click("#study-save")
    page.wait_for_selector('#study-list li[data-study="my-replication"]')
    assert page.inner_text('#study-list li[data-study="my-replication"] .tags') == "yours"
    got = server.http.get("/api/studies/my-replication").json()
    assert got["read_only"] is False
    assert [c["scenario"] for c in got["study"]["conditions"]] == ["paper-no-delay", "paper-delay"]
    instructions = got["study"]["instructions"]
    assert len(instructions) == 3 and instructions[0].startswith("## The task")
    assert instructions[2] == "## Ready?\n\nPress *Begin*."


def session_row(page: Page, sid: str, column: int) -> str:
    text: str = page.inner_text(f'#session-rows tr[data-session="{sid}"] td:nth-child({column})')
    return text


def test_enrol_copy_the_link_follow_the_sessions_and_abandon_one(
    server: Server, page: Page
) -> None:
    r = server.http.post("/api/studies", json=quick_study("console-quick"))
    assert r.status_code == 201, r.text
    studies(page, server)
    open_study(page, "console-quick")
    page.fill("#enrol-participant", "c01")
    page.click("#enrol-submit")
    page.wait_for_selector("#enrol-link:not([hidden])")
    url = page.input_value("#enrol-url")
    assert "?session=" in url and "&token=" in url
    assert "c01" in page.inner_text("#enrol-order")
    page.click("#enrol-copy")
    page.wait_for_function("() => document.getElementById('enrol-copied').textContent !== ''")
    # The link is the session's: its token opens it.
    sid = url.split("session=")[1].split("&")[0]
    token = url.split("token=")[1]
    view: dict[str, Any] = server.http.get(
        f"/api/sessions/{sid}", headers={"Authorization": f"Bearer {token}"}
    ).json()
    assert view["participant"] == "c01" and view["state"] == "active"
    # The same participant again: refused, at the field, naming the session.
    page.fill("#enrol-participant", "c01")
    page.click("#enrol-submit")
    page.wait_for_selector("#enrol-error:not([hidden])")
    assert sid in page.inner_text("#enrol-error")
    assert page.get_attribute("#enrol-participant", "aria-invalid") == "true"
    # The sessions table follows the session live: consent, then instructions.
    page.wait_for_selector(f'#session-rows tr[data-session="{sid}"]')
    assert session_row(page, sid, 2) == "c01"
    # Its order row counts in the balance line (the row as the server assigned it).
    row = server.http.get("/api/sessions", params={"study": "console-quick"}).json()[0]["row"]
    assert f"row {row + 1}: " in page.inner_text("#session-balance")
    assert page.inner_text("#session-balance").endswith(": 1 session")
    assert session_row(page, sid, 4) == "active"
    assert session_row(page, sid, 5).startswith("0: consent")
    r = server.http.post(f"/api/sessions/{sid}/steps/0", json={"accept": True})
    assert r.status_code == 200, r.text
    page.wait_for_function(
        "(sid) => document.querySelector(`#session-rows tr[data-session='${sid}'] td:nth-child(5)`)"
        ".textContent.startsWith('1: instructions')",
        arg=sid,
    )
    # On a trial step, the row shows the trial waiting, and "Start trial" starts it for the
    # participant; when it has run, the session has moved on by itself.
    r = server.http.post(f"/api/sessions/{sid}/steps/1", json={})
    assert r.status_code == 200, r.text
    start = page.locator(f'#session-rows tr[data-session="{sid}"] [data-action="start"]')
    start.wait_for(state="visible")
    assert "2: practice (created)" in session_row(page, sid, 5)
    trial = page.get_attribute(f'#session-rows tr[data-session="{sid}"]', "data-trial")
    assert trial is not None
    start.click()
    server.wait_state(trial, "finished", timeout=30)
    page.wait_for_function(
        "(sid) => document.querySelector(`#session-rows tr[data-session='${sid}'] td:nth-child(5)`)"
        ".textContent.startsWith('3: questionnaire')",
        arg=sid,
    )
    assert start.is_hidden()
    # Abandoning it (after the confirmation) stops it counting.
    page.once("dialog", lambda d: d.accept())
    page.click(f'#session-rows tr[data-session="{sid}"] [data-action="abandon"]')
    page.wait_for_function(
        "(sid) => document.querySelector(`#session-rows tr[data-session='${sid}'] td:nth-child(4)`)"
        ".textContent === 'abandoned'",
        arg=sid,
    )
    assert server.http.get(f"/api/sessions/{sid}").json()["state"] == "abandoned"
    assert page.inner_text("#session-balance") == ""  # an abandoned session stops counting
    abandon = page.locator(f'#session-rows tr[data-session="{sid}"] [data-action="abandon"]')
    assert abandon.is_disabled()
    # The state filter shows only the sessions in that state.
    page.select_option("#session-filter", "active")
    page.wait_for_selector(f'#session-rows tr[data-session="{sid}"]', state="detached")
