"""The API side of the fan-out process without a server: an adopted client's routing
(server/broadcast.py), the latency it reports merged (server/framestats.py), and the close
frame the API process writes when the process died (server/wire.py)."""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import orjson
import pytest
from websockets.frames import Close, Opcode

from server.api.deps import Settings
from server.broadcast import Client
from server.cli import build_parser as main_parser
from server.fanout import Fanout
from server.fanoutdeath import RESTARTS
from server.framestats import FRAME_LATENCY_BIN, FrameStats
from server.wire import close_frame
from tests.test_broadcast import Socket, fan_out, scenario, tick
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
        fanout.settle()  # on the loop: nothing asked, nothing waited for
        try:
            on_loop: bytes | None = theirs.recv(64)
        except BlockingIOError:
            on_loop = None
        waiting = asyncio.ensure_future(asyncio.to_thread(fanout.settle))
        theirs.setblocking(True)
        asked = await asyncio.to_thread(theirs.recv, 64)
        await asyncio.sleep(0.05)
        still = not waiting.done()  # it waits for the answer ...
        theirs.send(b"Y" + asked[1:])
        await asyncio.wait_for(waiting, 5)  # ... which ends the wait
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
