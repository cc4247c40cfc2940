"""What the live-server benchmarks share: a real ``hrn serve`` on a free loopback port with a
database in a temporary folder, up until the block ends; and the websocket clients that
measure it (an observer, a participant sending commands at a fixed rate as the page does).

Every time the clients record is this machine's wall clock (``time.time()``, s), the clock
the server stamps its frames with (``ts``): a frame's latency is its arrival minus its
``ts``, and several client processes' records compare directly."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import orjson
from websockets.asyncio.client import ClientConnection, connect
from websockets.client import ClientProtocol
from websockets.exceptions import ConnectionClosed
from websockets.frames import Frame, Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

TOKEN = "bench-token"
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@contextmanager
def served(
    tmp: str | Path,
    options: Sequence[str] = (),
    python: Sequence[str] = (),
    root: Path = ROOT,
) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """Start ``python -m server serve`` (token ``TOKEN``, database ``tmp/hrn.db``, and
    ``options`` such as ``["--workers", "2"]``; ``python``: options of the interpreter
    before ``-m server``, such as ``["profiled.py", FILE]``; ``root``: the checkout to serve
    from, e.g. an older one to compare with) and yield its base URL and process once it
    answers; raise RuntimeError with its log if it does not within 60 s. The server is
    stopped (SIGTERM: it shuts down cleanly) when the block ends."""
    tmp = Path(tmp)
    port = free_port()
    log = tmp / "serve.log"
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                *python,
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
                *options,
            ],
            env={**os.environ, "HRN_TOKEN": TOKEN, "PYTHONPATH": str(root)},
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=root,
        )
        try:
            base = f"http://127.0.0.1:{port}"
            end = time.monotonic() + 60
            while True:
                try:
                    if httpx.get(f"{base}/openapi.json", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"hrn serve did not start:\n{log.read_text()}")
                time.sleep(0.1)
            try:
                yield base, proc
            except BaseException:
                out.flush()
                print(f"hrn serve's log:\n{log.read_text()[-4000:]}", file=sys.stderr)
                raise
        finally:
            proc.terminate()
            proc.wait(20)


def serve_options() -> str:
    """``hrn serve --help`` of this checkout (to see which options it has)."""
    out = subprocess.run(
        [sys.executable, "-m", "server", "serve", "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    return out.stdout


# -- the clients -------------------------------------------------------------------------------


@dataclass
class Seen:
    """What one websocket client saw; wall-clock times (s, ``time.time()``)."""

    #: Each frame's ``ts`` (the server's wall clock when it encoded the frame) and arrival.
    ts: list[float] = field(default_factory=list)
    got: list[float] = field(default_factory=list)
    #: Each command answered by a frame (participant): when it was sent, and its round trip
    #: to the first frame that echoed its ``seq`` or a later one.
    sent: list[float] = field(default_factory=list)
    trips: list[float] = field(default_factory=list)
    #: When each command went out (participant), answered or not.
    commands: list[float] = field(default_factory=list)
    #: Each ``status`` message: arrival, state, reason.
    statuses: list[tuple[float, str, str | None]] = field(default_factory=list)
    #: The display rate ``hello`` gave (frames/s), once it arrived.
    rate: float | None = None

    def latencies(self) -> list[float]:
        """Frame latency, server to this client (s), per frame."""
        return [g - t for g, t in zip(self.got, self.ts, strict=True)]


def stop_after(seconds: float) -> asyncio.Event:
    """An event set ``seconds`` from now (the clients' end)."""
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(seconds, stop.set)
    return stop


async def _close_on(stop: asyncio.Event, ws: ClientConnection) -> None:
    await stop.wait()
    await ws.close()


def _take(seen: Seen, raw: str | bytes, now: float) -> dict[str, object] | None:
    """Record one message; the frame itself, or None when it is not one."""
    msg = orjson.loads(raw)
    kind = msg.get("type")
    if kind == "frame":
        seen.ts.append(msg["ts"])
        seen.got.append(now)
        frame: dict[str, object] = msg
        return frame
    if kind == "status":
        seen.statuses.append((now, msg["state"], msg.get("reason")))
    elif kind == "hello":
        seen.rate = float(msg["rate"])
    return None


async def observe(
    url: str, stop: asyncio.Event, seen: Seen, read_every: float = 0.0, rcvbuf: int = 0
) -> None:
    """An observer (or experimenter) socket: record what arrives until ``stop``. A slow
    reader takes one message every ``read_every`` s, with a receive buffer of ``rcvbuf``
    bytes (0: the system's), so that the server's sends to it soon block."""
    sock = None
    if rcvbuf:
        host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.connect((host, int(port)))
        sock.setblocking(False)
    options: dict[str, object] = {} if sock is None else {"sock": sock}
    async with connect(
        url,
        compression=None,
        max_size=2**24,
        max_queue=1 if read_every else 16,
        proxy=None,
        open_timeout=60,
        **options,  # type: ignore[arg-type]
    ) as ws:
        closer = asyncio.create_task(_close_on(stop, ws))
        with contextlib.suppress(ConnectionClosed):
            async for raw in ws:
                _take(seen, raw, time.time())
                if read_every:
                    await asyncio.sleep(read_every)
        closer.cancel()


class _Lean(asyncio.Protocol):
    """A client's connection as websockets' sans-I/O client protocol on a plain asyncio
    protocol: no reader task, no message queue, no assembler. It does what the asyncio
    client does (the handshake, every frame read and parsed, pings answered, the close, and
    for a participant its commands written) at a fraction of its CPU, so that the load
    generator, which shares the machine with the server, takes less of it. ``on_frame``
    (frame message, arrival) is called for each ``frame`` after it is recorded."""

    def __init__(
        self,
        url: str,
        seen: Seen,
        on_frame: Callable[[dict[str, object], float], None] | None = None,
    ) -> None:
        self.proto = ClientProtocol(parse_uri(url), max_size=2**24)
        self.seen = seen
        self.on_frame = on_frame
        self.transport: asyncio.Transport | None = None
        self.opened: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.lost: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.proto.send_request(self.proto.connect())
        self._flush()

    def data_received(self, data: bytes) -> None:
        now = time.time()
        proto = self.proto
        proto.receive_data(data)
        for event in proto.events_received():
            if isinstance(event, Frame):
                if event.opcode is Opcode.TEXT:
                    frame = _take(self.seen, event.data, now)
                    if frame is not None and self.on_frame is not None:
                        self.on_frame(frame, now)
            elif not self.opened.done():  # the handshake's response
                if proto.handshake_exc is not None:
                    self.opened.set_exception(proto.handshake_exc)
                else:
                    self.opened.set_result(None)
        self._flush()

    def send_text(self, text: bytes) -> bool:
        """Send one text message; False once the connection is no longer open."""
        if self.proto.state is not State.OPEN or self.transport is None:
            return False
        if self.transport.is_closing():
            return False
        self.proto.send_text(text)
        self._flush()
        return True

    def _flush(self) -> None:
        assert self.transport is not None
        for data in self.proto.data_to_send():
            if data:
                self.transport.write(data)
            elif self.transport.can_write_eof():
                self.transport.write_eof()

    def close(self) -> None:
        if self.proto.state is State.OPEN:
            self.proto.send_close()
            self._flush()

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.opened.done():
            self.opened.set_exception(exc or ConnectionError("closed before the handshake"))
        if not self.lost.done():
            self.lost.set_result(None)


async def _lean_connect(
    url: str, seen: Seen, on_frame: Callable[[dict[str, object], float], None] | None = None
) -> _Lean:
    host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
    loop = asyncio.get_running_loop()
    _, conn = await loop.create_connection(lambda: _Lean(url, seen, on_frame), host, int(port))
    await asyncio.wait_for(conn.opened, 60)
    return conn


async def _lean_close(conn: _Lean) -> None:
    conn.close()
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(asyncio.shield(conn.lost), 5)
    if conn.transport is not None:
        conn.transport.close()


async def observe_lean(url: str, stop: asyncio.Event, seen: Seen) -> None:
    """An observer socket like :func:`observe`'s, on the lean client (:class:`_Lean`)."""
    conn = await _lean_connect(url, seen)
    await stop.wait()
    await _lean_close(conn)


def _command(seq: int) -> bytes:
    """The participant's held input: a constant command, numbered ``seq``."""
    return orjson.dumps({"type": "command", "v": 1, "seq": seq, "vx": -0.1, "vy": -0.05})


class _Trips:
    """The commands a participant sent and not yet seen echoed (seq -> wall time sent):
    a frame echoing seq k answers every command up to k."""

    def __init__(self, seen: Seen) -> None:
        self.seen = seen
        self.pending: dict[int, float] = {}

    def sent(self, seq: int, at: float) -> None:
        self.pending[seq] = at
        self.seen.commands.append(at)

    def frame(self, frame: dict[str, object], now: float) -> None:
        echo = frame["seq"]
        assert isinstance(echo, int)
        pending = self.pending
        for s in [s for s in pending if s <= echo]:
            sent = pending.pop(s)
            self.seen.sent.append(sent)
            self.seen.trips.append(now - sent)


async def participate_lean(url: str, stop: asyncio.Event, seen: Seen, hz: float = 60.0) -> None:
    """A participant socket like :func:`participate`'s, on the lean client (:class:`_Lean`):
    a command every 1/``hz`` s, each frame matched to the commands its echoed ``seq``
    applied."""
    trips = _Trips(seen)
    conn = await _lean_connect(url, seen, trips.frame)
    seq = 0
    period = 1.0 / hz
    next_at = time.monotonic()
    while not stop.is_set():
        now = time.time()
        if not conn.send_text(_command(seq)):
            break
        trips.sent(seq, now)
        seq += 1
        next_at += period
        await asyncio.sleep(max(0.0, next_at - time.monotonic()))
    await _lean_close(conn)


async def participate(url: str, stop: asyncio.Event, seen: Seen, hz: float = 60.0) -> None:
    """A participant socket: a command every 1/``hz`` s (as the page sends a held input),
    each frame recorded and matched to the commands its echoed ``seq`` applied."""
    async with connect(url, compression=None, max_size=2**24, proxy=None, open_timeout=60) as ws:
        trips = _Trips(seen)

        async def sender() -> None:
            seq = 0
            period = 1.0 / hz
            next_at = time.monotonic()
            with contextlib.suppress(ConnectionClosed):
                while not stop.is_set():
                    trips.sent(seq, time.time())
                    await ws.send(_command(seq).decode())
                    seq += 1
                    next_at += period
                    await asyncio.sleep(max(0.0, next_at - time.monotonic()))

        task = asyncio.create_task(sender())
        closer = asyncio.create_task(_close_on(stop, ws))
        with contextlib.suppress(ConnectionClosed):
            async for raw in ws:
                now = time.time()
                frame = _take(seen, raw, now)
                if frame is not None:
                    trips.frame(frame, now)
        closer.cancel()
        await task
