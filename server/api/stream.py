"""``/ws/trials/{id}?role=ROLE&token=TOKEN``: a trial's websocket.

The connection is accepted first, so that a refusal can say why: an ``error`` message, then a
close with code 1008 (policy violation). Otherwise the client gets ``hello``, the newest
frame at once, then frames at the display rate and a ``status`` on every change. A
participant sends ``command`` messages; anyone may ``ping``. A bad message gets an ``error``
and the connection stays open.

What one message costs the event loop is O(1) and small (a parse without pydantic, a token
bucket, a counter), and the handler yields to the loop after each read. A held input's
newest value wins over a backlog: each read takes every message the server has already
read from the client (an overloaded loop gets to a connection less often than a page sends),
checks and answers each, and applies only the newest of their commands; the older ones are
*superseded*, counted in a ``superseded`` event at most every ``SUPERSEDED_REPORT`` s (not
recorded one by one, like those the rate limit drops). At most
``command.flood_limit(command_rate)`` messages a second are read from one client: uvicorn
stops reading the socket while it holds messages this handler has not taken (two, with
``hrn serve``'s ``server.api.readahead``), so the rest waits in the client's socket buffers
(TCP slows the sender), not in the server's memory or time. A client
kept at that limit for ``FLOOD_SECONDS`` s is closed with 1008. Replies are limited to
``REPLY_RATE`` a second (``error`` and ``pong`` each), so a flood cannot grow a client's
queue.

Heartbeat: a participant silent for more than ``protocol.HEARTBEAT`` s (no command, no ping:
a frozen page, a stopped process with its socket open) counts as gone: its trial's
``display.on_disconnect`` policy applies at once, and the socket is closed with
``HEARTBEAT_CLOSE``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable

from fastapi import APIRouter, WebSocket
from starlette.types import Message

from server import protocol
from server.api.auth import origin_refusal, websocket_refusal
from server.api.deps import get_server
from server.api.priority import Priority
from server.command import FLOOD_SECONDS, Flood, TokenBucket, flood_limit
from server.fanclient import Client, Close, Send
from server.protocol import HEARTBEAT, HEARTBEAT_CLOSE, POLICY_CLOSE, BadMessage, Command
from server.trial import LiveTrial
from server.wire import Wire

router = APIRouter()

#: Most ``error`` replies a second to one client, and apart from them most ``pong``
#: replies; more are not sent.
REPLY_RATE = 20.0
#: How often the heartbeat of a participant is checked (s).
HEARTBEAT_CHECK = 0.05
#: A flooding client's connection is dropped this long after its close frame went out (s).
FLOOD_DROP_AFTER = 0.5
#: Superseded commands are recorded as counts (a ``superseded`` event) at most this often (s).
SUPERSEDED_REPORT = 1.0

__all__ = ["FLOOD_SECONDS", "HEARTBEAT_CHECK", "REPLY_RATE", "SUPERSEDED_REPORT", "router"]


async def _refuse(ws: WebSocket, code: str, message: str) -> None:
    await ws.send_text(protocol.error(code, message))
    await ws.close(code=POLICY_CLOSE, reason=_reason(message))


def _reason(message: str) -> str:
    """A close reason: at most 123 bytes (the error message before it has the whole text)."""
    return message.encode()[:123].decode(errors="ignore")


@router.websocket("/ws/trials/{trial}")
async def trial_stream(
    ws: WebSocket, trial: str, role: str = "participant", token: str | None = None
) -> None:
    """The websocket of one trial (see the module docstring and ``server.protocol``)."""
    server = get_server(ws)
    await ws.accept()
    if (why := origin_refusal(server.settings, ws.headers)) is not None:
        await _refuse(ws, "forbidden", why)
        return
    rec = server.recorder.trial(trial)
    if rec is None:
        await _refuse(ws, "not-found", f"no trial with id {trial!r}")
        return
    why = websocket_refusal(server, rec, role, token)
    if why is not None:
        await _refuse(ws, "forbidden", why)
        return
    live = server.trials.live(trial)
    if live is None or live.state in ("finished", "interrupted"):
        state = rec.state if live is None else live.state
        await _refuse(
            ws,
            "not-found",
            f"trial {trial} is {state}: nothing to stream; its data is at "
            f"/api/trials/{trial}/samples.csv",
        )
        return
    if role == "participant":
        if live.model_spec:
            await _refuse(
                ws, "model-driven", f"trial {trial} is driven by operator model {live.model_spec!r}"
            )
            return
        if live.participant is not None:
            await _refuse(ws, "busy", f"trial {trial} already has a participant connected")
            return

    # role is checked above; live.handoff lets a due tick go first before each send.
    client = Client(
        role,  # type: ignore[arg-type]
        _sender(ws, server.priority),
        _closer(ws),
        live.handoff,
        _wire(ws, server.priority),
    )
    client.send(protocol.encode(live.hello(role)))
    live.broadcaster.add(client)
    if role == "participant":
        live.join(client)
    pump = asyncio.create_task(client.pump(), name=f"ws-{trial}-{role}")
    conn = _Connection(ws, client, live, role)
    try:
        if role == "participant":
            await conn.run_with_heartbeat()
        else:
            if server.fanout is not None:  # its frames from the fan-out process from now on
                await server.fanout.adopt(ws, client, live.broadcaster)
            await conn.receive()
    finally:
        live.broadcaster.discard(client)
        if role == "participant":
            live.leave(client)
        if conn.closing:  # let the close queued (flood, heartbeat) go out first
            await asyncio.wait({pump}, timeout=0.5)
            if conn.flooded:
                _stop_reading(ws)
        pump.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await pump


def _stop_reading(ws: WebSocket) -> None:
    """Parse nothing more from a flooding client, and drop its connection FLOOD_DROP_AFTER
    s after the close frame.

    After a close, uvicorn reads, parses and discards everything the client sent before its
    close reply: after a flood, megabytes held in the socket buffers, a second of the event
    loop's time. Instead, what arrives is now discarded unparsed (so a sender blocked on
    full buffers moves on and reads the close frame), and the connection is closed. The
    transport is uvicorn's (reached through the ASGI receive callable it hands to the app);
    with another server, this does nothing and the close is the server's ordinary one."""
    inner = getattr(ws._receive, "__self__", None)
    transport = getattr(inner, "transport", None)
    if not isinstance(transport, asyncio.Transport) or not isinstance(inner, asyncio.Protocol):
        return
    if transport.is_closing():
        return
    transport.set_protocol(_Discard(inner))
    if not transport.is_reading():
        transport.resume_reading()
    asyncio.get_running_loop().call_later(FLOOD_DROP_AFTER, transport.close)


class _Discard(asyncio.Protocol):
    """A connection being dropped: what arrives is discarded unparsed; the server's own
    protocol still learns when the connection is lost."""

    def __init__(self, inner: asyncio.Protocol) -> None:
        self._inner = inner

    def data_received(self, data: bytes) -> None:
        pass

    def eof_received(self) -> bool | None:
        return None  # close

    def pause_writing(self) -> None:
        self._inner.pause_writing()

    def resume_writing(self) -> None:
        self._inner.resume_writing()

    def connection_lost(self, exc: Exception | None) -> None:
        self._inner.connection_lost(exc)


def _sender(ws: WebSocket, priority: Priority) -> Send:
    """``ws.send_text``, after any urgent experimenter request in flight (estop first): once
    per request, at most ``priority.HOLD`` s."""
    waited = 0  # the last urgent request this client waited for (Priority.begun)

    async def send(text: str) -> None:
        nonlocal waited
        if priority.urgent and waited != priority.begun:
            waited = priority.begun
            await priority.turn()
        await ws.send_text(text)

    return send


def _wire(ws: WebSocket, priority: Priority) -> Callable[[bytes], bool | None] | None:
    """The frames' direct write (``server.wire``), None where the server has none; while
    an urgent request is in flight it declines (None), and the frame waits in the client's
    slot for ``_sender``, which lets the request go first."""
    wire = Wire.of(ws)
    if wire is None:
        return None

    def write(frame: bytes) -> bool | None:
        return None if priority.urgent else wire.write(frame)

    return write


def _closer(ws: WebSocket) -> Close:
    async def close(code: int, reason: str) -> None:
        await ws.close(code=code, reason=reason)

    return close


class _Connection:
    """What one websocket sends in: read, check, hand on; the heartbeat and the flood."""

    def __init__(self, ws: WebSocket, client: Client, live: LiveTrial, role: str) -> None:
        self.ws = ws
        self.client = client
        self.live = live
        self.role = role
        self.last = time.monotonic()  # when the latest message arrived
        self.flood = Flood(flood_limit(live.display.command_rate))
        self.errors = TokenBucket(REPLY_RATE, REPLY_RATE)
        self.pongs = TokenBucket(REPLY_RATE, REPLY_RATE)
        self.closing = False
        self.flooded = False
        #: Commands read but not applied since the last report: a newer one read with them
        #: took their place (``receive``).
        self.superseded = 0
        self._superseded_at = -math.inf
        # Looked up once, not at each message read.
        self._queue = _queue_of(ws)
        self._handoff = live.handoff

    def reply(self, text: str, now: float, bucket: TokenBucket) -> None:
        if bucket.take(now):
            self.client.send(text)

    def close(self, code: int, reason: str) -> None:
        self.closing = True
        self.client.close(code, _reason(reason))

    async def run_with_heartbeat(self) -> None:
        """Receive until the client goes, or stays silent for more than HEARTBEAT s."""
        receiving = asyncio.ensure_future(self.receive())
        try:
            while True:
                done, _ = await asyncio.wait({receiving}, timeout=HEARTBEAT_CHECK)
                if done:
                    receiving.result()
                    return
                silent = time.monotonic() - self.last
                if silent > HEARTBEAT:
                    self.live.leave(self.client, f"heartbeat: silent for {silent:.2f} s")
                    self.close(
                        HEARTBEAT_CLOSE,
                        f"heartbeat lapsed: no message for {silent:.2f} s; the limit is "
                        f"HEARTBEAT = {HEARTBEAT:g} s (send a ping when idle)",
                    )
                    return
        finally:
            receiving.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await receiving

    async def receive(self) -> None:
        ws, monotonic = self.ws, time.monotonic
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                now = self.last = monotonic()
                wait = self._arrive(now)
                if wait is None:
                    return
                self._handoff()  # a tick that is due goes first
                newest = self._take(msg, now)
                # What the server already read from this client behind this message (an
                # overloaded loop reads one message a turn, a participant sends 60 a
                # second): each is checked and counted, and of the commands only the newest
                # is applied, so that a held input's newest value wins over a backlog.
                while not wait and self._queued():
                    msg = await ws.receive()  # queued: returns without waiting
                    if msg["type"] == "websocket.disconnect":
                        self._apply(newest, now)
                        return
                    wait = self._arrive(now)
                    if wait is None:
                        return
                    newer = self._take(msg, now)
                    if newer is not None:
                        if newest is not None:
                            self.superseded += 1
                        newest = newer
                self._apply(newest, now)
                self._report_superseded(now, SUPERSEDED_REPORT)
                # Let the frames and the other clients go before the next message, and read
                # no more than the budget allows: the client is not silent while it waits.
                if wait:
                    self.last = now + wait
                await asyncio.sleep(wait)
        finally:
            self._report_superseded(monotonic(), 0.0)

    def _queued(self) -> bool:
        """Whether the server has already read a message from this client that the handler
        has not taken (``ws.receive`` then returns without waiting)."""
        queue = self._queue
        return queue is not None and not queue.empty()

    def _arrive(self, now: float) -> float | None:
        """One message read: the wait the flood budget asks for before the next, or None
        when the client floods (its connection is then closing)."""
        wait = self.flood.arrive(now)
        if self.flood.flooding:
            self.flooded = True
            self.close(POLICY_CLOSE, self.flood.reason())
            return None
        return wait

    def _take(self, msg: Message, now: float) -> Command | None:
        """Check one message and answer it; a participant's command is returned, to be
        applied (``_apply``) unless a newer one read with it supersedes it."""
        data = msg.get("text")
        if data is None:
            data = msg.get("bytes") or b""
        try:
            parsed = protocol.parse_client(data)
        except BadMessage as exc:
            e = exc.error
            self.reply(protocol.error(e.code, e.message, e.field, e.value), now, self.errors)
            return None
        if not isinstance(parsed, Command):
            self.reply(protocol.pong(parsed, time.time()), now, self.pongs)
            return None
        if self.role != "participant":
            why = f"role {self.role} is read-only: only the participant sends commands"
            self.reply(protocol.error("read-only", why), now, self.errors)
            return None
        return parsed

    def _apply(self, cmd: Command | None, now: float) -> None:
        live = self.live
        if cmd is None:
            return
        if live.command(cmd, now).status == "rate-limited" and live.rate_warning_due(now):
            self.client.send(
                protocol.error(
                    "rate-limit",
                    f"at most display.command_rate = {live.display.command_rate:g} "
                    "commands/s are accepted; the excess is dropped (and counted)",
                    "seq",
                    cmd.seq,
                )
            )

    def _report_superseded(self, now: float, every: float) -> None:
        """Record the commands superseded since the last report (a ``superseded`` event
        with their count), if there are any and ``every`` s have passed since it."""
        if self.superseded and now - self._superseded_at >= every:
            live = self.live
            live.recorder.event(live.id, live.t, "superseded", {"superseded": self.superseded})
            self.superseded = 0
            self._superseded_at = now


def _queue_of(ws: WebSocket) -> asyncio.Queue[Message] | None:
    """The queue of the messages the server has read from ``ws`` and the app has not taken
    (uvicorn's protocol queues every whole message of the bytes it read); None with a server
    whose queue is not reachable (then no message counts as queued)."""
    inner = getattr(ws._receive, "__self__", None)
    queue = getattr(inner, "queue", None)
    return queue if isinstance(queue, asyncio.Queue) else None
