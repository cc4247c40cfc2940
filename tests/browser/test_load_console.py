"""The load in the experimenter console (web/js/load.js) in Chromium, against a real
``hrn serve --max-trials 2``: the badge counts the trials holding a place, the warning comes
at the server's ``warn_at`` and says the limit is reached at 2, a start refused with 503 is
shown at the trial, and a place freed is seen."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Page

from tests.browser.conftest import FAST, TOKEN, Server, _free_port

LIMIT = 2


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """``hrn serve --max-trials 2`` as a subprocess (the repository's web pages and
    scenarios, a tmp database)."""
    tmp = tmp_path_factory.mktemp("small")
    port = _free_port()
    env = {**os.environ, "HRN_TOKEN": TOKEN}
    env.pop("HRN_WEB", None)
    env.pop("HRN_SHIPPED", None)
    log = (tmp / "serve.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "server", "serve", "--port", str(port),
            "--db", str(tmp / "hrn.db"), "--scenarios", str(tmp / "user"),
            "--studies", str(tmp / "studies"), "--log-level", "warning",
            "--max-trials", str(LIMIT),
        ],
        env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 60
        while True:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{url}/openapi.json", timeout=1).status_code == 200:
                    break
            assert proc.poll() is None and time.monotonic() < end, (tmp / "serve.log").read_text()
            time.sleep(0.05)
        with httpx.Client(
            base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30
        ) as http:
            yield Server(url, Path(tmp), http, token=TOKEN)
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()


def _badge(page: Page, text: str) -> None:
    page.wait_for_function(
        "t => document.getElementById('load').textContent === t", arg=text, timeout=10_000
    )


def test_the_console_shows_the_load_and_warns_before_the_limit(small: Server, page: Page) -> None:
    body = {"operator": "proportional", "overrides": {**FAST, "sim.duration": 600}}
    a, b, c = (small.create(**body)["id"] for _ in range(3))
    page.goto(f"{small.url}/experimenter?token={small.token}")
    _badge(page, f"Load 0 / {LIMIT}")
    badge = page.locator("#load")
    assert badge.get_attribute("data-level") == "ok"
    assert "the limit is 2 (--max-trials)" in (badge.get_attribute("title") or "")
    assert page.locator("#load-warning").is_hidden()

    small.act(a, "start")  # 1 of 2: warn_at = max(1, floor(0.8 * 2)) = 1
    _badge(page, f"Load 1 / {LIMIT}")
    assert badge.get_attribute("data-level") == "high"
    warning = page.locator("#load-warning")
    warning.wait_for(state="visible")
    assert warning.inner_text() == (
        "High load: 1 of 2 trials are running or paused; 1 more can start (the limit is "
        "--max-trials)."
    )

    small.act(b, "start")
    _badge(page, f"Load 2 / {LIMIT}")
    assert badge.get_attribute("data-level") == "full"
    page.wait_for_function(
        "() => document.getElementById('load-warning').textContent.startsWith('At capacity')"
    )
    assert "Starting another is refused (503) until one ends." in warning.inner_text()
    page.screenshot(path=str(small.tmp / "load-full.png"))

    # Starting the third from the console: the server's 503 is shown at the trial.
    page.wait_for_selector(f"tr[data-trial='{c}'] button")
    page.click(f"tr[data-trial='{c}'] button")
    page.wait_for_function(f"() => window.hrnExperimenter.selected === '{c}'")
    page.click("#act-start")
    page.wait_for_selector("#trial-error:not([hidden])")
    said = page.inner_text("#trial-error")
    assert "503" in said and "the server is at capacity: 2 trials running or paused" in said
    assert small.trial(c)["state"] == "created"
    assert [small.trial(t)["state"] for t in (a, b)] == ["running", "running"]

    small.act(a, "stop")  # a place is free again
    _badge(page, f"Load 1 / {LIMIT}")
    for t in (b, c):
        small.act(t, "stop")
    _badge(page, f"Load 0 / {LIMIT}")
    assert page.locator("#load-warning").is_hidden()
