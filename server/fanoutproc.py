"""The fan-out process: writes the observers' frames, so that the API process does not.

Started by the API process (``server.fanout.Fanout``) as ``python -m server.fanoutproc FD``,
FD being its end of a ``SOCK_SEQPACKET`` Unix socketpair: one datagram per message, in
order, never merged. The API process hands it an observer's socket once the websocket
handshake, the hello and the first frame are through (``A``, the socket passed with
SCM_RIGHTS); from then on this process is the only one that writes to or reads from it.
Each display tick the API sends each trial's observer frame once (``F``: the websocket
frame's bytes, ``server.wire.text_frame``), and this process writes it to every socket of
that trial: at once when nothing is owed to it, else into its one frame slot, newest only
(a slow client skips frames, never builds a queue: ``server.broadcast.Client``'s rule).
Control messages (``C``: status, error, pong) are never dropped and go before the slot's
frame; a close (``X``) goes after them. What a client sends is parsed here (websockets'
sans-I/O protocol: it answers a websocket ping and the closing handshake) and its messages
are relayed to the API process (``R``), which answers them as for any client.

Messages, API -> here (``!`` network order)::

    A  sink:I key:I               + the socket (SCM_RIGHTS): adopt it for trial ``key``
    F  key:I at:d  frame bytes    the frame of trial ``key``, encoded at ``at`` (monotonic)
    C  sink:I      frame bytes    a control message for one socket (never dropped)
    X  sink:I code:H reason       close that socket after what is queued for it
    M  sink:I n:I                 its handler took n more of the messages relayed (credit)
    P  seq:I                      report now, then answer ``Y``
    Q                             close every socket and exit

here -> API::

    H                             serving (the first message)
    R  sink:I binary:B  data      a message the client sent
    G  sink:I code:H              the socket is closed (the code it closed with)
    S  sinks:I (sink:I offered:I sent:I dropped:I)*  keys:I (key:I largest:d n:I
       (bin:I count:I)*n)*        frame counts and latency bins since the last report
    Y  seq:I                      every count up to ``P seq`` is reported (the ``S`` before)

Frame latency is binned here (``server.framestats``' bins, given on the command line) and
reported every ``REPORT`` s (the command line's, by default ``REPORT``), before a socket's
``G``, so that its last counts arrive before its end, and when asked (``P``): a trial's
final timing is taken after such a report (``server.fanout.Fanout.settle``), not up to
``REPORT`` s of frames behind.
"""

from __future__ import annotations

import contextlib
import os
import selectors
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable

from websockets.frames import Frame, Opcode
from websockets.protocol import State
from websockets.server import ServerProtocol

#: Seconds between two frame-count reports to the API process.
REPORT = 0.25
#: Seconds a closing socket waits for the client's close reply before it is dropped.
CLOSE_WAIT = 1.0
#: The largest message on the channel (bytes): both ends' receive buffer.
MAX_MESSAGE = 1 << 20
#: The largest message a client may send (bytes; more fails its connection with 1009).
MAX_CLIENT_MESSAGE = 1 << 16
#: Most messages of one client relayed to the API process and not yet taken by its handler
#: (``M`` gives them back); then this client's socket is not read (TCP slows it, as
#: uvicorn's pause until the app has taken a message does).
CREDIT = 32
#: What goes wrong in the fan-out process: the socket is closed with this (internal error).
ERROR_CLOSE = 1011
#: A connection that ended without a close frame.
ABNORMAL_CLOSE = 1006

_SINK = struct.Struct("!I")
_ADOPT = struct.Struct("!II")
_FRAME = struct.Struct("!Id")
_CLOSE = struct.Struct("!IH")
_RECV = struct.Struct("!IB")
_COUNTS = struct.Struct("!IIII")
_KEY = struct.Struct("!IdI")
_BIN = struct.Struct("!II")


class Latency:
    """One trial's frame latency since the last report: counts by bin (``width`` s each,
    the bin ``last`` open-ended, as ``server.histogram``), and the largest (s)."""

    __slots__ = ("bins", "largest", "last", "width")

    def __init__(self, width: float, last: int) -> None:
        self.width, self.last = width, last
        self.bins: dict[int, int] = {}
        self.largest = 0.0

    def add(self, seconds: float) -> None:
        b = int(seconds / self.width)
        if b > self.last:
            b = self.last
        self.bins[b] = self.bins.get(b, 0) + 1
        if seconds > self.largest:
            self.largest = seconds


class Sink:
    """One adopted socket's outgoing side (and its incoming parser).

    ``owed`` holds the rest of a message the kernel took only in part: it must go out
    whole before anything else. Then the control messages, in order; then the slot's frame.
    """

    def __init__(self, sock: socket.socket, sink: int, key: int) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.id = sink
        self.key = key
        self.owed = b""
        # The encoding time of the frame that ``owed`` finishes (None: a control message).
        self.owed_at: float | None = None
        self.controls: deque[bytes] = deque()
        self.frame: bytes | None = None
        self.frame_at = 0.0
        # Counts since the last report.
        self.offered = self.sent = self.dropped = 0
        self.reported = True
        self.protocol = ServerProtocol(state=State.OPEN, max_size=MAX_CLIENT_MESSAGE)
        self.parts: list[bytes] = []
        self.binary = False
        #: Close the TCP connection once everything queued is written (the protocol's EOF).
        self.eof = False
        #: When a close we sent stops waiting for the client's reply (monotonic), or None.
        self.close_by: float | None = None
        self.code = ABNORMAL_CLOSE
        self.closed = False
        #: How many more of the client's messages may be relayed (``CREDIT``); at 0, its
        #: socket is not read.
        self.credit = CREDIT
        #: The client's messages read and not yet relayed (for want of credit).
        self.inbox: deque[tuple[bool, bytes]] = deque()
        #: The selector events this socket is registered for (0: none).
        self.watched = 0

    @property
    def busy(self) -> bool:
        """Something is owed or queued: a new frame waits in the slot."""
        return bool(self.owed or self.controls)

    def offer(self, wire: bytes, at: float, latency: Latency) -> None:
        """Trial ``key``'s newest frame: written at once when nothing is before it, else
        into the slot (an older frame there is dropped)."""
        if self.close_by is not None or self.eof or self.closed:
            return
        self.offered += 1
        self.reported = False
        if self.frame is not None:  # not sent yet: the newer one takes its place
            self.dropped += 1
        self.frame, self.frame_at = wire, at
        if not self.busy:
            self.flush(latency)

    def control(self, data: bytes, latency: Latency) -> None:
        """A control message (already a websocket frame): after those queued before it."""
        if self.close_by is not None or self.eof or self.closed:
            return
        self.controls.append(data)
        self.flush(latency)

    def close(self, code: int, reason: str, latency: Latency, now: float) -> None:
        """Send a close frame after what is queued, and wait ``CLOSE_WAIT`` s for the reply."""
        if self.close_by is not None or self.eof or self.closed:
            return
        self.protocol.send_close(code, reason)
        self.code = code
        self.frame = None  # nothing goes after the close
        self._take_writes()
        self.close_by = now + CLOSE_WAIT
        self.flush(latency)

    def flush(self, latency: Latency) -> bool:
        """Write what is owed, the control messages, then the slot's frame, until the kernel
        takes no more. Whether everything went (False: wait until writable)."""
        sock = self.sock
        while True:
            if not self.owed:
                if self.controls:
                    self.owed, self.owed_at = self.controls.popleft(), None
                elif self.frame is not None:
                    self.owed, self.owed_at = self.frame, self.frame_at
                    self.frame = None
                else:
                    return True
            try:
                n = sock.send(self.owed)
            except BlockingIOError:
                return False
            if n < len(self.owed):
                self.owed = self.owed[n:]
                return False
            self.owed = b""
            if self.owed_at is not None:
                self.sent += 1
                self.reported = False
                latency.add(time.monotonic() - self.owed_at)

    def received(self, data: bytes) -> list[tuple[bool, bytes]]:
        """Parse what the client sent: its whole messages (binary?, payload); the
        protocol's own answers (pong, the close reply) are queued as control messages."""
        protocol = self.protocol
        if data:
            protocol.receive_data(data)
        else:
            protocol.receive_eof()
        messages: list[tuple[bool, bytes]] = []
        for event in protocol.events_received():
            if not isinstance(event, Frame):
                continue
            if event.opcode in (Opcode.TEXT, Opcode.BINARY):
                self.binary = event.opcode is Opcode.BINARY
                self.parts = [bytes(event.data)]
            elif event.opcode is Opcode.CONT:
                self.parts.append(bytes(event.data))
            else:
                continue
            if event.fin:
                messages.append((self.binary, b"".join(self.parts)))
                self.parts = []
        if protocol.close_rcvd is not None:
            self.code = protocol.close_rcvd.code
        self._take_writes()
        return messages

    def _take_writes(self) -> None:
        for chunk in self.protocol.data_to_send():
            if chunk:
                self.controls.append(chunk)
            else:
                self.eof = True

    @property
    def done(self) -> bool:
        """Nothing more to write, and the connection is to be closed now."""
        if self.closed:
            return True
        if self.protocol.state is State.CLOSED and not self.busy:
            return True
        return self.eof and not self.busy

    def finish(self) -> None:
        """Close the connection (for every process that holds it: ``shutdown``)."""
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


class Fanout:
    """The process's main loop: the channel to the API process and every adopted socket."""

    def __init__(
        self, channel: socket.socket, width: float, bins: int, every: float = REPORT
    ) -> None:
        channel.setblocking(False)
        self.width, self.last = width, bins - 1
        #: Seconds between two reports.
        self.every = every
        self.channel = channel
        self.selector = selectors.DefaultSelector()
        self.selector.register(channel, selectors.EVENT_READ, None)
        self.sinks: dict[int, Sink] = {}
        self.by_key: dict[int, list[Sink]] = {}
        self.latency: dict[int, Latency] = {}
        self._buffer = bytearray(MAX_MESSAGE)
        self._view = memoryview(self._buffer)
        self._ancillary = socket.CMSG_SPACE(4 * 4)
        self.running = True

    def run(self) -> None:
        """Serve until the API process says ``Q`` or goes away."""
        select, every = self.selector.select, self.every
        report_at = time.monotonic() + every
        self._send(b"H")  # serving
        while self.running:
            now = time.monotonic()
            timeout = report_at - now
            for ready, events in select(max(0.0, timeout)):
                sink = ready.data
                if sink is None:
                    self._from_api()
                    continue
                try:
                    if events & selectors.EVENT_READ:
                        self._readable(sink)
                    if events & selectors.EVENT_WRITE and not sink.closed:
                        self._settle(sink)
                except OSError:
                    self._end(sink)
            now = time.monotonic()
            if now >= report_at:
                self._closing_overdue(now)
                self.report()
                report_at = now + every
        for sink in list(self.sinks.values()):
            self._end(sink)
        self.report()

    # -- from the API process ------------------------------------------------------------

    def _from_api(self) -> None:
        view = self._view
        while True:
            try:
                n, ancillary, _, _ = self.channel.recvmsg_into([view], self._ancillary)
            except BlockingIOError:
                return
            except OSError:
                n, ancillary = 0, []
            if n == 0:  # the API process is gone
                self.running = False
                return
            kind = view[0]
            if kind == 0x46:  # F
                key, at = _FRAME.unpack_from(view, 1)
                sinks = self.by_key.get(key)
                if sinks:
                    wire = bytes(view[1 + _FRAME.size : n])
                    latency = self.latency[key]
                    for sink in list(sinks):  # one that fails leaves the list
                        self._guard(sink, sink.offer, wire, at, latency)
            elif kind == 0x43:  # C
                (sid,) = _SINK.unpack_from(view, 1)
                one = self.sinks.get(sid)
                if one is not None:
                    data = bytes(view[1 + _SINK.size : n])
                    self._guard(one, one.control, data, self.latency[one.key])
            elif kind == 0x41:  # A
                self._adopt(view, n, ancillary)
            elif kind == 0x58:  # X
                sid, code = _CLOSE.unpack_from(view, 1)
                one = self.sinks.get(sid)
                if one is not None:
                    reason = bytes(view[1 + _CLOSE.size : n]).decode(errors="replace")
                    latency = self.latency[one.key]
                    self._guard(one, one.close, code, reason, latency, time.monotonic())
            elif kind == 0x4D:  # M
                sid, more = _ADOPT.unpack_from(view, 1)
                one = self.sinks.get(sid)
                if one is not None:
                    one.credit += more
                    self._guard(one, self._relay, one)
            elif kind == 0x50:  # P
                self.report()
                self._send(b"Y" + bytes(view[1 : 1 + _SINK.size]))
            elif kind == 0x51:  # Q
                self.running = False
                return

    def _adopt(self, view: memoryview, n: int, ancillary: list[tuple[int, int, bytes]]) -> None:
        sid, key = _ADOPT.unpack_from(view, 1)
        fds: list[int] = []
        for level, kind, data in ancillary:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                fds.extend(struct.unpack(f"{len(data) // 4}i", data[: len(data) // 4 * 4]))
        if not fds:
            return
        for extra in fds[1:]:
            os.close(extra)
        sink = Sink(socket.socket(fileno=fds[0]), sid, key)
        self.sinks[sid] = sink
        self.by_key.setdefault(key, []).append(sink)
        if key not in self.latency:
            self.latency[key] = Latency(self.width, self.last)
        self._watch(sink, selectors.EVENT_READ)

    def _guard(self, sink: Sink, action: Callable[..., None], *args: object) -> None:
        """Run one sink's ``action``, then settle it; a socket error ends that sink only."""
        try:
            action(*args)
            self._settle(sink)
        except OSError:
            self._end(sink)

    # -- the sockets -----------------------------------------------------------------------

    def _readable(self, sink: Sink) -> None:
        try:
            data = sink.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            sink.received(b"")
            self._end(sink)
            return
        sink.inbox.extend(sink.received(data))
        self._relay(sink)
        self._settle(sink)

    def _relay(self, sink: Sink) -> None:
        """The client's messages to the API process, as far as its credit goes."""
        while sink.inbox and sink.credit > 0:
            binary, payload = sink.inbox.popleft()
            self._send(b"R" + _RECV.pack(sink.id, binary) + payload)
            sink.credit -= 1

    def _settle(self, sink: Sink) -> None:
        """Write what the sink holds; watch for writable while it owes; end it when done."""
        if sink.closed:
            return
        everything = sink.flush(self.latency[sink.key])
        if sink.done:
            self._end(sink)
            return
        read = selectors.EVENT_READ if sink.credit > 0 and not sink.inbox else 0
        self._watch(sink, read | (0 if everything else selectors.EVENT_WRITE))

    def _watch(self, sink: Sink, events: int) -> None:
        """Register ``sink`` for ``events`` (0: for none)."""
        if events == sink.watched:
            return
        if not sink.watched:
            self.selector.register(sink.sock, events, sink)
        elif not events:
            self.selector.unregister(sink.sock)
        else:
            self.selector.modify(sink.sock, events, sink)
        sink.watched = events

    def _closing_overdue(self, now: float) -> None:
        for sink in list(self.sinks.values()):
            if sink.close_by is not None and now >= sink.close_by:
                self._end(sink)

    def _end(self, sink: Sink) -> None:
        if self.sinks.pop(sink.id, None) is None:
            return
        if sink.watched:
            with contextlib.suppress(KeyError, ValueError, OSError):
                self.selector.unregister(sink.sock)
            sink.watched = 0
        siblings = self.by_key.get(sink.key, [])
        if sink in siblings:
            siblings.remove(sink)
        if not siblings:
            self.by_key.pop(sink.key, None)
        sink.finish()
        self.report([sink])
        self._send(b"G" + _CLOSE.pack(sink.id, sink.code))
        if sink.key not in self.by_key:
            self.latency.pop(sink.key, None)

    # -- to the API process ------------------------------------------------------------------

    def report(self, extra: list[Sink] | None = None) -> None:
        """Send the frame counts and latency bins gathered since the last report."""
        sinks = [s for s in (*self.sinks.values(), *(extra or ())) if not s.reported]
        keys = [(k, lat) for k, lat in self.latency.items() if lat.bins]
        if not sinks and not keys:
            return
        parts = [b"S", _SINK.pack(len(sinks))]
        for s in sinks:
            parts.append(_COUNTS.pack(s.id, s.offered, s.sent, s.dropped))
            s.offered = s.sent = s.dropped = 0
            s.reported = True
        parts.append(_SINK.pack(len(keys)))
        for key, lat in keys:
            parts.append(_KEY.pack(key, lat.largest, len(lat.bins)))
            parts.extend(_BIN.pack(b, c) for b, c in lat.bins.items())
            lat.bins, lat.largest = {}, 0.0
        self._send(b"".join(parts))

    def _send(self, message: bytes) -> None:
        """To the API process; it reads its end on its event loop, so this blocks only
        when the API process is far behind (better than losing a count or an end)."""
        self.channel.setblocking(True)
        try:
            self.channel.sendall(message)
        except OSError:
            self.running = False
        finally:
            self.channel.setblocking(False)


def main(argv: list[str]) -> int:
    """``python -m server.fanoutproc FD BIN_WIDTH BINS [REPORT]``: the channel's descriptor,
    the frame latency bins (``server.framestats``) and the seconds between two reports."""
    channel = socket.socket(fileno=int(argv[0]))
    channel.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, MAX_MESSAGE * 4)
    every = float(argv[3]) if len(argv) > 3 else REPORT
    Fanout(channel, float(argv[1]), int(argv[2]), every).run()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
