"""The fan-out process without a server (server/fanoutproc.py): a sink's framing,
newest-only slot, control queue and close, and its main loop over real socketpairs."""

from __future__ import annotations

import selectors
import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from websockets.frames import Close, Frame, Opcode
from websockets.protocol import State
from websockets.server import ServerProtocol
from websockets.streams import StreamReader

from server import fanoutproc
from server.fanoutproc import (
    _ADOPT,
    _CLOSE,
    _FRAME,
    _SINK,
    CLOSE_WAIT,
    CREDIT,
    MAX_CLIENT_MESSAGE,
    REPORT,
    Fanout,
    Latency,
    Sink,
)
from server.framestats import FRAME_LATENCY_BIN
from server.wire import text_frame


def frames_of(data: bytes) -> list[Frame]:
    """The unmasked frames a server wrote, parsed as a client would."""
    reader = StreamReader()
    reader.feed_data(data)
    out: list[Frame] = []
    while reader.buffer:
        parser = Frame.parse(reader.read_exact, mask=False)
        try:
            while True:
                next(parser)
        except StopIteration as done:
            out.append(done.value)
    return out


def client_frame(opcode: Opcode, data: bytes) -> bytes:
    """A frame as a client sends it (masked)."""
    return Frame(opcode, data).serialize(mask=True, extensions=[])


def read_all(sock: socket.socket) -> bytes:
    sock.setblocking(False)
    out = b""
    while True:
        try:
            chunk = sock.recv(1 << 20)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def take(sock: socket.socket, n: int) -> bytes:
    """Exactly n bytes from a (blocking, timed-out) socket."""
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        assert chunk, f"the socket closed after {len(out)} of {n} bytes"
        out += chunk
    return out


@pytest.fixture(autouse=True)
def _closed(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every socketpair a test makes is closed after it, whether it passed or not."""
    made: list[socket.socket] = []
    real = socket.socketpair

    def pair(*args: Any, **kwargs: Any) -> tuple[socket.socket, socket.socket]:
        ends = real(*args, **kwargs)
        made.extend(ends)
        return ends

    monkeypatch.setattr(socket, "socketpair", pair)
    yield
    for end in made:
        end.close()


@pytest.fixture
def pair() -> Iterator[tuple[Sink, socket.socket]]:
    ours, peer = socket.socketpair()
    sink = Sink(ours, 1, 7)
    yield sink, peer
    sink.finish()
    peer.close()


def latency() -> Latency:
    return Latency(FRAME_LATENCY_BIN, 99)


# -- Sink ---------------------------------------------------------------------------------


def test_a_frame_goes_out_at_once_and_is_counted(pair: tuple[Sink, socket.socket]) -> None:
    sink, peer = pair
    lat = latency()
    sink.offer(text_frame(b'{"k":1}'), time.monotonic() - 0.001, lat)
    (frame,) = frames_of(read_all(peer))
    assert (frame.opcode, frame.data, frame.fin) == (Opcode.TEXT, b'{"k":1}', True)
    assert (sink.offered, sink.sent, sink.dropped) == (1, 1, 0)
    ((b, count),) = lat.bins.items()
    assert count == 1 and lat.largest >= 0.001
    assert b == int(lat.largest / FRAME_LATENCY_BIN) >= 20
    sink.offer(text_frame(b"{}"), time.monotonic() - 1.0, lat)  # past the last bin
    assert lat.bins[99] == 1 and lat.largest >= 1.0


def test_a_slow_client_gets_the_frame_begun_then_only_the_newest() -> None:
    ours, peer = socket.socketpair()
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    sink, lat = Sink(ours, 1, 7), latency()
    big = [text_frame(bytes([0x61 + k]) * 50_000) for k in range(4)]
    for k, wire in enumerate(big):  # the first fills the socket; 1, 2 wait in turn; 3 wins
        sink.offer(wire, time.monotonic(), lat)
        assert sink.busy
        assert sink.frame is (None if k == 0 else wire)
    assert (sink.offered, sink.sent, sink.dropped) == (4, 0, 2)
    got = b""
    while sink.busy or sink.frame is not None:
        got += read_all(peer)
        sink.flush(lat)
    got += read_all(peer)
    assert [f.data[:1] for f in frames_of(got)] == [b"a", b"d"]
    assert (sink.sent, sink.dropped) == (2, 2)
    sink.finish()
    peer.close()


def full() -> tuple[Sink, socket.socket, Latency]:
    """A sink whose socket took only part of a first frame (``b"big"`` x 20,000)."""
    ours, peer = socket.socketpair()
    ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    sink, lat = Sink(ours, 1, 7), latency()
    sink.offer(text_frame(b"big" * 20_000), 0.0, lat)
    assert sink.owed
    return sink, peer, lat


def drain(sink: Sink, peer: socket.socket, lat: Latency) -> list[Frame]:
    got = b""
    while sink.busy or sink.frame is not None:
        got += read_all(peer)
        sink.flush(lat)
    return frames_of(got + read_all(peer))


def test_control_messages_are_never_dropped_and_go_before_the_slot() -> None:
    sink, peer, lat = full()
    sink.offer(text_frame(b"f1"), 0.0, lat)
    sink.control(text_frame(b"status"), lat)
    sink.control(text_frame(b"error"), lat)
    sink.offer(text_frame(b"f2"), 0.0, lat)
    got = [bytes(f.data[:6]) for f in drain(sink, peer, lat)]
    assert got == [b"bigbig", b"status", b"error", b"f2"]
    assert (sink.offered, sink.sent, sink.dropped) == (3, 2, 1)
    sink.finish()
    peer.close()


def test_a_close_goes_after_the_queue_and_then_nothing() -> None:
    sink, peer, lat = full()
    sink.control(text_frame(b"status"), lat)
    sink.offer(text_frame(b"f1"), 0.0, lat)  # in the slot: not sent after the close
    sink.close(1000, "trial finished", lat, time.monotonic())
    sink.offer(text_frame(b"f2"), 0.0, lat)
    sink.control(text_frame(b"late"), lat)
    got = drain(sink, peer, lat)
    assert [f.opcode for f in got] == [Opcode.TEXT, Opcode.TEXT, Opcode.CLOSE]
    assert got[1].data == b"status"
    assert Close.parse(got[-1].data) == Close(1000, "trial finished")
    assert not sink.done  # waits for the reply
    sink.received(client_frame(Opcode.CLOSE, Close(1000, "").serialize()))
    assert sink.done and sink.code == 1000
    sink.finish()
    peer.close()


def test_a_clients_messages_pings_and_close_are_answered_here(
    pair: tuple[Sink, socket.socket],
) -> None:
    sink, peer = pair
    lat = latency()
    text = client_frame(Opcode.TEXT, b'{"type":"ping"}')
    assert sink.received(text[:3]) == []  # half a frame: nothing yet
    assert sink.received(text[3:] + client_frame(Opcode.PING, b"p")) == [
        (False, b'{"type":"ping"}')
    ]
    first = Frame(Opcode.BINARY, b"ab", fin=False).serialize(mask=True, extensions=[])
    assert sink.received(first + client_frame(Opcode.CONT, b"cd")) == [(True, b"abcd")]
    sink.received(client_frame(Opcode.CLOSE, Close(1001, "bye").serialize()))
    sink.flush(lat)
    got = frames_of(read_all(peer))
    assert [(f.opcode, f.data) for f in got[:1]] == [(Opcode.PONG, b"p")]
    assert got[1].opcode is Opcode.CLOSE and sink.eof and sink.done and sink.code == 1001


# -- the main loop --------------------------------------------------------------------------


class Running:
    """``Fanout.run`` in a thread, on one end of a SEQPACKET pair (the other: ``api``)."""

    def __init__(self) -> None:
        self.api, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.api.settimeout(5)
        self.fanout = Fanout(theirs, FRAME_LATENCY_BIN, 100)
        self.thread = threading.Thread(target=self.fanout.run, daemon=True)
        self.thread.start()
        assert self.api.recv(100) == b"H"  # serving: the first message

    def adopt(self, sink: int, key: int) -> socket.socket:
        ours, peer = socket.socketpair()
        socket.send_fds(self.api, [b"A" + _ADOPT.pack(sink, key)], [ours.fileno()])
        ours.close()
        peer.settimeout(5)
        return peer

    def until(self, kind: bytes) -> bytes:
        while True:
            message = self.api.recv(1 << 20)
            assert message, "the fan-out loop ended"
            if message[:1] == kind:
                return message

    def stop(self) -> None:
        if self.api.fileno() >= 0:
            self.api.send(b"Q")
            self.thread.join(5)
            self.api.close()
        self.fanout.channel.close()
        self.fanout.selector.close()


def test_the_loop_writes_each_trials_frame_to_its_sockets_only_and_reports() -> None:
    run = Running()
    try:
        a, b, other = run.adopt(1, 10), run.adopt(2, 10), run.adopt(3, 11)
        wire = text_frame(b'{"type":"frame","k":5}')
        run.api.send(b"F" + _FRAME.pack(10, time.monotonic()) + wire)
        run.api.send(b"C" + _SINK.pack(2) + text_frame(b"status"))
        assert take(a, len(wire)) == wire
        status = text_frame(b"status")
        assert take(b, len(wire) + len(status)) == wire + status
        a.send(client_frame(Opcode.TEXT, b"hi"))
        assert run.until(b"R")[1:] == struct.pack("!IB", 1, 0) + b"hi"
        report = run.until(b"S")
        (n,) = struct.unpack_from("!I", report, 1)
        counts = {struct.unpack_from("!IIII", report, 5 + 16 * i)[0]: i for i in range(n)}
        assert sorted(counts) == [1, 2]  # socket 3 (trial 11) got nothing
        for i in range(n):
            _, offered, sent, dropped = struct.unpack_from("!IIII", report, 5 + 16 * i)
            assert (offered, sent, dropped) == (1, 1, 0)
        (keys,) = struct.unpack_from("!I", report, 5 + 16 * n)
        key, largest, bins = struct.unpack_from("!IdI", report, 9 + 16 * n)
        pairs = [struct.unpack_from("!II", report, 25 + 16 * n + 8 * i) for i in range(bins)]
        assert (keys, key, sum(c for _, c in pairs)) == (1, 10, 2)  # both sockets' frames
        assert largest >= max(b for b, _ in pairs) * FRAME_LATENCY_BIN
        run.api.send(b"X" + _CLOSE.pack(1, 1000) + b"done")
        assert frames_of(take(a, 8))[0].opcode is Opcode.CLOSE
        a.send(client_frame(Opcode.CLOSE, Close(1000, "").serialize()))
        assert run.until(b"G") == b"G" + _CLOSE.pack(1, 1000)
        assert a.recv(100) == b""  # shut down
        other.close()  # the client goes: its end comes back with 1006
        assert run.until(b"G") == b"G" + _CLOSE.pack(3, 1006)
        run.stop()
        assert not run.thread.is_alive()
        assert b.recv(100) == b""  # Q: every socket closed
    finally:
        run.stop()
        for peer in (a, b, other):
            peer.close()


def test_a_client_is_read_only_while_the_api_has_credit_for_its_messages() -> None:
    run = Running()
    peer = run.adopt(1, 10)
    try:
        peer.sendall(b"".join(client_frame(Opcode.TEXT, b"%d" % i) for i in range(CREDIT + 5)))
        got = [run.until(b"R")[6:] for _ in range(CREDIT)]
        assert got == [b"%d" % i for i in range(CREDIT)]
        end = time.monotonic() + 5
        while run.fanout.sinks[1].watched & selectors.EVENT_READ:  # no credit: not read
            assert time.monotonic() < end
            time.sleep(0.01)
        sink = run.fanout.sinks[1]
        assert sink.credit == 0 and len(sink.inbox) == 5  # read at once, not relayed
        run.api.send(b"M" + _ADOPT.pack(1, 5))
        assert [run.until(b"R")[6:] for _ in range(5)] == [b"%d" % i for i in range(32, 37)]
        end = time.monotonic() + 5
        # Spent, nothing held. (The process's thread relays a message before it takes its
        # credit: read all three until they settle, as a CI run once caught it in between.)
        while sink.watched & selectors.EVENT_READ or sink.inbox or sink.credit:
            assert time.monotonic() < end, (sink.watched, len(sink.inbox), sink.credit)
            time.sleep(0.01)
        run.api.send(b"M" + _ADOPT.pack(1, 3))  # credit given back adds up
        run.api.send(b"M" + _ADOPT.pack(1, 2))
        peer.sendall(b"".join(client_frame(Opcode.TEXT, b"x%d" % i) for i in range(5)))
        assert [run.until(b"R")[6:] for _ in range(5)] == [b"x%d" % i for i in range(5)]
    finally:
        run.stop()
        peer.close()


def test_a_sink_parses_with_an_open_protocol() -> None:
    # The adopted socket is past its handshake: the parser starts OPEN, as a server's.
    protocol = ServerProtocol(state=State.OPEN)
    protocol.receive_data(client_frame(Opcode.TEXT, b"x"))
    (event,) = protocol.events_received()
    assert isinstance(event, Frame) and event.data == b"x"


def test_a_frame_only_dropped_into_the_slot_is_still_reported() -> None:
    sink, _, lat = full()
    sink.reported = True  # as just after a report
    sink.offer(text_frame(b"f1"), 0.0, lat)
    sink.offer(text_frame(b"f2"), 0.0, lat)  # f1 dropped: nothing sent since the report
    assert not sink.reported and (sink.offered, sink.dropped) == (3, 1)


def test_a_control_or_close_finishing_a_frame_times_it() -> None:
    for act in ("control", "close"):
        ours, peer = socket.socketpair()
        sink, lat = Sink(ours, 1, 7), latency()
        sink.owed, sink.owed_at = b"\x81\x01x", time.monotonic()  # the rest of a frame
        if act == "control":
            sink.frame, sink.frame_at = text_frame(b"f1"), time.monotonic()
            sink.control(text_frame(b"status"), lat)
            assert [f.data for f in frames_of(read_all(peer))] == [b"x", b"status", b"f1"]
            assert (sink.sent, sum(lat.bins.values())) == (2, 2)
        else:
            sink.close(4001, "", lat, time.monotonic())
            assert (sink.sent, sum(lat.bins.values())) == (1, 1), act


def test_after_the_clients_close_or_our_own_nothing_more_is_queued() -> None:
    ours, _ = socket.socketpair()
    sink, lat = Sink(ours, 1, 7), latency()
    sink.received(client_frame(Opcode.CLOSE, Close(1000, "").serialize()))
    assert sink.eof and not sink.closed and sink.close_by is None
    queued = list(sink.controls)  # the close reply
    sink.offer(text_frame(b"f"), 0.0, lat)
    sink.control(text_frame(b"late"), lat)
    sink.close(1000, "again", lat, 0.0)
    assert list(sink.controls) == queued and sink.frame is None and sink.offered == 0
    ours2, _ = socket.socketpair()
    closing = Sink(ours2, 2, 7)
    now = time.monotonic()
    closing.close(4001, "bye", lat, now)
    assert closing.close_by == pytest.approx(now + CLOSE_WAIT) and closing.code == 4001
    before = list(closing.controls)
    closing.close(4002, "twice", lat, now + 1)
    closing.offer(text_frame(b"f"), 0.0, lat)
    assert list(closing.controls) == before and closing.code == 4001 and closing.offered == 0


def test_a_message_after_a_ping_in_the_same_read_is_kept(pair: tuple[Sink, socket.socket]) -> None:
    sink, _ = pair
    data = client_frame(Opcode.PING, b"p") + client_frame(Opcode.TEXT, b"after")
    assert sink.received(data) == [(False, b"after")]


def test_a_client_message_over_the_limit_fails_its_connection_with_1009(
    pair: tuple[Sink, socket.socket],
) -> None:
    sink, peer = pair
    lat = latency()
    assert sink.received(client_frame(Opcode.TEXT, b"x" * (MAX_CLIENT_MESSAGE + 1))) == []
    sink.flush(lat)
    (close,) = frames_of(read_all(peer))
    assert close.opcode is Opcode.CLOSE and Close.parse(close.data).code == 1009
    assert sink.eof and sink.done


# -- the main loop's steps, called here in turn (no thread) --------------------------------


class Stepped:
    """A ``Fanout`` on one end of a SEQPACKET pair (the other: ``api``), not running: each
    test sends what the API would and calls ``_from_api`` itself."""

    def __init__(self, bins: int = 100) -> None:
        self.api, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.api.setblocking(False)
        self.fanout = Fanout(theirs, FRAME_LATENCY_BIN, bins)

    def adopt(self, sink: int, key: int) -> socket.socket:
        return self.adopt_with(sink, key, 0)[0]

    def adopt_with(
        self, sink: int, key: int, extra: int
    ) -> tuple[socket.socket, list[socket.socket]]:
        """Adopt a socket passed with ``extra`` more: its peer, and theirs."""
        ours, peer = socket.socketpair()
        more = [socket.socketpair() for _ in range(extra)]
        fds = [ours.fileno(), *(a.fileno() for a, _ in more)]
        socket.send_fds(self.api, [b"A" + _ADOPT.pack(sink, key)], fds)
        ours.close()
        for a, _ in more:
            a.close()
        self.fanout._from_api()
        peer.settimeout(5)
        return peer, [b for _, b in more]

    def said(self) -> list[bytes]:
        """What the fan-out sent the API since the last look."""
        out = []
        while True:
            try:
                out.append(self.api.recv(1 << 20))
            except BlockingIOError:
                return out

    def close(self) -> None:
        for sink in list(self.fanout.sinks.values()):
            sink.finish()
        self.api.close()
        self.fanout.channel.close()
        self.fanout.selector.close()


def test_asked_to_report_it_reports_then_answers_with_the_number() -> None:
    s = Stepped()
    try:
        peer = s.adopt(1, 10)
        wire = text_frame(b'{"type":"frame"}')
        s.api.send(b"F" + _FRAME.pack(10, time.monotonic()) + wire)
        s.api.send(b"P" + _SINK.pack(77))
        s.fanout._from_api()
        report, answer = s.said()
        assert report[:1] == b"S" and struct.unpack_from("!IIIII", report, 1) == (1, 1, 1, 1, 0)
        assert answer == b"Y" + _SINK.pack(77)
        assert take(peer, len(wire)) == wire
        s.api.send(b"P" + _SINK.pack(78))  # nothing new: the answer alone
        s.fanout._from_api()
        assert s.said() == [b"Y" + _SINK.pack(78)]
    finally:
        s.close()


def test_an_adoption_keeps_one_socket_and_closes_any_other_passed() -> None:
    s = Stepped()
    try:
        peers = s.adopt_with(1, 10, 2)[1]
        assert list(s.fanout.sinks) == [1]
        for other in peers:  # every copy of their ends closed: they read the end
            other.setblocking(False)
            assert other.recv(10) == b""
    finally:
        s.close()


def test_a_trials_latency_bins_end_with_the_last_of_the_bins_given() -> None:
    s = Stepped(bins=100)
    try:
        s.adopt(1, 10)
        lat = s.fanout.latency[10]
        lat.add(1e3)  # far beyond the bins: the last, open-ended one
        assert lat.bins == {99: 1}
    finally:
        s.close()


@pytest.mark.parametrize("how", ["closed", "broken"])
def test_the_api_process_gone_ends_the_loop(how: str) -> None:
    s = Stepped()
    try:
        # Its end closed (a read of nothing), or the channel failing (an OSError).
        (s.api if how == "closed" else s.fanout.channel).close()
        s.fanout._from_api()
        assert s.fanout.running is False
    finally:
        s.api.close()
        s.fanout.channel.close()
        s.fanout.selector.close()


def test_a_close_the_client_never_answers_ends_its_socket_when_overdue() -> None:
    s = Stepped()
    try:
        peer = s.adopt(1, 10)
        s.api.send(b"X" + _CLOSE.pack(1, 1000) + b"bye")
        s.fanout._from_api()
        sink = s.fanout.sinks[1]
        assert sink.close_by is not None
        s.fanout._closing_overdue(sink.close_by - 0.5)  # not yet
        assert 1 in s.fanout.sinks
        s.fanout._closing_overdue(sink.close_by)  # now: ended, its end told
        assert 1 not in s.fanout.sinks and sink.closed
        assert s.said()[-1] == b"G" + _CLOSE.pack(1, 1000)
        peer.close()
    finally:
        s.close()


@pytest.mark.parametrize("kind", [b"C", b"X"])
def test_a_control_or_close_after_a_frame_waiting_in_the_slot_times_that_frame(
    kind: bytes,
) -> None:
    # A frame partly written, a newer one in the slot; the client reads; the next control
    # writes the rest, itself and the slot's frame (both timed); a close, the rest and
    # itself (the slot's frame is not sent after a close).
    s = Stepped()
    try:
        peer = s.adopt(1, 10)
        sink = s.fanout.sinks[1]
        sink.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        big = text_frame(b"x" * 50_000)
        for _ in range(2):
            s.api.send(b"F" + _FRAME.pack(10, time.monotonic()) + big)
        s.fanout._from_api()
        assert sink.owed and sink.frame is not None  # one begun, one waiting
        sink.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 21)
        peer.setblocking(False)
        read_all(peer)
        body = _SINK.pack(1) + text_frame(b"status") if kind == b"C" else _CLOSE.pack(1, 1000)
        s.api.send(kind + body)
        s.fanout._from_api()
        assert not sink.owed and sink.frame is None
        assert sum(s.fanout.latency[10].bins.values()) == (2 if kind == b"C" else 1)
    finally:
        s.close()


def _report(message: bytes) -> tuple[dict[int, tuple[int, int, int]], dict[int, float]]:
    """An ``S`` message: counts by socket, and the largest latency by trial."""
    assert message[:1] == b"S"
    (n,) = struct.unpack_from("!I", message, 1)
    counts = {}
    for i in range(n):
        sid, *c = struct.unpack_from("!IIII", message, 5 + 16 * i)
        counts[sid] = (c[0], c[1], c[2])
    at = 5 + 16 * n
    (keys,) = struct.unpack_from("!I", message, at)
    at += 4
    largest = {}
    for _ in range(keys):
        key, big, bins = struct.unpack_from("!IdI", message, at)
        largest[key] = big
        at += 16 + 8 * bins
    return counts, largest


def test_reports_count_from_the_last_and_ends_leave_the_rest_of_the_trial_alone() -> None:
    s = Stepped()
    try:
        a, b, c = s.adopt(1, 10), s.adopt(2, 10), s.adopt(3, 11)
        one, two = s.fanout.sinks[1], s.fanout.sinks[2]
        wire = text_frame(b'{"type":"frame"}')
        s.api.send(b"F" + _FRAME.pack(10, time.monotonic()) + wire)
        s.api.send(b"P" + _SINK.pack(1))
        s.fanout._from_api()
        report, _ = s.said()
        counts, largest = _report(report)
        assert counts == {1: (1, 1, 0), 2: (1, 1, 0)} and list(largest) == [10]
        s.api.send(b"F" + _FRAME.pack(10, time.monotonic()) + wire)
        s.api.send(b"P" + _SINK.pack(2))
        s.fanout._from_api()
        report, _ = s.said()
        counts, largest = _report(report)
        assert counts == {1: (1, 1, 0), 2: (1, 1, 0)}  # since the last report only
        assert 0 <= largest[10] < 0.5  # this report's frames, from zero
        take(a, 2 * len(wire))
        a.close()  # the client goes: its socket ends, the trial's other stays
        s.fanout._readable(one)
        assert list(s.fanout.sinks) == [2, 3] and one.closed and not one.watched
        assert s.fanout.by_key == {10: [two], 11: [s.fanout.sinks[3]]}
        assert one.sock not in [k.fileobj for k in s.fanout.selector.get_map().values()]
        assert 10 in s.fanout.latency and 11 in s.fanout.latency
        assert s.said() == [b"G" + _CLOSE.pack(1, 1006)]  # its counts were all reported
        s.api.send(b"F" + _FRAME.pack(10, time.monotonic()) + wire)
        s.fanout._from_api()
        b.close()  # the trial's last socket: its counts, then its end; the trial forgotten
        s.fanout._readable(two)
        ended = s.said()
        assert [m[:1] for m in ended] == [b"S", b"G"] and _report(ended[0])[0] == {2: (1, 1, 0)}
        assert s.fanout.by_key == {11: [s.fanout.sinks[3]]} and list(s.fanout.latency) == [11]
        s.fanout._end(two)  # once only
        assert s.said() == []
        c.close()
    finally:
        s.close()


@pytest.mark.parametrize(
    ("args", "every"), [(["1000.0", "10", "60.0"], 60.0), (["1000.0", "10"], REPORT)]
)
def test_main_serves_the_channel_named_with_the_bins_and_report_period_given(
    args: list[str], every: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    # ``python -m server.fanoutproc FD BIN_WIDTH BINS [REPORT]`` called in this process: the
    # API's Q already waiting, so its loop says it serves, reads Q and returns.
    made: list[Fanout] = []

    class Kept(Fanout):
        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            made.append(self)

    monkeypatch.setattr(fanoutproc, "Fanout", Kept)
    api, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    fresh = api.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    fd = theirs.detach()
    api.send(b"Q")
    try:
        assert fanoutproc.main([str(fd), *args]) == 0
        (f,) = made
        assert f.channel.fileno() == fd
        assert (f.width, f.last, f.every) == (1000.0, 9, every)
        # Its receive buffer enlarged (to MAX_MESSAGE * 4, as far as the kernel allows).
        assert f.channel.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) > fresh
        api.settimeout(5)
        assert api.recv(64) == b"H"
    finally:
        api.close()
        for f in made:
            f.channel.close()
            f.selector.close()
