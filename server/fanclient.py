"""A websocket client's outgoing side in the fan-out (``server.broadcast``): one *frame slot*
and a queue of control messages (hello, status, error, pong).

The trial's :class:`server.broadcast.Broadcaster` offers each frame (:meth:`Client.offer_frame`);
the client's own task (:meth:`Client.pump`) sends what its slot holds when the previous send
has gone out, or the frame's bytes are written on the wire at once (``server.wire``) when
nothing is queued before it. A slow client simply skips frames (the slot is overwritten), it
never builds a queue and never delays the others. Control messages are never dropped and go
before a pending frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Protocol

from server.framestats import FrameStats
from server.protocol import Role

Send = Callable[[str], Awaitable[None]]
Close = Callable[[int, str], Awaitable[None]]


class Relay(Protocol):
    """Where an adopted client's messages go (``server.fanout.Adopted``): in order, now."""

    def send(self, text: str) -> None: ...

    def close(self, code: int, reason: str) -> None: ...


class Client:
    """One websocket connection's outgoing side.

    Parameters
    ----------
    role : "participant" | "observer" | "experimenter"
    send, close : coroutines
        Send one text message; close with a code and reason.
    handoff : callable, optional
        Called (event loop) before each send: ``Runner.handoff``, which lets a tick that
        is due take the GIL before the socket writes.
    wire : callable (frame bytes) -> bool or None, optional
        Writes a frame's bytes on the wire (``server.wire``) at once: True if written,
        False if skipped (the client has not taken the previous one), None when it cannot
        now (the frame then takes the slot and ``send``). Without it, every frame is sent
        by this client's task.
    """

    def __init__(
        self,
        role: Role,
        send: Send,
        close: Close,
        handoff: Callable[[], None] | None = None,
        wire: Callable[[bytes], bool | None] | None = None,
    ) -> None:
        self.role: Role = role
        self._send = send
        self._handoff = handoff
        self._close = close
        self._wire = wire
        # The task is sending (a control message, or a frame from the slot): a frame
        # written on the wire meanwhile could overtake a message that was queued before it.
        self._sending = False
        self._frame: str | None = None
        # time.monotonic() at the encoding of the frame in the slot.
        self._frame_at = 0.0
        self._control: deque[str | tuple[int, str]] = deque()
        self._ready = asyncio.Event()
        self.frames_offered = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        #: Where the latency of each frame sent goes (the trial's; set by Broadcaster.add).
        self.frame_stats: FrameStats | None = None
        #: Set once the fan-out process has adopted this client's socket
        #: (``server.fanout``): its control messages and its close go there at once, its
        #: frames go once per trial (``Broadcaster.fanout``), and its counts come back
        #: from that process.
        self.adopted: Relay | None = None

    @property
    def idle(self) -> bool:
        """Nothing queued, in the slot or being sent: what was offered has gone out."""
        return not self._control and self._frame is None and not self._sending

    @property
    def sees_all(self) -> bool:
        return self.role != "participant"

    def offer_frame(self, text: str, at: float | None = None, wire: bytes | None = None) -> None:
        """The newest frame, encoded at ``at`` (``time.monotonic()``; None: now); replaces
        one not sent yet. With ``wire`` (its bytes on the wire, ``server.wire.text_frame``)
        it is written at once when nothing is queued before it. An adopted client is
        offered none (``Broadcaster._offer``: the trial's frame goes to the fan-out
        process)."""
        if at is None:
            at = time.monotonic()
        if wire is not None and self._wire is not None and not self._control and not self._sending:
            if self._handoff is not None:
                self._handoff()
            written = self._wire(wire)
            if written is not None:
                self.frames_offered += 1
                if self._frame is not None:  # an older frame in the slot: this one replaces it
                    self._frame = None
                    self.frames_dropped += 1
                if written:
                    self.frames_sent += 1
                    if self.frame_stats is not None:
                        self.frame_stats.sent(time.monotonic() - at)
                else:
                    self.frames_dropped += 1
                return
        if self._frame is not None:
            self.frames_dropped += 1
        self.frames_offered += 1
        self._frame = text
        self._frame_at = at
        self._ready.set()

    def send(self, text: str) -> None:
        """A control message: sent in order, never dropped."""
        if self.adopted is not None:
            self.adopted.send(text)
            return
        self._control.append(text)
        self._ready.set()

    def close(self, code: int, reason: str) -> None:
        """Close after the control messages queued so far."""
        if self.adopted is not None:
            self.adopted.close(code, reason)
            return
        self._control.append((code, reason))
        self._ready.set()

    async def pump(self) -> None:
        """Send until closed (run as this connection's task)."""
        while True:
            await self._ready.wait()
            self._ready.clear()
            while self._control:
                item = self._control.popleft()
                if isinstance(item, tuple):
                    self._sending = True  # for good: nothing goes after the close
                    with contextlib.suppress(Exception):  # already gone: nothing to tell
                        await self._close(*item)
                    return
                await self._send_now(item)
            frame, self._frame = self._frame, None
            if frame is not None:
                at = self._frame_at  # before the await: a newer frame may take the slot
                await self._send_now(frame)
                self.frames_sent += 1
                if self.frame_stats is not None:
                    self.frame_stats.sent(time.monotonic() - at)

    async def _send_now(self, text: str) -> None:
        if self._handoff is not None:
            self._handoff()
        self._sending = True
        try:
            await self._send(text)
        finally:
            self._sending = False
