"""The trial registry (server/registry.py): created trials that nobody uses leave memory and
stay in the database (issue 8, item 11), against a real ``hrn serve``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from server.registry import IDLE_EVICT, idle_evict_from_env
from tests.servers import Live, Process, process_server, recv

#: The server's eviction time in these tests (s).
EVICT = 1.5


def test_the_eviction_time_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HRN_IDLE_EVICT", raising=False)
    assert idle_evict_from_env() == IDLE_EVICT == 600.0
    monkeypatch.setenv("HRN_IDLE_EVICT", "2.5")
    assert idle_evict_from_env() == 2.5
    for bad in ("soon", "-1", "inf", "nan"):
        monkeypatch.setenv("HRN_IDLE_EVICT", bad)
        with pytest.raises(ValueError, match=r"HRN_IDLE_EVICT=.*expected a number of seconds"):
            idle_evict_from_env()


@pytest.fixture
def served(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[Live, Process]]:
    monkeypatch.setenv("HRN_IDLE_EVICT", str(EVICT))
    with process_server(tmp_path) as both:
        yield both


def in_memory(live: Live) -> dict[str, bool]:
    """Which trials the server holds in memory: the list shows a live trial's parameters
    (and never revives one), a stored one's as null."""
    listed: list[dict[str, Any]] = live.http.get("/api/trials").json()
    return {t["id"]: t["params"] is not None for t in listed}


def wait_until(what: Any, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not what():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.05)


def test_created_trials_nobody_uses_are_evicted_and_revived_on_demand(
    served: tuple[Live, Process],
) -> None:
    live, proc = served
    watched = live.create(participant="watched")
    started = live.create(operator="proportional:gain=1.0")
    live.act(started["id"], "start")
    idle = [live.create(participant=f"p{i}")["id"] for i in range(10)]
    assert in_memory(live)[idle[-1]]
    t0 = time.monotonic()
    with live.ws(watched, role="observer") as ws:
        recv(ws, "hello")
        wait_until(lambda: not any(in_memory(live)[i] for i in idle))
        evicted_after = time.monotonic() - t0
        held = in_memory(live)
        # A trial with a client, and a started one, stay.
        assert held[watched["id"]] and held[started["id"]], held
    print(f"{len(idle)} idle trials evicted {evicted_after:.2f} s after creation")
    # Evicted, not lost: still created in the database, and revived by a read ...
    view = live.trial(idle[0])
    assert view["state"] == "created" and view["params"] is not None
    assert in_memory(live)[idle[0]]
    # ... or by a start, and then it runs to its end like any trial.
    wait_until(lambda: not in_memory(live)[idle[1]])
    live.act(idle[1], "start")
    with live.ws({"id": idle[1]}, role="observer") as ws:
        recv(ws, "hello")
        recv(ws, "frame")
    done = live.wait_state(idle[1], "finished")
    assert done["ticks"] == round(done["duration"] / done["dt"])
    kinds = [e["kind"] for e in live.events(idle[1])]
    assert kinds[:2] == ["created", "start"] and kinds[-1] == "finish", kinds
    # The trial the observer left is evicted in its turn; the started one is not.
    wait_until(lambda: not in_memory(live)[watched["id"]])
    assert live.trial(started["id"])["state"] in ("running", "finished")
    assert "Traceback" not in proc.output()
