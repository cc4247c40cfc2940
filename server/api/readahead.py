"""The websocket protocol ``hrn serve`` runs: uvicorn's ``websockets-sansio``, reading one
message ahead of the app.

uvicorn pauses reading a connection as soon as it has queued one message for the app, and
resumes once the app has taken it: two ``epoll_ctl`` system calls (and a loop turn's
bookkeeping) for every message a participant sends, 60 a second each, ~11 us a message on
the event loop at 20 trials (docs/server.md, "Round 19: command path"). :class:`ReadAhead`
pauses only once a second message waits: a client whose messages the handler keeps up with
is never paused, and one that sends faster than it reads (a flood, or an overloaded loop)
still waits in its socket buffers, with at most ``READ_AHEAD`` messages (and the rest of
the bytes of one read) held here. Everything else is uvicorn's.
"""

from __future__ import annotations

from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

#: Messages queued for the app before reading pauses (uvicorn's own protocol: 1).
READ_AHEAD = 2

__all__ = ["READ_AHEAD", "ReadAhead"]


class ReadAhead(WebSocketsSansIOProtocol):
    """uvicorn's sans-I/O websocket protocol, pausing reads at ``READ_AHEAD`` queued
    messages instead of one (see the module docstring)."""

    def send_receive_event_to_app(self) -> None:
        if self.read_paused or self.queue.qsize() + 1 >= READ_AHEAD:
            super().send_receive_event_to_app()  # queues it and pauses reading
            return
        # uvicorn pauses unless it is paused already: say so while it queues the message.
        self.read_paused = True
        try:
            super().send_receive_event_to_app()
        finally:
            self.read_paused = False
