"""Browser tests: a real ``hrn serve`` subprocess and Debian's Chromium driven by Playwright.

The server runs on 127.0.0.1 with a free port, a fresh SQLite database, tmp folders for user
scenarios and studies and a known experimenter token; it serves the repository's ``web/`` and
shipped scenarios and studies, exactly as a user runs it. Chromium is ``/usr/bin/chromium``
(``scripts/test`` installs it when missing), headless, with the flags that keep it off the
network. These tests never skip: without Chromium they fail and say how to install it.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, BrowserContext, Page, Playwright, sync_playwright

from tests.servers import Live

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TOKEN = "browser-test-token"
VIEWPORT = {"width": 1280, "height": 800}
#: Trials that move visibly in a second: kinematic, strong coupling, a fast operator limit.
FAST = {
    "sim.plant": "kinematic",
    "sim.duration": 120,
    "graph.a": 2.0,
    "graph.b": 1.0,
    "operator.vmax": 0.5,
}


@dataclass
class Server(Live):
    """A running ``hrn serve`` (see ``tests.servers.Live``) with its experimenter token."""

    token: str = ""

    @property
    def url(self) -> str:
        return self.base

    def create(self, scenario: Any = "paper-delay", **body: Any) -> dict[str, Any]:
        """A new trial (POST /api/trials); overrides default to FAST."""
        body.setdefault("overrides", dict(FAST))
        return super().create(scenario, **body)

    def last_row(self, trial: str, after: float | None = None) -> dict[str, float]:
        """The newest stored sample of a trial, by column name (GET samples.csv); with
        ``after``, the first time the newest one is at least ``after`` s of trial time (the
        server stores samples in batches, a fraction of a second behind)."""
        end = time.monotonic() + 10
        while True:
            r = self.http.get(f"/api/trials/{trial}/samples.csv")
            assert r.status_code == 200, r.text
            lines = r.text.strip().splitlines()
            if len(lines) > 1:
                row = dict(zip(lines[0].split(","), map(float, lines[-1].split(",")), strict=True))
                if after is None or row["t"] >= after:
                    return row
            assert time.monotonic() < end, f"trial {trial}: no sample at t >= {after} yet"
            time.sleep(0.05)

    def rows(self, trial: str, t0: float, t1: float) -> list[dict[str, float]]:
        """Every stored sample with t0 <= t <= t1 (waits until t1 is stored)."""
        self.last_row(trial, after=t1)
        text = self.http.get(f"/api/trials/{trial}/samples.csv").text.strip().splitlines()
        head = text[0].split(",")
        out = [dict(zip(head, map(float, line.split(",")), strict=True)) for line in text[1:]]
        return [r for r in out if t0 <= r["t"] <= t1]

    def row_now(self, trial: str, lag: float = 0.05) -> dict[str, float]:
        """The sample of a moment from now: what the trial does after what just happened."""
        return self.last_row(trial, after=self.trial(trial)["t"] + lag)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.fixture(scope="package")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """``hrn serve`` as a subprocess on a free port, with a tmp database and HRN_TOKEN."""
    tmp = tmp_path_factory.mktemp("serve")
    port = _free_port()
    env = {**os.environ, "HRN_TOKEN": TOKEN}
    env.pop("HRN_WEB", None)
    env.pop("HRN_SHIPPED", None)
    log = (tmp / "serve.log").open("wb")
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "server", "serve", "--host", "127.0.0.1", "--port", str(port),
            "--db", str(tmp / "hrn.db"), "--scenarios", str(tmp / "user"),
            "--studies", str(tmp / "studies"), "--log-level", "warning",
        ],
        env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 30
        while True:
            with contextlib.suppress(httpx.TransportError):
                if httpx.get(f"{url}/openapi.json", timeout=1).status_code == 200:
                    break
            if proc.poll() is not None or time.monotonic() > end:
                log.flush()
                raise RuntimeError(
                    f"hrn serve did not start:\n{(tmp / 'serve.log').read_text(errors='replace')}"
                )
            time.sleep(0.05)
        with httpx.Client(
            base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30
        ) as http:
            yield Server(url, tmp, http, token=TOKEN)
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        log.close()


# Package scope, not session: Playwright's sync API keeps an event loop running in this
# thread while it is open, and the rest of the suite calls asyncio.run.
@pytest.fixture(scope="package")
def playwright() -> Iterator[Playwright]:
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="package")
def browser(playwright: Playwright) -> Iterator[Browser]:
    """Debian's Chromium, headless and off the network."""
    if not CHROMIUM.exists():
        pytest.fail(
            f"{CHROMIUM} is missing: the browser tests need Debian's Chromium "
            "(scripts/test installs it as root: apt-get install chromium)"
        )
    b = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def context(browser: Browser) -> Iterator[BrowserContext]:
    """A fresh browser profile (no stored token) at 1280 x 800."""
    ctx = browser.new_context(viewport=VIEWPORT)  # type: ignore[arg-type]
    ctx.set_default_timeout(10_000)
    try:
        yield ctx
    finally:
        ctx.close()


@pytest.fixture
def page(context: BrowserContext) -> Iterator[Page]:
    """A page that fails the test on any uncaught script error."""
    p = context.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    yield p
    assert not errors, f"uncaught errors in the page: {errors}"
