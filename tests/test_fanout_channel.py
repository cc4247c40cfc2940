"""The fan-out process's channel as the API process drives it (server/fanout.py), the
process's side played by the test on a socketpair: what an adopted socket sends and reads,
the process's counts, ends and answers, a frame published or dropped, the full channel's
queue, a death and a stop (with a stand-in for the process), and a real fan-out process
serving a socket handed to it."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from websockets.frames import Close, Opcode

from server import fanout as fanout_module
from server.broadcast import Client
from server.fanout import STOP_WAIT, Adopted, Fanout, _Held
from server.fanoutdeath import LOST_CLOSE
from server.fanoutproc import (
    _ADOPT,
    _BIN,
    _CLOSE,
    _COUNTS,
    _FRAME,
    _KEY,
    _RECV,
    _SINK,
    MAX_MESSAGE,
    REPORT,
)
from server.framestats import FRAME_LATENCY_BIN, FRAME_LATENCY_BINS, FrameStats
from server.wire import text_frame
from tests.test_broadcast import Socket
from tests.test_fanoutproc import client_frame, frames_of


def _heard(theirs: socket.socket) -> list[bytes]:
    """Every message the fan-out process's end has waiting, oldest first."""
    theirs.setblocking(False)
    out: list[bytes] = []
    while True:
        try:
            out.append(theirs.recv(MAX_MESSAGE))
        except BlockingIOError:
            return out


def _shut(*socks: socket.socket | None) -> None:
    for s in socks:
        if s is not None:
            s.close()


def _wired() -> tuple[Fanout, socket.socket]:
    """A Fanout on this loop whose channel's other end is the test's (no process; the
    reader is not registered: the test calls ``_readable`` when it has sent)."""
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    ours.setblocking(False)
    fanout = Fanout()
    fanout._channel, fanout._loop = ours, asyncio.get_running_loop()
    fanout._ready = asyncio.Event()
    return fanout, theirs


def _adopted(fanout: Fanout, sink: int, key: int, stats: FrameStats) -> tuple[Adopted, Any]:
    """An adopted observer of trial ``key`` as ``Fanout.adopt`` records it, and the peer of
    its kept duplicate (what the client would read)."""
    keep, peer = socket.socketpair()
    client = Client("observer", Socket().send, Socket().close)
    adopted = Adopted(fanout, sink, client, keep)
    client.adopted = adopted
    fanout._sinks[sink] = adopted
    fanout._stats[key] = stats
    fanout._members.setdefault(key, set()).add(sink)
    return adopted, peer


def test_an_adopted_sockets_sends_and_closes_go_to_the_process_in_order() -> None:
    async def run() -> list[bytes]:
        fanout, theirs = _wired()
        adopted, peer = _adopted(fanout, 7, 2, FrameStats())
        connections: set[Any] = set()
        adopted.held = held = _Held(adopted, connections)
        assert connections == {held}
        await adopted.asgi_send({"type": "websocket.send", "text": "status"})
        await adopted.asgi_send({"type": "websocket.send", "bytes": b"\x01"})  # none sent
        await adopted.asgi_send({"type": "websocket.close"})
        await adopted.asgi_send({"type": "websocket.close", "code": 4001, "reason": None})
        await adopted.asgi_send({"type": "websocket.close", "code": 1001, "reason": "bye"})
        adopted.client.close(1008, "é" * 100)  # 200 bytes: cut to 123, at a character
        adopted.client.send("error")
        held.retire(1.0)  # a lame duck: nothing to do
        held.shutdown()  # uvicorn's graceful shutdown closes it as uvicorn does, with 1012
        held.release()
        assert not connections
        heard = _heard(theirs)
        _shut(theirs, peer, adopted.keep, fanout._channel)
        return heard

    sink = _SINK.pack(7)
    assert asyncio.run(run()) == [
        b"C" + sink + text_frame(b"status"),
        b"X" + _CLOSE.pack(7, 1000),
        b"X" + _CLOSE.pack(7, 4001),
        b"X" + _CLOSE.pack(7, 1001) + b"bye",
        b"X" + _CLOSE.pack(7, 1008) + ("é" * 61).encode(),
        b"C" + sink + text_frame(b"error"),
        b"X" + _CLOSE.pack(7, 1012),
    ]


def test_what_a_client_sent_is_read_in_order_and_credit_is_given_back_once_taken() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        adopted, peer = _adopted(fanout, 7, 2, FrameStats())
        theirs.send(b"R" + _RECV.pack(7, 0) + b'{"type":"ping"}')
        theirs.send(b"R" + _RECV.pack(9, 0) + b"not adopted: dropped")
        theirs.send(b"R" + _RECV.pack(7, 1) + b"\x01\x02")
        theirs.send(b"R" + _RECV.pack(7, 0) + b"\xff")
        fanout._readable()
        assert adopted.relayed == 3
        assert await adopted.receive() == {"type": "websocket.receive", "text": '{"type":"ping"}'}
        assert await adopted.receive() == {"type": "websocket.receive", "bytes": b"\x01\x02"}
        assert _heard(theirs) == []  # one still queued: no credit yet
        assert await adopted.receive() == {"type": "websocket.receive", "text": "\ufffd"}
        assert _heard(theirs) == [b"M" + _ADOPT.pack(7, 3)]  # all three taken
        assert adopted.relayed == 0
        theirs.send(b"R" + _RECV.pack(7, 0) + b"last")
        fanout._readable()
        adopted.ended(1000)  # gone before the handler took it: no credit for a closed one
        assert (await adopted.receive())["text"] == "last"
        assert await adopted.receive() == {"type": "websocket.disconnect", "code": 1000}
        adopted.ended(1001)  # once only
        assert adopted.queue.empty() and _heard(theirs) == []
        _shut(theirs, peer, adopted.keep, fanout._channel)

    asyncio.run(run())


def test_a_socket_the_process_closed_leaves_its_trial_and_only_its_trial() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        stats = [FrameStats(), FrameStats()]
        first, p1 = _adopted(fanout, 7, 2, stats[0])
        second, p2 = _adopted(fanout, 8, 2, stats[0])
        other, p3 = _adopted(fanout, 9, 3, stats[1])
        connections: set[Any] = set()
        first.held = _Held(first, connections)
        theirs.send(b"G" + _CLOSE.pack(7, 1001))
        theirs.send(b"G" + _CLOSE.pack(5, 1000))  # not adopted (any more): nothing
        fanout._readable()
        assert await first.receive() == {"type": "websocket.disconnect", "code": 1001}
        assert not connections and first.keep.fileno() == -1  # released, duplicate closed
        assert fanout._sinks == {8: second, 9: other}
        assert fanout._members == {2: {8}, 3: {9}} and fanout._stats == {2: stats[0], 3: stats[1]}
        theirs.send(b"G" + _CLOSE.pack(8, 1006))
        fanout._readable()
        assert await second.receive() == {"type": "websocket.disconnect", "code": 1006}
        assert fanout._members == {3: {9}} and fanout._stats == {3: stats[1]}
        assert not other.gone and other.keep.fileno() != -1
        _shut(theirs, p1, p2, p3, other.keep, fanout._channel)

    asyncio.run(run())


def test_the_processs_counts_add_to_its_clients_and_its_latency_to_the_trials() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        stats = FrameStats()
        stats.sent(0.001)
        a, p1 = _adopted(fanout, 7, 2, stats)
        b, p2 = _adopted(fanout, 8, 2, stats)
        a.client.frames_offered, a.client.frames_sent = 1, 1  # its hello's frame, from here
        counts = [(7, 5, 3, 2), (9, 4, 4, 0), (8, 6, 6, 0)]  # sink 9: not adopted here
        keys = [(2, 0.0123, [(3, 2), (12, 7)]), (4, 0.5, [(1, 1)])]  # key 4: no trial here
        message = b"S" + _SINK.pack(len(counts))
        message += b"".join(_COUNTS.pack(*c) for c in counts)
        message += _SINK.pack(len(keys))
        for key, largest, bins in keys:
            message += _KEY.pack(key, largest, len(bins))
            message += b"".join(_BIN.pack(*p) for p in bins)
        theirs.send(message)
        theirs.send(message)  # each report counts what came since the last
        fanout._readable()
        got = [(c.frames_offered, c.frames_sent, c.frames_dropped) for c in (a.client, b.client)]
        assert got == [(11, 7, 4), (12, 12, 0)]
        assert stats.latency.total == 1 + 2 * 9
        assert stats.latency.counts[3] == 4 and stats.latency.counts[12] == 14
        assert stats.latency.largest == 0.0123
        _shut(theirs, p1, p2, a.keep, b.keep, fanout._channel)

    asyncio.run(run())


def test_serving_and_a_reports_answer_are_told_by_their_own_messages() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        assert fanout._ready is not None and not fanout._ready.is_set()
        loop = asyncio.get_running_loop()
        asked, other = loop.create_future(), loop.create_future()
        fanout._settling = {4: asked, 5: other}
        theirs.send(b"Y" + _SINK.pack(4))
        theirs.send(b"Y" + _SINK.pack(4))  # twice: no error for a future already done
        theirs.send(b"Y" + _SINK.pack(6))  # not asked (any more)
        fanout._readable()
        assert asked.done() and not other.done() and not fanout._ready.is_set()
        theirs.send(b"H")
        fanout._readable()
        assert fanout._ready.is_set()
        _shut(theirs, fanout._channel)

    asyncio.run(run())


def test_a_trials_frame_goes_once_or_is_dropped_for_each_of_its_clients() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        a, p1 = _adopted(fanout, 7, 2, FrameStats())
        b, p2 = _adopted(fanout, 8, 2, FrameStats())
        c, p3 = _adopted(fanout, 9, 3, FrameStats())
        publish, nobody = fanout._publisher(2), fanout._publisher(5)
        wire = text_frame(b'{"type":"frame"}')
        nobody(wire, 1.5)  # no client of that trial adopted: nothing sent
        publish(wire, 2.25)
        assert _heard(theirs) == [b"F" + _FRAME.pack(2, 2.25) + wire]
        publish(b"x" * MAX_MESSAGE, 3.0)  # larger than the channel takes: skipped
        fanout._pending.append((b"C", None))  # the channel behind: skipped too
        publish(wire, 3.5)
        assert _heard(theirs) == []
        counts = [(x.client.frames_offered, x.client.frames_dropped) for x in (a, b, c)]
        assert counts == [(2, 2), (2, 2), (0, 0)]  # each of the trial's, none of another's
        _shut(theirs, p1, p2, p3, a.keep, b.keep, c.keep, fanout._channel)

    asyncio.run(run())


def test_messages_the_full_channel_did_not_take_go_later_in_order_with_their_socket() -> None:
    async def run() -> tuple[list[bytes], list[int]]:
        fanout, theirs = _wired()
        assert fanout._channel is not None
        fanout._channel.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        sent = 0
        while fanout._control(b"C" + bytes(1000)) and not fanout._pending:
            sent += 1
        assert sent > 0 and len(fanout._pending) == 1  # the first the channel did not take
        passed, other = socket.socketpair()
        assert fanout._control(b"A" + _ADOPT.pack(7, 2), passed.fileno())
        assert fanout._control(b"Q")
        assert [m[:1] for m, _ in fanout._pending] == [b"C", b"A", b"Q"]
        heard: list[bytes] = []
        fds: list[int] = []
        theirs.settimeout(10)  # a message never sent fails the test, not hangs it
        end = time.monotonic() + 10
        while not heard or heard[-1] != b"Q":  # read: the loop's writer sends the rest
            assert time.monotonic() < end, heard[-3:]
            msg, got, _, _ = await asyncio.to_thread(socket.recv_fds, theirs, MAX_MESSAGE, 1)
            heard.append(msg)
            fds += got
        await asyncio.sleep(0.05)  # the writer's last call: nothing left, it is removed
        assert not fanout._pending
        assert fanout._loop is not None and fanout._channel is not None
        assert not fanout._loop.remove_writer(fanout._channel.fileno())
        for fd in fds:
            os.close(fd)
        _shut(theirs, passed, other, fanout._channel)
        return heard, fds

    heard, fds = asyncio.run(run())
    assert heard[:-2] == [b"C" + bytes(1000)] * (len(heard) - 2)
    assert heard[-2:] == [b"A" + _ADOPT.pack(7, 2), b"Q"] and len(fds) == 1


def test_a_channel_closed_by_the_process_closes_its_sockets_with_lost_close() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        loop = asyncio.get_running_loop()
        proc = _Proc(theirs, exits_after=None)  # not yet reaped when its channel closes
        fanout._proc = proc  # type: ignore[assignment]
        assert fanout._channel is not None
        fd = fanout._channel.fileno()
        loop.add_reader(fd, fanout._readable)  # as _start registers it
        stats = FrameStats()
        a, peer = _adopted(fanout, 7, 2, stats)
        stats.settle = fanout.settle
        waiting = loop.create_future()
        fanout._settling = {4: waiting}
        theirs.close()  # the process is gone
        fanout._readable()
        assert fanout._channel is None and fanout._ready is None and fanout.pid is None
        assert not loop.remove_reader(fd)  # no longer watched
        assert fanout.deaths.count == 1 and fanout.usable
        assert waiting.done()  # no report comes now
        assert await a.receive() == {"type": "websocket.disconnect", "code": LOST_CLOSE}
        assert not fanout._sinks and not fanout._members and not fanout._stats
        # Its duplicate lingers (open), for the close frame to go out before the reset.
        assert fanout.deaths.lingering == {a.keep} and a.keep.fileno() != -1
        peer.settimeout(5)
        data = b""
        while chunk := peer.recv(4096):  # the close frame, then the end of the stream
            data += chunk
        (frame,) = frames_of(data)
        assert Close.parse(frame.data).code == LOST_CLOSE
        assert not fanout._control(b"C")  # no process: nothing queued
        fanout._died()  # once only
        assert fanout.deaths.count == 1
        end = time.monotonic() + 10
        while None not in proc.waited:  # reaped: killed, then waited for off the loop
            assert time.monotonic() < end, proc.waited
            await asyncio.sleep(0.01)
        assert proc.waited[0] == 0.1 and proc.kills == 1
        fanout.deaths.aclose()
        peer.close()

    asyncio.run(run())


class _Proc:
    """A stand-in for the fan-out process's Popen. Once the test's side has read ``Q`` it
    sends its last end (sink 7) and closes its end of the channel; it has exited
    ``exits_after`` s after that (None: never; then only a kill ends it, and a wait with a
    timeout times out)."""

    pid = 4242

    def __init__(self, theirs: socket.socket, exits_after: float | None = 0.0) -> None:
        self.theirs = theirs
        self.exits_after = exits_after
        self.quit_at: float | None = None
        self.waited: list[float | None] = []
        self.kills = 0

    def poll(self) -> int | None:
        if self.quit_at is None and self.theirs.fileno() != -1 and b"Q" in _heard(self.theirs):
            self.theirs.send(b"G" + _CLOSE.pack(7, 1000))
            self.theirs.close()
            self.quit_at = time.monotonic()
        if self.quit_at is None or self.exits_after is None:
            return None
        return 0 if time.monotonic() >= self.quit_at + self.exits_after else None

    def wait(self, timeout: float | None = None) -> int:
        self.waited.append(timeout)
        if timeout is not None and (self.exits_after is None or self.poll() is None):
            raise subprocess.TimeoutExpired("fanoutproc", timeout)
        return 0

    def kill(self) -> None:
        self.kills += 1


def test_stopping_asks_the_process_to_close_its_sockets_and_waits_for_it_to_exit() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        proc = _Proc(theirs, exits_after=0.5)  # well within STOP_WAIT: not killed
        fanout._proc = proc  # type: ignore[assignment]
        a, p1 = _adopted(fanout, 7, 2, FrameStats())
        b, p2 = _adopted(fanout, 8, 2, FrameStats())
        await fanout.aclose()
        assert proc.quit_at is not None and proc.kills == 0 and proc.waited[-1] == STOP_WAIT
        assert await a.receive() == {"type": "websocket.disconnect", "code": 1000}  # its G
        # One the process did not end (it exited first) is closed here, as at a death.
        assert await b.receive() == {"type": "websocket.disconnect", "code": LOST_CLOSE}
        assert fanout.deaths.count == 0  # stopped, not dead: no restart counted
        assert fanout.deaths.stopping and not fanout._sinks and fanout._channel is None
        assert a.keep.fileno() == -1 and b.keep.fileno() == -1
        assert not fanout.deaths.lingering
        _shut(p1, p2)

    asyncio.run(run())


def test_a_process_that_does_not_stop_is_killed_and_waited_for_at_most_stop_wait(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(fanout_module, "STOP_WAIT", 0.2)

    async def run() -> None:
        fanout, theirs = _wired()
        proc = _Proc(theirs, exits_after=None)
        fanout._proc = proc  # type: ignore[assignment]
        a, peer = _adopted(fanout, 8, 2, FrameStats())
        await fanout.aclose()  # the wait after the kill times out: the stop goes on
        assert proc.quit_at is not None and proc.kills >= 1
        assert 0.2 in proc.waited
        assert await a.receive() == {"type": "websocket.disconnect", "code": LOST_CLOSE}
        assert fanout._channel is None and fanout.deaths.count == 0
        assert a.keep.fileno() == -1 and not fanout.deaths.lingering
        peer.close()

    asyncio.run(run())


@pytest.mark.parametrize("pythonpath", [None, "/elsewhere"])
def test_a_socket_handed_to_a_real_fanout_process_is_served_there_until_it_stops(
    pythonpath: str | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    # ``python -m server.fanoutproc`` started as ``hrn serve`` starts it; the client's TCP
    # connection played by a socketpair: the frames it reads can only come from the process.
    # Its waits lengthened: on a loaded machine (a mutation run, niced) the process may
    # take seconds to start or to exit, and a kill would be another test's case.
    monkeypatch.setattr(fanout_module, "READY_WAIT", 60.0)
    monkeypatch.setattr(fanout_module, "STOP_WAIT", 60.0)
    monkeypatch.setattr(fanout_module, "SETTLE_WAIT", 60.0)
    if pythonpath is None:
        monkeypatch.delenv("PYTHONPATH", raising=False)
    else:
        monkeypatch.setenv("PYTHONPATH", pythonpath)
    # The process imports this tree's server package, whatever the directory or path.
    root = str(Path(fanout_module.__file__).resolve().parent.parent)
    expected = root if pythonpath is None else f"{root}{os.pathsep}{pythonpath}"

    async def run(fanout: Fanout) -> None:
        assert fanout.pid is None
        assert await fanout._started()  # it says it serves
        assert fanout.pid is not None and fanout._proc is not None
        assert await fanout._started()  # the same process, not another
        with open(f"/proc/{fanout.pid}/cmdline", "rb") as f:
            argv = f.read().split(b"\0")
        assert argv[1:3] == [b"-m", b"server.fanoutproc"]
        assert [float(x) for x in argv[4:7]] == [FRAME_LATENCY_BIN, FRAME_LATENCY_BINS, REPORT]
        with open(f"/proc/{fanout.pid}/environ", "rb") as f:
            env = dict(v.split(b"=", 1) for v in f.read().split(b"\0") if b"=" in v)
        assert env[b"PYTHONPATH"] == expected.encode()
        conn, peer = socket.socketpair()
        stats = FrameStats()
        assert fanout._control(b"A" + _ADOPT.pack(7, 2), conn.fileno())
        adopted, spare = _adopted(fanout, 7, 2, stats)
        adopted.keep.close()
        spare.close()
        adopted.keep = conn
        stats.settle = fanout.settle  # as adopt sets it
        wire = text_frame(b'{"type":"frame","k":3}')
        fanout._publisher(2)(wire, time.monotonic())
        peer.settimeout(60)
        got = b""
        while len(got) < len(wire):
            got += await asyncio.to_thread(peer.recv, 4096)
        assert got == wire
        peer.sendall(client_frame(Opcode.TEXT, b'{"type":"ping","id":1}'))
        assert await asyncio.wait_for(adopted.receive(), 60) == {
            "type": "websocket.receive",
            "text": '{"type":"ping","id":1}',
        }
        out = await asyncio.to_thread(stats.result, [adopted.client])  # settles first
        assert out["frames_by_role"]["observer"] == {"offered": 1, "sent": 1, "dropped": 0}
        assert stats.latency.total == 1
        proc = fanout._proc
        await fanout.aclose()
        assert proc.returncode == 0 and fanout.pid is None and fanout.deaths.count == 0
        # The process ended the connection as it was (no close frame: 1006) and said so.
        assert await adopted.receive() == {"type": "websocket.disconnect", "code": 1006}
        assert conn.fileno() == -1
        assert await asyncio.to_thread(peer.recv, 4096) == b""
        peer.close()

    async def main() -> None:
        fanout = Fanout()
        try:
            await run(fanout)
        finally:
            await fanout.aclose()  # a failed run's process too

    asyncio.run(main())


def test_a_process_that_cannot_start_leaves_observers_on_the_loop_for_good(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    made: list[socket.socket] = []
    pair = socket.socketpair

    def socketpair(*args: Any) -> tuple[socket.socket, socket.socket]:
        ends = pair(*args)
        if socket.SOCK_SEQPACKET in args:  # the channel (not the event loop's own pair)
            made.extend(ends)
        return ends

    def popen(*args: Any, **kw: Any) -> Any:
        raise OSError("no such interpreter")

    monkeypatch.setattr(fanout_module.socket, "socketpair", socketpair)
    monkeypatch.setattr(fanout_module.subprocess, "Popen", popen)

    async def run() -> None:
        fanout = Fanout()
        assert not await fanout._started()
        assert fanout._channel is None and fanout.pid is None and not fanout.usable
        assert [s.fileno() for s in made] == [-1, -1]  # both ends closed
        assert not await fanout._started()  # not tried again
        assert len(made) == 2

    asyncio.run(run())


def test_a_send_the_channel_refuses_for_good_is_the_processs_death() -> None:
    async def run() -> None:
        fanout, theirs = _wired()
        a, peer = _adopted(fanout, 7, 2, FrameStats())
        theirs.close()  # gone, its end not yet read here: the next send fails (EPIPE)
        assert not fanout._control(b"C" + _SINK.pack(7))  # not queued: nothing to send to
        assert fanout._channel is None and not fanout._pending and fanout.deaths.count == 1
        fanout._publisher(2)(text_frame(b"f"), 1.0)  # nothing to publish to, nothing counted
        assert a.client.frames_offered == 0
        assert await a.receive() == {"type": "websocket.disconnect", "code": LOST_CLOSE}
        fanout.deaths.aclose()
        peer.close()

    asyncio.run(run())


def test_a_process_that_does_not_say_it_serves_in_ready_wait_adopts_nobody(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(fanout_module, "READY_WAIT", 0.05)

    async def run() -> None:
        fanout, theirs = _wired()  # its H never comes
        fanout._proc = _Proc(theirs)  # type: ignore[assignment]
        assert not await asyncio.wait_for(fanout._started(), 10)
        theirs.send(b"H")  # late: the next observer is adopted
        fanout._readable()
        assert await asyncio.wait_for(fanout._started(), 10)
        _shut(theirs, fanout._channel)

    asyncio.run(run())


def test_one_message_the_full_channel_did_not_take_goes_once_it_has_room() -> None:
    async def run() -> int:
        fanout, theirs = _wired()
        assert fanout._channel is not None
        fanout._channel.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        sent = 0
        while fanout._control(b"C" + bytes(1000)) and not fanout._pending:
            sent += 1
        theirs.settimeout(10)  # the one queued must come without another message after it
        for _ in range(sent + 1):
            assert len(await asyncio.to_thread(theirs.recv, MAX_MESSAGE)) == 1001
        _shut(theirs, fanout._channel)
        return sent

    assert asyncio.run(run()) > 0


class _Failing(socket.socket):
    """A channel whose read fails (not for want of data): a reset."""

    def recv_into(self, *args: Any, **kw: Any) -> int:
        raise ConnectionResetError("reset")


def test_a_channel_whose_read_fails_is_the_processs_death() -> None:
    async def run() -> None:
        fanout = Fanout()
        fanout._channel, fanout._loop = (
            _Failing(socket.AF_UNIX, socket.SOCK_SEQPACKET),
            (asyncio.get_running_loop()),
        )
        a, peer = _adopted(fanout, 7, 2, FrameStats())
        fanout._readable()
        assert fanout._channel is None and fanout.deaths.count == 1
        assert await a.receive() == {"type": "websocket.disconnect", "code": LOST_CLOSE}
        fanout.deaths.aclose()
        peer.close()

    asyncio.run(run())


def test_a_stop_with_no_process_ever_started_does_nothing() -> None:
    fanout = Fanout()
    asyncio.run(fanout.aclose())
    assert fanout.pid is None and fanout._channel is None and fanout.deaths.count == 0
