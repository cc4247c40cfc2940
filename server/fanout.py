"""The API process's side of the fan-out process (``server.fanoutproc``): ``hrn serve
--fanout process``.

With many trials at once, writing every observer's frame was most of the API process's
event loop (docs/server.md, *Fan-out process*). Instead, once an observer's (or the
experimenter's console's) websocket has its hello and first frame, :meth:`Fanout.adopt`
hands its socket to the fan-out process (SCM_RIGHTS over a Unix socketpair), and from then
on this process neither writes to nor reads from it: each display tick the trial's
``Broadcaster`` sends its observer frame once to the fan-out process (not once per client),
which writes it to every adopted socket of the trial, newest only to a slow one. The
client's control messages (status, error, pong) and its close go the same way, in order
with the frames; what it sends comes back and is read by the websocket handler as before
(its ``receive`` is the :class:`Adopted`'s). The fan-out process reports the frames it
delivered every ``REPORT`` s: they are counted in the trial's ``FrameStats`` as before.

If the fan-out process dies, this process (which keeps a duplicate of every adopted socket
for that) closes each of them with ``LOST_CLOSE``; the trials go on, and the next observer
that connects starts a new fan-out process, up to ``RESTARTS`` times; after that observers
stay with the event loop's writes (``--fanout loop``): ``server.fanoutdeath``.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import os
import socket
import subprocess
import sys
import weakref
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

from websockets.protocol import State

from server import fanoutproc
from server.fanoutdeath import LOST_CLOSE, Deaths
from server.fanoutproc import _ADOPT, _BIN, _CLOSE, _COUNTS, _FRAME, _KEY, _RECV, _SINK, MAX_MESSAGE
from server.framestats import FRAME_LATENCY_BIN, FRAME_LATENCY_BINS, FrameStats
from server.wire import text_frame

if TYPE_CHECKING:
    from starlette.types import Message
    from starlette.websockets import WebSocket

    from server.broadcast import Broadcaster, Client, Publish

log = logging.getLogger(__name__)

#: Seconds an observer's hello and first frame may take to go out before its socket is
#: adopted; longer, and it stays with the event loop's writes.
ADOPT_WAIT = 1.0
#: Seconds between two looks whether they have gone.
ADOPT_POLL = 0.005
#: Seconds an observer waits for a fan-out process that is starting (its frames meanwhile
#: from the event loop); longer, and it stays there.
READY_WAIT = 10.0
#: Seconds a stopping fan-out process has to close its sockets before it is killed.
STOP_WAIT = 2.0
#: Seconds a trial's final timing waits for the fan-out process's report (``settle``).
SETTLE_WAIT = 1.0


class Adopted:
    """An adopted client, in the API process: what its ``Client`` sends goes to the fan-out
    process (``Client.adopted``), and what the client sends comes from there (``receive``,
    in place of the ASGI server's)."""

    def __init__(self, fanout: Fanout, sink: int, client: Client, keep: socket.socket) -> None:
        self._fanout = fanout
        self.sink = sink
        self.client = client
        #: The socket's duplicate held here: to close it with LOST_CLOSE if the process dies.
        self.keep = keep
        #: What the client sent, as ASGI messages (``queue``: ``stream._queued`` looks).
        self.queue: asyncio.Queue[Message] = asyncio.Queue()
        self.held: _Held | None = None
        self.gone = False
        #: Messages relayed since the last credit given back (``fanoutproc.CREDIT``).
        self.relayed = 0

    def send(self, text: str) -> None:
        self._fanout._control(b"C" + _SINK.pack(self.sink) + text_frame(text.encode()))

    def close(self, code: int, reason: str) -> None:
        reason = reason.encode()[:123].decode(errors="ignore")
        self._fanout._control(b"X" + _CLOSE.pack(self.sink, code) + reason.encode())

    async def receive(self) -> Message:
        """The next ASGI message (the websocket's receive, once adopted); once every message
        relayed is taken, the fan-out process may read that many more."""
        message = await self.queue.get()
        if self.relayed and self.queue.empty() and not self.gone:
            self._fanout._control(b"M" + _ADOPT.pack(self.sink, self.relayed))
            self.relayed = 0
        return message

    async def asgi_send(self, message: Message) -> None:
        """The websocket's ASGI send, once adopted: a text message or the close."""
        if message["type"] == "websocket.send" and message.get("text") is not None:
            self.send(message["text"])
        elif message["type"] == "websocket.close":
            self.close(message.get("code", 1000), message.get("reason") or "")

    def ended(self, code: int) -> None:
        """The socket is closed (``code``): the handler reads a disconnect."""
        if self.gone:
            return
        self.gone = True
        self.queue.put_nowait({"type": "websocket.disconnect", "code": code})
        if self.held is not None:
            self.held.release()


class _Held:
    """Stands in for an adopted connection among uvicorn's (``server_state.connections``):
    its graceful shutdown closes it (1012, as uvicorn does) and waits until it is gone."""

    def __init__(self, adopted: Adopted, connections: set[Any]) -> None:
        self._adopted = adopted
        self._connections = connections
        connections.add(self)

    def shutdown(self) -> None:
        self._adopted.close(1012, "")

    def retire(self, within: float) -> None:
        """A lame duck (uvicorn): a websocket cannot be asked to reconnect."""

    def release(self) -> None:
        self._connections.discard(self)


class Fanout:
    """The fan-out process, started at the first adoption (and again after it died)."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen[bytes] | None = None
        self._channel: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sinks: dict[int, Adopted] = {}
        self._ids = itertools.count(1)
        self._keys: weakref.WeakKeyDictionary[Broadcaster, int] = weakref.WeakKeyDictionary()
        self._stats: dict[int, FrameStats] = {}
        self._members: dict[int, set[int]] = {}
        # Messages the channel did not take at once (its buffer full), with their socket.
        self._pending: deque[tuple[bytes, int | None]] = deque()
        self._buffer = bytearray(MAX_MESSAGE)  # what the channel brings, one message a time
        #: Its deaths, and the sockets they left (``server.fanoutdeath``).
        self.deaths = Deaths()
        # Set when the running process says it serves (its first message).
        self._ready: asyncio.Event | None = None
        # Reports asked for (``settle``) by their number: set when the process's ``Y`` comes.
        self._settling: dict[int, asyncio.Future[None]] = {}

    @property
    def usable(self) -> bool:
        """Whether observers may still be adopted (the process is not past its restarts)."""
        return self.deaths.usable

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def _start(self) -> bool:
        if self._proc is not None:
            return True
        if not self.usable:
            return False
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, MAX_MESSAGE * 4)
        root = str(Path(__file__).resolve().parent.parent)
        path = os.environ.get("PYTHONPATH")
        env = {**os.environ, "PYTHONPATH": root if not path else f"{root}{os.pathsep}{path}"}
        every = repr(fanoutproc.REPORT)  # read now: a test may lengthen it
        args = [str(theirs.fileno()), repr(FRAME_LATENCY_BIN), str(FRAME_LATENCY_BINS), every]
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "server.fanoutproc", *args],
                pass_fds=(theirs.fileno(),),
                env=env,
                stdin=subprocess.DEVNULL,
            )
        except OSError:
            log.exception("the fan-out process did not start; observers stay on the event loop")
            self.deaths.give_up()
            ours.close()
            return False
        finally:
            theirs.close()
        ours.setblocking(False)
        self._channel = ours
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(ours.fileno(), self._readable)
        self._ready = asyncio.Event()
        log.info("fan-out process %d started", self._proc.pid)
        return True

    async def _started(self) -> bool:
        """Start the process if none runs, and wait (``READY_WAIT`` s at most) until it
        serves: meanwhile the event loop writes the observer's frames, as before."""
        if not self._start() or self._ready is None:
            return False
        ready = self._ready
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(ready.wait(), READY_WAIT)
        return ready.is_set() and self._ready is ready

    # -- adoption -------------------------------------------------------------------------

    async def adopt(self, ws: WebSocket, client: Client, broadcaster: Broadcaster) -> bool:
        """Hand ``ws``'s socket to the fan-out process once what was offered to ``client``
        (the hello, the first frame) has gone out; from then on ``ws`` reads what the
        fan-out process relays and ``client`` sends through it. Whether it was adopted
        (False: not served by uvicorn's websockets-sansio protocol, not drained within
        ``ADOPT_WAIT`` s, closing, or no fan-out process: the event loop writes, as
        before)."""
        inner = _sansio(ws)
        if inner is None or not await self._started():
            return False
        loop = asyncio.get_running_loop()
        transport = inner.transport
        until = loop.time() + ADOPT_WAIT
        while not (client.idle and not transport.get_write_buffer_size()):
            if transport.is_closing() or loop.time() > until:
                return False
            await asyncio.sleep(ADOPT_POLL)
        if (
            transport.is_closing()
            or inner.close_sent
            or inner.conn.state is not State.OPEN
            or inner.conn.reader.buffer  # a message half read: not at a boundary
            or self._ready is None
            or not self._ready.is_set()  # died meanwhile
        ):
            return False
        # From here to the end, no await: no frame or message can slip in between.
        fd = transport.get_extra_info("socket").fileno()
        keep = socket.socket(fileno=os.dup(fd))
        sink = next(self._ids)
        key = self._keys.get(broadcaster)
        if key is None:
            key = self._keys[broadcaster] = next(self._ids)
        if not self._control(b"A" + _ADOPT.pack(sink, key), keep.fileno()):
            keep.close()
            return False
        adopted = Adopted(self, sink, client, keep)
        self._sinks[sink] = adopted
        self._stats[key] = broadcaster.frame_stats
        broadcaster.frame_stats.settle = self.settle
        self._members.setdefault(key, set()).add(sink)
        inner.stop_keepalive()
        transport.pause_reading()
        while not inner.queue.empty():  # read by uvicorn, not yet by the handler
            adopted.queue.put_nowait(inner.queue.get_nowait())
        adopted.held = _Held(adopted, inner.connections)
        transport.close()  # this process's descriptor only: ``keep`` holds the connection
        ws._receive = adopted.receive
        ws._send = adopted.asgi_send
        client.adopted = adopted
        if broadcaster.fanout is None:
            broadcaster.fanout = self._publisher(key)
        return True

    def _publisher(self, key: int) -> Publish:
        head = b"F"

        def publish(wire: bytes, at: float) -> None:
            if not self._members.get(key):
                return
            message = head + _FRAME.pack(key, at) + wire
            if self._pending or len(message) > MAX_MESSAGE or not self._write(message, None):
                self._dropped(key)  # behind: the frame is skipped, as for a slow client

        return publish

    def _dropped(self, key: int) -> None:
        for sink in self._members.get(key, ()):
            c = self._sinks[sink].client
            c.frames_offered += 1
            c.frames_dropped += 1

    def settle(self) -> None:
        """Off the event loop (the thread recording a trial's end): wait, at most
        ``SETTLE_WAIT`` s, until the fan-out process has reported every frame it counted so
        far (its report comes every ``REPORT`` s, so a trial's final timing would miss up to
        that many seconds of its observers' frames). On the loop, or with no process: at
        once (a reading there lags by up to ``REPORT`` s)."""
        loop = self._loop
        if loop is None or self._channel is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # RuntimeError: no loop runs in this thread
            if asyncio.get_running_loop() is loop:
                return
        future = asyncio.run_coroutine_threadsafe(self._settled(), loop)
        with contextlib.suppress(Exception):  # not in time, or the loop closing: as they are
            future.result(SETTLE_WAIT)
        future.cancel()

    async def _settled(self) -> None:
        seq = next(self._ids)
        reported = asyncio.get_running_loop().create_future()
        self._settling[seq] = reported
        try:
            if self._control(b"P" + _SINK.pack(seq)):
                await reported
        finally:
            self._settling.pop(seq, None)

    # -- the channel --------------------------------------------------------------------------

    def _control(self, message: bytes, fd: int | None = None) -> bool:
        """A message that must arrive, in order: sent now, or queued until the channel takes
        it. False when there is no fan-out process."""
        if self._channel is None:
            return False
        if self._pending or not self._write(message, fd):
            if self._channel is None:
                return False
            if not self._pending and self._loop is not None:
                self._loop.add_writer(self._channel.fileno(), self._drain)
            self._pending.append((message, fd))
        return True

    def _write(self, message: bytes, fd: int | None) -> bool:
        """One message now; False if the channel is full (or the process just died)."""
        channel = self._channel
        if channel is None:
            return False
        try:
            if fd is None:
                channel.send(message)
            else:
                socket.send_fds(channel, [message], [fd])
        except BlockingIOError:
            return False
        except OSError:
            self._died()
            return False
        return True

    def _drain(self) -> None:
        while self._pending:
            message, fd = self._pending[0]
            if not self._write(message, fd):
                return
            self._pending.popleft()
        if self._loop is not None and self._channel is not None:
            self._loop.remove_writer(self._channel.fileno())

    def _readable(self) -> None:
        channel, buffer = self._channel, self._buffer
        while channel is not None:
            try:
                n = channel.recv_into(buffer)
            except BlockingIOError:
                return
            except OSError:
                n = 0
            if not n:
                self._died()
                return
            self._take(bytes(buffer[:n]))
            channel = self._channel

    def _take(self, message: bytes) -> None:
        kind = message[0]
        if kind == 0x53:  # S
            self._counts(message)
        elif kind == 0x52:  # R
            sink, binary = _RECV.unpack_from(message, 1)
            adopted = self._sinks.get(sink)
            if adopted is not None:
                adopted.relayed += 1
                data = message[1 + _RECV.size :]
                if binary:
                    adopted.queue.put_nowait({"type": "websocket.receive", "bytes": data})
                else:
                    text = data.decode(errors="replace")
                    adopted.queue.put_nowait({"type": "websocket.receive", "text": text})
        elif kind == 0x47:  # G
            sink, code = _CLOSE.unpack_from(message, 1)
            self._ended(sink, code)
        elif kind == 0x59:  # Y: the reports asked for have come (the S before it)
            (seq,) = _SINK.unpack_from(message, 1)
            reported = self._settling.get(seq)
            if reported is not None and not reported.done():
                reported.set_result(None)
        elif kind == 0x48 and self._ready is not None:  # H: it serves
            self._ready.set()

    def _counts(self, message: bytes) -> None:
        at = 1
        (n,) = _SINK.unpack_from(message, at)
        at += _SINK.size
        for _ in range(n):
            sink, offered, sent, dropped = _COUNTS.unpack_from(message, at)
            at += _COUNTS.size
            adopted = self._sinks.get(sink)
            if adopted is not None:
                c = adopted.client
                c.frames_offered += offered
                c.frames_sent += sent
                c.frames_dropped += dropped
        (n,) = _SINK.unpack_from(message, at)
        at += _SINK.size
        for _ in range(n):
            key, largest, bins = _KEY.unpack_from(message, at)
            at += _KEY.size
            pairs = [_BIN.unpack_from(message, at + i * _BIN.size) for i in range(bins)]
            at += bins * _BIN.size
            stats = self._stats.get(key)
            if stats is not None:
                stats.merge(pairs, largest)

    def _ended(self, sink: int, code: int) -> None:
        adopted = self._sinks.pop(sink, None)
        if adopted is None:
            return
        for key, members in list(self._members.items()):
            members.discard(sink)
            if not members:
                del self._members[key]
                self._stats.pop(key, None)
        adopted.keep.close()
        adopted.ended(code)

    def _died(self) -> None:
        """The process is gone: close its sockets with LOST_CLOSE (from here), forget it."""
        proc, channel, loop = self._proc, self._channel, self._loop
        if channel is None:
            return
        self._proc = self._channel = self._ready = None
        if loop is not None:
            loop.remove_reader(channel.fileno())
            loop.remove_writer(channel.fileno())
        channel.close()
        self._pending.clear()
        self.deaths.buried(proc, loop, len(self._sinks))
        self.deaths.close([adopted.keep for adopted in self._sinks.values()], loop)
        for adopted in list(self._sinks.values()):
            adopted.ended(LOST_CLOSE)
        self._sinks.clear()
        self._members.clear()
        self._stats.clear()
        for reported in self._settling.values():  # no report comes now: counts as they are
            if not reported.done():
                reported.set_result(None)

    async def aclose(self) -> None:
        """Stop the process: it closes its sockets (as they are) and exits; then this
        process's duplicates are closed."""
        proc = self._proc
        self.deaths.stopping = True
        if proc is not None and self._channel is not None:
            self._control(b"Q")
            for _ in range(round(STOP_WAIT / 0.05)):
                if proc.poll() is not None:
                    break
                await asyncio.sleep(0.05)
            else:
                proc.kill()
            self._readable()  # its last reports and ends
        if self._channel is not None:
            self._died()
        if proc is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(proc.wait, STOP_WAIT)
        for adopted in list(self._sinks.values()):
            adopted.keep.close()
            adopted.ended(1001)
        self._sinks.clear()
        self.deaths.aclose()


def _sansio(ws: Any) -> Any | None:
    """uvicorn's websockets-sansio protocol of ``ws`` (as ``server.wire.Wire.of``), or None."""
    from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

    inner = getattr(getattr(ws, "_receive", None), "__self__", None)
    if not isinstance(inner, WebSocketsSansIOProtocol) or not inner.handshake_complete:
        return None
    return inner
