"""What the live-server benchmarks share: a real ``hrn serve`` on a free loopback port with a
database in a temporary folder, up until the block ends."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

TOKEN = "bench-token"
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@contextmanager
def served(tmp: str | Path) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """Start ``python -m server serve`` (token ``TOKEN``, database ``tmp/hrn.db``) and yield
    its base URL and process once it answers; raise RuntimeError with its log if it does not
    within 30 s. The server is stopped when the block ends."""
    tmp = Path(tmp)
    port = free_port()
    log = tmp / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server",
                "serve",
                "--port",
                str(port),
                "--db",
                str(tmp / "hrn.db"),
                "--scenarios",
                str(tmp / "user"),
                "--log-level",
                "warning",
            ],
            env={**os.environ, "HRN_TOKEN": TOKEN},
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
        )
        try:
            base = f"http://127.0.0.1:{port}"
            end = time.monotonic() + 30
            while True:
                try:
                    if httpx.get(f"{base}/openapi.json", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"hrn serve did not start:\n{log.read_text()}")
                time.sleep(0.1)
            yield base, proc
        finally:
            proc.terminate()
            proc.wait(20)
