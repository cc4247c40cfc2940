"""Frames on the wire (server/wire.py): the frame bytes, when a write is skipped, and the
direct write at work in a real uvicorn server on loopback."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import orjson
import pytest
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

from server import wire
from server.wire import Wire, text_frame
from tests.servers import TOKEN, Live, recv, thread_server


@pytest.mark.parametrize("size", [0, 1, 125, 126, 127, 1000, 65535, 65536, 70_000])
def test_a_text_frame_is_the_one_websockets_writes_and_reads(size: int) -> None:
    payload = ("é" * size).encode()[:size]  # UTF-8 cut anywhere: the frame does not care
    ours = text_frame(payload)
    theirs = Frame(Opcode.TEXT, payload).serialize(mask=False, extensions=[])
    assert ours == theirs
    # A client reads it back as one whole text frame.
    client = ClientProtocol(parse_uri("ws://127.0.0.1/"), state=State.OPEN, max_size=None)
    client.receive_data(ours)
    (event,) = client.events_received()
    assert isinstance(event, Frame) and event.opcode is Opcode.TEXT and event.fin
    assert event.data == payload


class Transport:
    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.closing = False
        self.buffered = 0

    def write(self, data: bytes) -> None:
        self.written.append(data)

    def is_closing(self) -> bool:
        return self.closing

    def get_write_buffer_size(self) -> int:
        return self.buffered


def protocol() -> Any:
    return SimpleNamespace(
        transport=Transport(),
        close_sent=False,
        handshake_complete=True,
        conn=SimpleNamespace(state=State.OPEN),
    )


def test_a_write_goes_out_only_on_an_open_connection_with_nothing_waiting() -> None:
    p = protocol()
    w = Wire(p)
    assert w.write(b"a") is True and p.transport.written == [b"a"]
    blocked: list[tuple[str, Any]] = [
        ("close sent", lambda p: setattr(p, "close_sent", True)),
        ("closing transport", lambda p: setattr(p.transport, "closing", True)),
        ("bytes still buffered", lambda p: setattr(p.transport, "buffered", 1)),
        ("closing state", lambda p: setattr(p.conn, "state", State.CLOSING)),
    ]
    for name, block in blocked:
        p = protocol()
        w = Wire(p)
        block(p)
        assert w.write(b"b") is False, name
        assert p.transport.written == [], name


def test_no_wire_without_uvicorns_websockets_sansio_protocol() -> None:
    assert Wire.of(SimpleNamespace()) is None
    assert Wire.of(SimpleNamespace(_receive=lambda: None)) is None
    assert Wire.of(SimpleNamespace(_receive=SimpleNamespace(__self__=protocol()))) is None


# -- a real server -------------------------------------------------------------------------------


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    # The event loop's own writes (server/wire.py): not the fan-out process's.
    with thread_server(tmp_path, fanout="loop") as server:
        yield server


def test_frames_go_on_the_wire_in_a_real_server(
    live: Live, monkeypatch: pytest.MonkeyPatch
) -> None:
    written: list[bytes] = []
    real = Wire.write

    def counted(self: Wire, frame: bytes) -> bool:
        ok = real(self, frame)
        if ok:
            written.append(frame)
        return ok

    monkeypatch.setattr(wire.Wire, "write", counted)
    trial = live.create()
    with live.ws(trial, "observer") as o:
        assert recv(o)["type"] == "hello"
        live.act(trial["id"], "start")
        ks = [recv(o, "frame")["k"] for _ in range(20)]
    assert ks == sorted(ks) and ks[-1] > ks[0]
    # Only a frame queued behind a control message (the hello, the start's status) took the
    # ASGI send: the others went on the wire.
    assert len(written) >= 16
    assert all(orjson.loads(f[2:] if f[1] < 126 else f[4:])["type"] == "frame" for f in written)


def test_a_client_that_does_not_read_is_skipped_and_never_queued(live: Live) -> None:
    trial = live.create(overrides={"sim.duration": 30.0})
    host, port = live.base.removeprefix("http://").split(":")
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect((host, int(port)))
    stalled.sendall(
        (
            f"GET /ws/trials/{trial['id']}?role=observer&token={TOKEN} HTTP/1.1\r\n"
            f"Host: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    try:
        with live.ws(trial, "observer") as o:
            assert recv(o)["type"] == "hello"
            live.act(trial["id"], "start")
            # The stalled client reads nothing: its buffers fill within a second or so.
            end = time.monotonic() + 20
            while True:
                by_role = live.trial(trial["id"])["timing"]["frames_by_role"]["observer"]
                if by_role["dropped"] >= 30 or time.monotonic() > end:
                    break
                for _ in range(10):
                    recv(o, "frame")
            ks = [recv(o, "frame")["k"] for _ in range(10)]
        # The reading observer got every frame in order meanwhile; the stalled one's were
        # skipped (not queued: a queue would count none dropped).
        assert by_role["dropped"] >= 30
        assert ks == sorted(ks) and len(set(ks)) == 10
    finally:
        stalled.close()
