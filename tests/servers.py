"""Real servers for the live-server tests: uvicorn on 127.0.0.1 and a free port, either in a
thread of the test process or as a ``python -m server serve`` subprocess, with a real SQLite
file in a tmp dir, and small helpers for REST and websocket clients."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import orjson
import uvicorn
from websockets.sync.client import ClientConnection, connect

from server.api.app import create_app
from server.api.deps import Settings
from server.api.readahead import ReadAhead

TOKEN = "test-experimenter-token"

#: A scenario that runs in seconds: kinematic, strong coupling, q_r close to the start.
FAST: dict[str, Any] = {
    "name": "fast",
    "description": "kinematic ring, a = 2, b = 1, q_r 0.36 m from the start",
    "graph": {"a": 2.0, "b": 1.0},
    "channel": {"kind": "scattering", "delay": 0.1},
    "reference": {"position": [2.3, 1.4], "tolerance": 0.05},
    "sim": {"dt": 0.01, "duration": 4.0, "plant": "kinematic"},
    "operator": {"gain": 3.0, "vmax": 1.0},
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def write_fast(folder: Path, name: str = "fast", **tables: Any) -> Path:
    """A shipped-style TOML of FAST (tables merged over it) in ``folder``."""
    from server.scenario import Scenario

    data = {**FAST, "name": name}
    for k, v in tables.items():
        data[k] = {**data.get(k, {}), **v}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text(Scenario.parse(data).to_toml(), encoding="utf-8")
    return path


class TrialCalls:
    """The REST calls trial tests make, on any client of a server (``Live``'s socket, or
    ``tests/apps.py``'s app in this process)."""

    http: Any
    #: Seconds between two reads of a trial's state while waiting for one.
    poll = 0.05

    def create(self, scenario: Any = "fast", **body: Any) -> dict[str, Any]:
        r = self.http.post("/api/trials", json={"scenario": scenario, **body})
        assert r.status_code == 201, r.text
        out: dict[str, Any] = r.json()
        return out

    def act(self, trial: str, action: str) -> dict[str, Any]:
        r = self.http.post(f"/api/trials/{trial}/{action}")
        assert r.status_code == 200, r.text
        out: dict[str, Any] = r.json()
        return out

    def trial(self, trial: str) -> dict[str, Any]:
        r = self.http.get(f"/api/trials/{trial}")
        assert r.status_code == 200, r.text
        out: dict[str, Any] = r.json()
        return out

    def wait_state(self, trial: str, state: str, timeout: float = 20.0) -> dict[str, Any]:
        end = time.monotonic() + timeout
        while True:
            view = self.trial(trial)
            if view["state"] == state:
                return view
            assert time.monotonic() < end, f"trial {trial} is {view['state']}, not {state}"
            time.sleep(self.poll)


@dataclass
class Live(TrialCalls):
    """A running server: its address, its folders, a REST client."""

    base: str
    tmp: Path
    http: httpx.Client
    #: The app, when it runs in a thread of this process (``thread_server``): its state.
    #: Keyword-only, so that a subclass's fields after it stay where their callers put them.
    app: Any = field(default=None, kw_only=True)

    @property
    def ws_base(self) -> str:
        return self.base.replace("http://", "ws://")

    def events(self, trial: str) -> list[dict[str, Any]]:
        r = self.http.get(f"/api/trials/{trial}/events")
        assert r.status_code == 200, r.text
        out: list[dict[str, Any]] = r.json()
        return out

    def ws(
        self, trial: dict[str, Any], role: str = "participant", token: str | None = None
    ) -> ClientConnection:
        tok = (
            token if token is not None else (trial_token(trial) if role == "participant" else TOKEN)
        )
        return connect(
            f"{self.ws_base}/ws/trials/{trial['id']}?role={role}&token={tok}",
            compression=None,
            open_timeout=10,
            close_timeout=2,
        )


def trial_token(trial: dict[str, Any]) -> str:
    url: str = trial["participant_url"]
    return url.split("token=")[1]


def recv(ws: ClientConnection, kind: str | None = None, timeout: float = 10.0) -> dict[str, Any]:
    """The next message (of ``kind``, skipping others)."""
    end = time.monotonic() + timeout
    while True:
        msg: dict[str, Any] = orjson.loads(ws.recv(timeout=max(0.01, end - time.monotonic())))
        if kind is None or msg["type"] == kind:
            return msg


def send(ws: ClientConnection, **msg: Any) -> None:
    ws.send(orjson.dumps({"v": 1, **msg}).decode())


def settings(tmp: Path, port: int, **kw: Any) -> Settings:
    shipped = tmp / "shipped"
    if not shipped.exists():
        write_fast(shipped)
    return Settings(
        host="127.0.0.1",
        port=port,
        scenarios=tmp / "user",
        studies=tmp / "studies",
        db=tmp / "hrn.db",
        token=TOKEN,
        shipped=shipped,
        web=tmp / "web",
        **kw,
    )


@contextlib.contextmanager
def thread_server(tmp: Path, **kw: Any) -> Iterator[Live]:
    """uvicorn in a thread of this process (the app's state stays inspectable); ``kw``:
    more fields of its Settings."""
    port = free_port()
    app = create_app(settings(tmp, port, **kw))
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=port,
        ws=ReadAhead,  # what hrn serve runs
        ws_per_message_deflate=False,
        log_level="warning",
        lifespan="on",
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    end = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < end, "uvicorn did not start"
        time.sleep(0.02)
    base = f"http://127.0.0.1:{port}"
    with httpx.Client(
        base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30
    ) as http:
        try:
            yield Live(base, tmp, http, app=app)
        finally:
            server.should_exit = True
            thread.join(30)


#: Seconds ``Process`` waits for ``hrn serve`` to answer.
START_TIMEOUT = 90.0


class Process:
    """``python -m server serve`` as a subprocess."""

    def __init__(self, tmp: Path, port: int | None = None, args: Sequence[str] = ()) -> None:
        self.tmp = tmp
        self.port = port or free_port()
        s = settings(tmp, self.port)
        env = {
            **os.environ,
            "HRN_TOKEN": TOKEN,
            "HRN_SHIPPED": str(s.shipped),
            "HRN_WEB": str(s.web),
        }
        self.log = (tmp / f"serve-{self.port}.log").open("wb")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--scenarios",
                str(s.scenarios),
                "--studies",
                str(s.studies),
                "--db",
                str(s.db),
                "--log-level",
                "warning",
                *args,
            ],
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        self.base = f"http://127.0.0.1:{self.port}"
        # Generous: on a loaded 2-core machine the imports alone can take tens of seconds.
        end = time.monotonic() + START_TIMEOUT
        while True:
            try:
                if httpx.get(f"{self.base}/openapi.json", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > end:
                self.stop()  # no process or log left behind for a later test to trip on
                raise RuntimeError(
                    f"hrn serve did not start within START_TIMEOUT = {START_TIMEOUT} s: "
                    f"{self.output()}"
                )
            time.sleep(0.05)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return (self.tmp / f"serve-{self.port}.log").read_text(errors="replace")

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


@contextlib.contextmanager
def process_server(tmp: Path, args: Sequence[str] = ()) -> Iterator[tuple[Live, Process]]:
    """``hrn serve`` as a subprocess (``args``: more options of it) and a REST client."""
    proc = Process(tmp, args=args)
    with httpx.Client(
        base_url=proc.base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30
    ) as http:
        try:
            yield Live(proc.base, tmp, http), proc
        finally:
            proc.stop()
