"""The API side of the fan-out process without a server: an adopted client's routing
(server/broadcast.py), the latency it reports merged (server/framestats.py), the close
frame the API process writes when the process died (server/wire.py), and adoption
(server/fanout.py) with uvicorn's protocol played by the test. The channel's own tests are
in test_fanout_channel.py."""

from __future__ import annotations

import asyncio
import socket
import time
import types
from typing import Any

import orjson
import pytest
from websockets.frames import Close, Opcode
from websockets.protocol import State

from server import fanout as fanout_module
from server.api.deps import Settings
from server.broadcast import Client
from server.cli import build_parser as main_parser
from server.fanout import Fanout
from server.fanoutdeath import RESTARTS
from server.fanoutproc import (
    _ADOPT,
    _CLOSE,
)
from server.framestats import FRAME_LATENCY_BIN, FrameStats
from server.wire import close_frame, text_frame
from tests.test_broadcast import Socket, fan_out, scenario, tick
from tests.test_fanout_channel import _heard, _Proc, _shut, _wired
from tests.test_fanoutproc import frames_of


class Relay:
    def __init__(self) -> None:
        self.log: list[Any] = []

    def send(self, text: str) -> None:
        self.log.append(text)

    def close(self, code: int, reason: str) -> None:
        self.log.append((code, reason))


def test_an_adopted_client_sends_and_closes_through_its_relay_and_takes_no_frame() -> None:
    sock, relay = Socket(), Relay()
    client = Client("observer", sock.send, sock.close)
    assert client.idle
    client.adopted = relay
    client.send("status")
    b, _, now = fan_out(scenario())
    b.clients.add(client)
    now[0] = tick(scenario(), 2, 5)
    b.publish()  # no publisher told yet: the frame goes nowhere, not to its slot
    client.close(1000, "done")
    assert relay.log == ["status", (1000, "done")]
    assert client.idle and client.frames_offered == 0


def test_a_trials_observer_frame_goes_once_to_the_fanout_and_the_others_as_before() -> None:
    async def run() -> None:
        s = scenario()
        b, _, now = fan_out(s)
        published: list[tuple[bytes, float]] = []
        adopted = [Client("observer", Socket().send, Socket().close) for _ in range(3)]
        direct = Client("experimenter", Socket().send, Socket().close)
        for c in adopted:
            c.adopted = Relay()
            b.clients.add(c)
        b.clients.add(direct)
        now[0] = tick(s, 2, 5)
        b.publish()  # before any adoption told the broadcaster: everyone as before
        assert direct._frame is not None and not published
        b.fanout = lambda wire, at: published.append((wire, at))
        now[0] = tick(s, 3, 6)
        b.publish()
        ((wire, at),) = published
        assert wire[0] == 0x81 and orjson.loads(wire[4:])["k"] == 3
        assert direct._frame is not None and orjson.loads(direct._frame)["k"] == 3
        assert at <= time.monotonic()
        b.discard(direct)
        for c in adopted:
            c.adopted = None
            b.discard(c)
        now[0] = tick(s, 4, 7)
        b.publish()
        assert len(published) == 1  # nobody adopted: nothing to the fan-out

    asyncio.run(run())


def test_latency_merged_from_the_fanout_counts_in_the_trials_quantiles() -> None:
    stats = FrameStats()
    stats.sent(0.001)
    stats.merge([(3, 2), (100, 1)], 0.00505)
    out = stats.result([])
    assert stats.latency.total == 4 and stats.latency.largest == 0.00505
    assert out["frame_latency_max"] == 0.00505
    assert out["frame_latency_p99"] == pytest.approx(101 * FRAME_LATENCY_BIN)
    assert stats.latency.counts[3] == 2 and stats.latency.counts[20] == 1


def test_a_close_frame_from_the_api_side_is_what_websockets_reads() -> None:
    (frame,) = frames_of(close_frame(1011, "x" * 200))
    assert frame.opcode is Opcode.CLOSE
    close = Close.parse(frame.data)
    assert close.code == 1011 and close.reason == "x" * 123


def test_the_fanout_setting_is_process_or_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HRN_FANOUT", raising=False)
    assert Settings(token="t").fanout == "process"  # the default
    monkeypatch.setenv("HRN_FANOUT", "loop")
    assert Settings.from_env(token="t").fanout == "loop"
    assert Settings.from_env(token="t", fanout="process").fanout == "process"
    with pytest.raises(ValueError) as bad:
        Settings(token="t", fanout="threads")
    assert str(bad.value) == (
        "fanout (--fanout, HRN_FANOUT) = 'threads': expected one of process, loop"
    )
    assert main_parser().parse_args(["serve", "--fanout", "loop"]).fanout == "loop"


def test_after_restarts_deaths_no_process_starts_and_observers_stay_on_the_loop() -> None:
    async def run() -> tuple[bool, bool]:
        fanout = Fanout()
        fanout.deaths.count = RESTARTS  # the last replacement may still start ...
        usable = fanout.usable
        fanout.deaths.count = RESTARTS + 1  # ... not one more
        return usable, await fanout._started()

    assert asyncio.run(run()) == (True, False)


def test_a_reading_off_the_loop_waits_for_the_processs_report_one_on_it_does_not() -> None:
    # The fan-out process's side of the channel played here: P asks, Y answers (after S).
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)

    async def run() -> tuple[bytes | None, bytes, bool]:
        fanout = Fanout()
        loop = asyncio.get_running_loop()
        ours.setblocking(False)
        fanout._channel, fanout._loop = ours, loop
        loop.add_reader(ours.fileno(), fanout._readable)
        theirs.setblocking(False)
        Fanout().settle()  # no process ever started: nothing to wait for
        fanout.settle()  # on the loop: nothing asked, nothing waited for
        try:
            on_loop: bytes | None = theirs.recv(64)
        except BlockingIOError:
            on_loop = None
        waiting = asyncio.ensure_future(asyncio.to_thread(fanout.settle))
        theirs.settimeout(10)  # a mutant that asks nothing fails, not hangs
        asked = await asyncio.to_thread(theirs.recv, 64)
        await asyncio.sleep(0.05)
        still = not waiting.done()  # it waits for the answer ...
        theirs.send(b"Y" + asked[1:])
        await asyncio.wait_for(waiting, 5)  # ... which ends the wait
        assert not fanout._settling  # answered: forgotten
        loop.remove_reader(ours.fileno())
        return on_loop, asked, still

    try:
        on_loop, asked, waited = asyncio.run(run())
    finally:
        ours.close()
        theirs.close()
    assert on_loop is None
    assert asked[:1] == b"P" and len(asked) == 5
    assert waited


def test_a_reading_whose_report_does_not_come_goes_on_after_settle_wait(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(fanout_module, "SETTLE_WAIT", 0.1)
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)

    async def run() -> bytes:
        fanout = Fanout()
        loop = asyncio.get_running_loop()
        ours.setblocking(False)
        fanout._channel, fanout._loop = ours, loop
        # Never answered: the reading goes on with the counts as they are, no error.
        await asyncio.wait_for(asyncio.to_thread(fanout.settle), 10)
        theirs.settimeout(10)
        return theirs.recv(64)

    try:
        assert asyncio.run(run())[:1] == b"P"
    finally:
        ours.close()
        theirs.close()


# -- adoption, with uvicorn's protocol played by the test ------------------------------------


class _Transport:
    """uvicorn's transport of one websocket, as ``adopt`` uses it: its write buffer empties
    after ``busy`` looks; what was done to it is recorded."""

    def __init__(self, sock: socket.socket, busy: int = 0) -> None:
        self.sock, self.busy = sock, busy
        self.closing = False
        self.paused = False
        self.closed_with: int | None = None  # the write buffer's size when it was closed

    def get_write_buffer_size(self) -> int:
        if self.busy:
            self.busy -= 1
            return 10
        return 0

    def is_closing(self) -> bool:
        return self.closing

    def get_extra_info(self, name: str) -> socket.socket:
        assert name == "socket"
        return self.sock

    def pause_reading(self) -> None:
        self.paused = True

    def close(self) -> None:
        self.closed_with = self.get_write_buffer_size()


class _Inner:
    """uvicorn's websockets-sansio protocol of one connection (what ``_sansio`` finds)."""

    def __init__(self, sock: socket.socket, busy: int = 0) -> None:
        self.transport = _Transport(sock, busy)
        self.close_sent = False
        self.conn = types.SimpleNamespace(
            state=State.OPEN, reader=types.SimpleNamespace(buffer=bytearray())
        )
        self.queue: asyncio.Queue[Any] = asyncio.Queue()
        self.connections: set[Any] = set()
        self.keepalive = True

    def stop_keepalive(self) -> None:
        self.keepalive = False

    async def receive(self) -> Any:
        return await self.queue.get()

    async def send(self, message: Any) -> None:
        raise AssertionError(f"sent through uvicorn once adopted: {message}")


class _Trial:
    """What ``adopt`` reads and sets of a trial's Broadcaster."""

    def __init__(self) -> None:
        self.frame_stats = FrameStats()
        self.fanout: Any = None


def _socket(inner: _Inner) -> Any:
    """A websocket as starlette holds it: uvicorn's receive and send."""
    return types.SimpleNamespace(_receive=inner.receive, _send=inner.send)


def _sansio_of(ws: Any) -> Any:
    inner = getattr(getattr(ws, "_receive", None), "__self__", None)
    return inner if isinstance(inner, _Inner) else None


def test_adoption_hands_over_once_what_was_offered_went_out(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    plain = _socket(_Inner(socket.socket()))
    assert fanout_module._sansio(plain) is None  # not served by uvicorn's sansio protocol
    assert fanout_module._sansio(object()) is None  # no ASGI receive at all
    assert fanout_module._sansio(types.SimpleNamespace(_receive=_true)) is None  # a function
    plain._receive.__self__.transport.sock.close()
    monkeypatch.setattr(fanout_module, "_sansio", _sansio_of)

    async def run() -> None:
        fanout, theirs = _wired()
        fanout._proc = _Proc(theirs)  # type: ignore[assignment]
        assert fanout._ready is not None
        fanout._ready.set()
        lone = Client("observer", Socket().send, Socket().close)
        assert not await fanout.adopt(object(), lone, _Trial())  # type: ignore[arg-type]
        assert _heard(theirs) == []  # not uvicorn's: stays on the loop, nothing asked
        trial, other = _Trial(), _Trial()
        pairs = [socket.socketpair() for _ in range(3)]
        inners = [_Inner(pairs[0][0], busy=2), _Inner(pairs[1][0]), _Inner(pairs[2][0])]
        inners[0].queue.put_nowait({"type": "websocket.receive", "text": "read by uvicorn"})
        clients = [Client("observer", Socket().send, Socket().close) for _ in range(3)]
        wss = [_socket(i) for i in inners]
        assert await fanout.adopt(wss[0], clients[0], trial)  # type: ignore[arg-type]
        publisher = trial.fanout
        assert await fanout.adopt(wss[1], clients[1], trial)  # type: ignore[arg-type]
        assert await fanout.adopt(wss[2], clients[2], other)  # type: ignore[arg-type]
        heard = _heard(theirs)
        sinks = [_ADOPT.unpack_from(m, 1) for m in heard]
        assert [m[:1] for m in heard] == [b"A"] * 3
        (s0, k0), (s1, k1), (s2, k2) = sinks
        assert len({s0, s1, s2}) == 3 and k0 == k1 != k2  # one key a trial
        assert trial.fanout is publisher and other.fanout is not None  # one publisher a trial
        assert trial.frame_stats.settle == fanout.settle
        for inner, ws, client, (sink, _) in zip(inners, wss, clients, sinks, strict=True):
            adopted = fanout._sinks[sink]
            assert client.adopted is adopted and adopted.client is client
            assert ws._receive == adopted.receive and ws._send == adopted.asgi_send
            assert adopted.keep.fileno() != inner.transport.sock.fileno()  # a duplicate
            assert inner.transport.closed_with == 0  # closed once it had written it all
            assert inner.transport.paused and not inner.keepalive
            assert inner.connections == {adopted.held}
        assert fanout._members == {k0: {s0, s1}, k2: {s2}}
        assert fanout._stats == {k0: trial.frame_stats, k2: other.frame_stats}
        first = fanout._sinks[s0]
        assert await first.receive() == {"type": "websocket.receive", "text": "read by uvicorn"}
        assert first.held is not None
        first.held.shutdown()  # uvicorn's graceful shutdown closes this one, through the process
        assert _heard(theirs) == [b"X" + _CLOSE.pack(s0, 1012)]
        publisher(text_frame(b"f"), 1.0)
        assert _heard(theirs)[0][:1] == b"F"
        for adopted in list(fanout._sinks.values()):
            adopted.keep.close()
        _shut(theirs, fanout._channel, *(s for p in pairs for s in p))

    asyncio.run(run())


@pytest.mark.parametrize(
    "why",
    ["closing", "close sent", "not open", "half read", "no process", "died", "slow", "gone"],
)
def test_no_adoption_of_a_socket_not_at_a_boundary_or_without_a_process(
    why: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(fanout_module, "_sansio", _sansio_of)
    monkeypatch.setattr(fanout_module, "ADOPT_WAIT", 0.05)

    async def run() -> None:
        fanout, theirs = _wired()
        fanout._proc = _Proc(theirs)  # type: ignore[assignment]
        assert fanout._ready is not None
        fanout._ready.set()
        mine, peer = socket.socketpair()
        inner = _Inner(mine, busy=1 << 30 if why == "slow" else 0)
        client = Client("observer", Socket().send, Socket().close)
        if why == "closing":
            inner.transport.closing = True
        elif why == "close sent":
            inner.close_sent = True
        elif why == "not open":
            inner.conn.state = State.CLOSING
        elif why == "half read":
            inner.conn.reader.buffer = bytearray(b"\x81")
        elif why == "no process":
            fanout._ready = None
        elif why == "died":
            fanout._ready = asyncio.Event()  # a new process, not serving yet
            fanout._started = lambda: _true()  # type: ignore[method-assign]
        elif why == "gone":  # it died, not yet seen: the hand-over's send fails (EPIPE)
            theirs.close()
        ws = _socket(inner)
        adopted = await asyncio.wait_for(fanout.adopt(ws, client, _Trial()), 10)  # type: ignore[arg-type]
        assert not adopted and client.adopted is None and not fanout._sinks
        assert ws._receive == inner.receive and inner.transport.closed_with is None
        assert why == "gone" or _heard(theirs) == []
        assert (fanout.deaths.count == 1) is (why == "gone")
        _shut(theirs, fanout._channel, mine, peer)

    asyncio.run(run())


async def _true() -> bool:
    return True
