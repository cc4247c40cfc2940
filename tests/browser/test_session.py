"""A participant's whole session in Chromium against a real ``hrn serve``: the issue's "Done
when" walk of ``paper-replication`` (with short kinematic trials), reloads mid-trial and
mid-questionnaire, a server killed and started again mid-trial (the interrupted trial offered
and repeated), every trial driven with the mouse, then the experimenter's trials.csv and
report; declining consent (the consent's markup stays text); the weighted TLX's pairwise
comparisons and a study's own items, answers refused by the page or the server shown at their
item; a wrong link and a session the experimenter abandoned."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import subprocess
import sys
import time
import tomllib
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page

from tests.browser.conftest import TOKEN, Server, _free_port

STUDIES = Path(__file__).resolve().parents[2] / "studies"
#: Trials that take seconds: kinematic, strong coupling, a fast operator limit, 4 s long.
QUICK = {
    "sim.plant": "kinematic",
    "sim.duration": 4.0,
    "graph.a": 2.0,
    "graph.b": 1.0,
    "operator.vmax": 0.5,
}
TLX = ("mental", "physical", "temporal", "performance", "effort", "frustration")


def quick_study(name: str, **changes: Any) -> dict[str, Any]:
    """The shipped paper-replication with every trial (practice too) short, renamed."""
    doc = tomllib.loads((STUDIES / "paper-replication.toml").read_text(encoding="utf-8"))
    doc["name"] = name
    for c in doc["conditions"]:
        c["overrides"] = {**c.get("overrides", {}), **QUICK}
    practice = doc["design"]["practice"]
    if isinstance(practice, dict):
        practice["overrides"] = {**practice.get("overrides", {}), **QUICK}
    doc.update(changes)
    return doc


class Restartable:
    """``hrn serve`` on a fixed port and database, that can be killed and started again
    (the repository's web pages, scenarios and studies, as a user runs it)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def start(self) -> None:
        env = {**os.environ, "HRN_TOKEN": TOKEN}
        for key in ("HRN_WEB", "HRN_SHIPPED", "HRN_STUDIES"):
            env.pop(key, None)
        self.starts += 1
        log = (self.tmp / f"serve-{self.starts}.log").open("wb")
        self.proc = subprocess.Popen(
            [
                sys.executable, "-m", "server", "serve", "--host", "127.0.0.1",
                "--port", str(self.port), "--db", str(self.tmp / "hrn.db"),
                "--scenarios", str(self.tmp / "user"), "--studies", str(self.tmp / "studies"),
                "--log-level", "warning",
            ],
            env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        log.close()
        end = time.monotonic() + 30
        while True:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{self.base}/openapi.json", timeout=1).status_code == 200:
                    return
            if self.proc.poll() is not None or time.monotonic() > end:
                text = (self.tmp / f"serve-{self.starts}.log").read_text(errors="replace")
                raise RuntimeError(f"hrn serve did not start:\n{text}")
            time.sleep(0.05)

    def kill(self) -> None:
        """SIGKILL: the server dies mid-trial, no shutdown code runs."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def restartable(tmp_path: Path) -> Iterator[tuple[Restartable, httpx.Client]]:
    srv = Restartable(tmp_path)
    srv.start()
    try:
        with httpx.Client(
            base_url=srv.base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30
        ) as http:
            yield srv, http
    finally:
        srv.stop()


# -- driving the page, as a participant does: with the mouse ----------------------------------


def step_of(page: Page) -> tuple[str, int]:
    """The step on screen: its kind and index (the page marks them on <body>)."""
    kind, index = page.evaluate("[document.body.dataset.step, document.body.dataset.index]")
    return kind, int(index) if index else -1


def wait_step(page: Page, kind: str, timeout: float = 30_000) -> int:
    page.wait_for_function(
        "(kind) => document.body.dataset.step === kind", arg=kind, timeout=timeout
    )
    return step_of(page)[1]


def wait_past(page: Page, index: int, timeout: float = 30_000) -> tuple[str, int]:
    """Wait until the page shows a step after ``index``; returns it."""
    page.wait_for_function(
        "(i) => Number(document.body.dataset.index) > i"
        " || document.body.dataset.step === 'finished'",
        arg=index,
        timeout=timeout,
    )
    return step_of(page)


def accept_and_read(page: Page) -> None:
    wait_step(page, "consent")
    page.click("#consent-accept")
    wait_step(page, "instructions")
    while page.inner_text("#instructions-next") == "Next":
        page.click("#instructions-next")
    page.click("#instructions-next")  # "Begin"


def ready(page: Page) -> str:
    """Press "I'm ready" once the trial's socket is up; returns the trial id."""
    page.wait_for_selector("#ready:not([disabled])", timeout=20_000)
    page.click("#ready")
    page.wait_for_function("() => window.hrnParticipant.state === 'running'")
    trial: str = page.evaluate("window.hrnParticipant.trial")
    return trial


def press_and_drag(page: Page) -> None:
    """Press on the field and drag toward q_r (down and left of the start)."""
    page.mouse.move(640, 400)
    page.mouse.down()
    page.mouse.move(560, 450, steps=5)


def drive_to_end(page: Page, kind: str) -> None:
    """Hold the drag until the session has moved past this trial step."""
    press_and_drag(page)
    page.wait_for_function(
        "(kind) => document.body.dataset.step !== kind", arg=kind, timeout=30_000
    )
    page.mouse.up()


def set_slider(page: Page, item: str, value: int) -> None:
    """Click a TLX scale where ``value`` lies (the thumb's centre runs 9 px in from each end)."""
    slider = page.locator(f'fieldset[data-item="{item}"] input[type="range"]')
    slider.scroll_into_view_if_needed()
    box = slider.bounding_box()
    assert box is not None
    x = box["x"] + 9 + (box["width"] - 18) * value / 100
    page.mouse.click(x, box["y"] + box["height"] / 2)
    shown = page.inner_text(f'fieldset[data-item="{item}"] output')
    assert shown == str(value), (item, value, shown)


def rate(page: Page, values: dict[str, int]) -> None:
    for item, v in values.items():
        set_slider(page, item, v)


def csv_rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def driven_by_mouse(http: httpx.Client, trial: str) -> float:
    """The largest |u_h| a trial recorded (m/s): nonzero only if the participant steered."""
    r = http.get(f"/api/trials/{trial}/samples.csv")
    assert r.status_code == 200, r.text
    rows = csv_rows(r.text)
    return max(abs(float(x["uh_x"])) + abs(float(x["uh_y"])) for x in rows)


# -- the tests --------------------------------------------------------------------------------


def test_a_whole_session_with_reloads_a_restart_and_the_experimenters_data(
    restartable: tuple[Restartable, httpx.Client], page: Page
) -> None:
    srv, http = restartable
    r = http.post("/api/studies", json=quick_study("paper-replication-quick"))
    assert r.status_code == 201, r.text
    r = http.post("/api/studies/paper-replication-quick/sessions", json={"participant": "p01"})
    assert r.status_code == 201, r.text
    enrolled = r.json()
    sid = enrolled["id"]
    page.goto(enrolled["session_url"])
    accept_and_read(page)

    # The practice trial, driven with the mouse to its end.
    wait_step(page, "practice")
    assert page.inner_text("#trial-progress") == "Practice trial"
    practice = ready(page)
    drive_to_end(page, "practice")

    # Its TLX: half filled, then a reload lands on the same questionnaire (nothing was sent).
    at = wait_step(page, "questionnaire")
    rate(page, {"mental": 30, "physical": 10, "temporal": 55})
    page.screenshot(path=str(srv.tmp / "tlx-half.png"))
    page.reload()
    assert wait_step(page, "questionnaire") == at
    assert page.inner_text('fieldset[data-item="mental"] output') == "not set"
    page.click("#questionnaire-submit")  # nothing set: every scale says so, nothing is sent
    assert page.locator(".q-item.invalid").count() == 6
    assert http.get(f"/api/sessions/{sid}").json()["current"]["index"] == at
    answers = {
        "practice": dict(zip(TLX, (30, 10, 55, 20, 40, 15), strict=True)),
        "first": dict(zip(TLX, (60, 5, 45, 35, 65, 25), strict=True)),
        "second": dict(zip(TLX, (80, 15, 70, 50, 85, 60), strict=True)),
    }
    rate(page, answers["practice"])
    page.click("#questionnaire-submit")

    # Trial 1 of 2: a reload mid-trial lands on the same trial, which goes on.
    at = wait_step(page, "trial")
    assert page.inner_text("#trial-progress") == "Trial 1 of 2"
    first = ready(page)
    press_and_drag(page)
    time.sleep(0.8)
    page.mouse.up()
    page.reload()
    assert wait_step(page, "trial") == at
    page.wait_for_function("() => window.hrnParticipant.state === 'running'")
    page.screenshot(path=str(srv.tmp / "after-reload.png"))
    assert page.evaluate("window.hrnParticipant.trial") == first
    assert "rejoin" in [e["kind"] for e in http.get(f"/api/trials/{first}/events").json()]
    drive_to_end(page, "trial")
    wait_step(page, "questionnaire")
    rate(page, answers["first"])
    page.click("#questionnaire-submit")

    # Trial 2 of 2: the server dies mid-trial and starts again on the same database; the
    # session offers the interrupted trial again, and it is repeated.
    at = wait_step(page, "trial")
    assert page.inner_text("#trial-progress") == "Trial 2 of 2"
    second = ready(page)
    press_and_drag(page)
    time.sleep(0.8)
    page.mouse.up()
    srv.kill()
    page.wait_for_selector("#session-banner", state="visible", timeout=15_000)
    page.screenshot(path=str(srv.tmp / "server-away.png"))
    srv.start()
    page.wait_for_selector("#trial-repeat", timeout=20_000)
    assert step_of(page) == ("trial", at)
    page.screenshot(path=str(srv.tmp / "interrupted.png"))
    assert http.get(f"/api/trials/{second}").json()["state"] == "interrupted"
    page.click("#trial-repeat")
    assert wait_step(page, "trial") == at
    repeat = ready(page)
    assert repeat != second
    drive_to_end(page, "trial")
    wait_step(page, "questionnaire")
    rate(page, answers["second"])
    page.click("#questionnaire-submit")
    wait_step(page, "finished")
    assert page.inner_text("#step-title") == "Thank you"
    view = http.get(f"/api/sessions/{sid}").json()
    assert view["state"] == "finished"

    # Every trial was steered with the mouse (u_h is the drag's, nonzero).
    for trial in (practice, first, second, repeat):
        assert driven_by_mouse(http, trial) > 0.05, trial

    # The experimenter downloads trials.csv and the report from the console's Studies view.
    page.goto(f"{srv.base}/experimenter?token={TOKEN}#studies")
    page.click('#study-list li[data-study="paper-replication-quick"] button')
    page.wait_for_selector(f'#session-rows tr[data-session="{sid}"]')
    assert page.inner_text(f'#session-rows tr[data-session="{sid}"] td:nth-child(4)') == "finished"
    with page.expect_download() as got:
        page.click('#study-downloads [data-download="trials.csv"]')
    rows = csv_rows(Path(got.value.path()).read_text(encoding="utf-8"))
    by_trial = {row["trial"]: row for row in rows}
    assert list(by_trial) == [practice, first, second, repeat], rows
    assert [by_trial[t]["state"] for t in by_trial] == [
        "finished", "finished", "interrupted", "finished"
    ]  # fmt: skip
    assert [by_trial[t]["practice"] for t in by_trial] == ["true", "false", "false", "false"]
    assert by_trial[repeat]["repeat_of"] == second
    assert by_trial[first]["condition"] == enrolled["order"][0]
    assert by_trial[repeat]["condition"] == enrolled["order"][1]
    for trial, said in ((practice, "practice"), (first, "first"), (repeat, "second")):
        got_tlx = {k: float(by_trial[trial][f"tlx_{k}"]) for k in TLX}
        assert got_tlx == {k: float(v) for k, v in answers[said].items()}, trial
        raw = sum(answers[said].values()) / 6
        assert float(by_trial[trial]["tlx_raw"]) == pytest.approx(raw, abs=1e-9)
    with page.expect_download(timeout=90_000) as got:  # the report draws its figures
        page.click('#study-downloads [data-download="report"]')
    report = Path(got.value.path()).read_text(encoding="utf-8")
    assert report.lstrip().lower().startswith("<!doctype html")
    assert 'id="report-data"' in report


def test_declining_ends_the_session_and_records_nothing(server: Server, page: Page) -> None:
    # The consent is Markdown, shown as text: markup in it never becomes elements.
    consent = (
        "## Before you start\n\nYou will **steer** robots.\n\n- one\n- two\n\n"
        '<img src=x onerror="window.pwned = 1"> <script>window.pwned = 2</script>'
    )
    r = server.http.post("/api/studies", json=quick_study("decline-quick", consent=consent))
    assert r.status_code == 201, r.text
    enrolled = server.http.post(
        "/api/studies/decline-quick/sessions", json={"participant": "p-declines"}
    ).json()
    page.goto(enrolled["session_url"])
    wait_step(page, "consent")
    body = page.locator("#session-body .markdown")
    assert body.locator("h3").inner_text() == "Before you start"  # under the page's h1
    assert body.locator("strong").inner_text() == "steer"
    assert body.locator("li").all_inner_texts() == ["one", "two"]
    assert body.locator("img, script").count() == 0
    assert "<img src=x" in body.inner_text()
    assert page.evaluate("window.pwned === undefined")
    page.click("#consent-decline")
    wait_step(page, "declined")
    assert page.inner_text("#step-title") == "You declined"
    page.reload()
    wait_step(page, "declined")  # and it stays so
    view = server.http.get(f"/api/sessions/{enrolled['id']}").json()
    assert view["state"] == "declined"
    trials = server.http.get("/api/trials").json()
    assert not [t for t in trials if t.get("participant") == "p-declines"]


def test_weighted_tlx_pairs_and_a_studys_own_items(
    server: Server, page: Page, tmp_path: Path
) -> None:
    doc = quick_study(
        "items-quick",
        instructions=[],
        conditions=[{"name": "only", "scenario": "paper-no-delay", "overrides": QUICK}],
        design={"order": "fixed", "seed": 1},
        questionnaires=[
            {"name": "tlx", "after": "trial", "nasa_tlx": True, "weighted": True},
            {
                "name": "end",
                "after": "study",
                "items": [
                    {"kind": "likert", "name": "fun", "label": "It was fun", "points": 5},
                    {"kind": "text", "name": "remarks", "label": "Anything to add?"},
                ],
            },
        ],
    )
    r = server.http.post("/api/studies", json=doc)
    assert r.status_code == 201, r.text
    r = server.http.post("/api/studies/items-quick/sessions", json={"participant": "p-items"})
    assert r.status_code == 201, r.text
    enrolled = r.json()
    sid = enrolled["id"]
    page.goto(enrolled["session_url"])
    wait_step(page, "consent")
    page.click("#consent-accept")
    wait_step(page, "trial")
    assert page.inner_text("#trial-progress") == "Trial 1 of 1"
    ready(page)
    drive_to_end(page, "trial")
    wait_step(page, "questionnaire")
    # Every TLX scale has its official definition.
    for item in TLX:
        assert page.locator(f'fieldset[data-item="{item}"] .definition').inner_text()
    perf = page.locator('fieldset[data-item="performance"] .anchors').inner_text()
    assert perf.split() == ["Good", "Poor"]
    rate(page, dict.fromkeys(TLX, 50))
    at = step_of(page)[1]
    page.click("#questionnaire-submit")

    # The study's own items: a likert left unanswered is named at its item, not sent.
    assert wait_past(page, at)[0] == "questionnaire"
    page.fill('fieldset[data-item="remarks"] textarea', "steady")
    page.click("#questionnaire-submit")
    assert page.locator('fieldset[data-item="fun"].invalid').count() == 1
    at = step_of(page)[1]
    assert server.http.get(f"/api/sessions/{sid}").json()["current"]["index"] == at
    page.click('fieldset[data-item="fun"] label:nth-child(4)')
    # A text over the server's limit: its 422 is shown at the item, and the step stays.
    page.fill('fieldset[data-item="remarks"] textarea', "x" * 10_001)
    page.click("#questionnaire-submit")
    page.wait_for_selector('fieldset[data-item="remarks"].invalid')
    message = page.inner_text('fieldset[data-item="remarks"] .item-error')
    assert "10000" in message.replace(",", "") or "10 000" in message, message
    assert page.locator('fieldset[data-item="fun"].invalid').count() == 0
    assert server.http.get(f"/api/sessions/{sid}").json()["current"]["index"] == at
    page.fill('fieldset[data-item="remarks"] textarea', "steady")
    page.screenshot(path=str(tmp_path / "items.png"))
    page.click("#questionnaire-submit")

    # The 15 pairwise comparisons: two buttons each; the first of one pair, the second of
    # the next, and one changed mind (the last click counts).
    assert wait_past(page, at)[0] == "questionnaire"
    pairs = page.locator(".q-pair")
    assert pairs.count() == 15
    chosen: dict[str, str] = {}
    for i in range(15):
        box = pairs.nth(i)
        name = box.get_attribute("data-item")
        buttons = box.locator("button")
        if i == 0:
            buttons.nth(1).click()  # then changed to the first
        button = buttons.nth(i % 2)
        option = button.get_attribute("data-option")
        assert name is not None and option is not None
        chosen[name] = option
        button.click()
        assert button.get_attribute("aria-checked") == "true"
        assert buttons.nth(1 - i % 2).get_attribute("aria-checked") == "false"
    page.screenshot(path=str(tmp_path / "pairs.png"))
    page.click("#questionnaire-submit")
    wait_step(page, "finished")
    assert set(chosen) == {f"{a}-{b}" for i, a in enumerate(TLX) for b in TLX[i + 1 :]}
    assert [chosen[p] for p in ("mental-physical", "mental-temporal")] == ["mental", "temporal"]

    # What the page sent is what the dataset holds.
    r = server.http.get("/api/studies/items-quick/dataset.zip")
    assert r.status_code == 200, r.text
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        stored = csv_rows(z.read("answers.csv").decode("utf-8"))
    said = {row["item"]: row["value"] for row in stored if row["session"] == sid}
    assert said == {**dict.fromkeys(TLX, "50"), "fun": "4", "remarks": "steady", **chosen}


def test_a_wrong_link_and_an_abandoned_session_say_so(server: Server, page: Page) -> None:
    r = server.http.post("/api/studies", json=quick_study("abandon-quick"))
    assert r.status_code == 201, r.text
    enrolled = server.http.post(
        "/api/studies/abandon-quick/sessions", json={"participant": "p-abandoned"}
    ).json()
    page.goto(enrolled["session_url"].replace("token=", "token=wrong"))
    page.wait_for_selector("#step-title")
    assert page.inner_text("#step-title") == "This link does not open a session"
    page.goto(enrolled["session_url"])
    wait_step(page, "consent")
    page.click("#consent-accept")
    wait_step(page, "instructions")
    r = server.http.post(f"/api/sessions/{enrolled['id']}/abandon")
    assert r.status_code == 200, r.text
    wait_step(page, "abandoned")  # the page's next look at the session
    assert page.inner_text("#step-title") == "This session has ended"
