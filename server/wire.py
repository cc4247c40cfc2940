"""Websocket frames on the wire: encoded once per role, written straight to each socket.

Every client of a role gets the same ``frame`` message, and a server's websocket frames are
not masked (RFC 6455, section 5.1), so the bytes on the wire are the same for all of them:
:func:`text_frame` builds them once per role per display frame, and :class:`Wire` writes
them to each connection's transport. The ASGI send they skip (starlette's and uvicorn's
per-message layers, a websockets ``Frame`` built, serialised and joined for every client,
and a task switch per client to run it) was most of the fan-out's Python time per message
(docs/server.md, *Capacity*).

Only uvicorn's ``websockets-sansio`` protocol (what ``hrn serve`` runs) is written to this
way; with anything else (another server, starlette's test client) :meth:`Wire.of` is None
and the frames take the ASGI send. Writing whole frames to the transport keeps the
protocol's own state right: it tracks no outgoing data frames, and its own writes (the
handshake, pings, the close) are whole frames too, in the transport's order.
"""

from __future__ import annotations

import asyncio
import socket
import struct
from typing import Any, Protocol

from websockets.protocol import State

#: The kernel's send buffer of each websocket (bytes; the kernel doubles it for its own
#: bookkeeping): what may wait for a client that does not read before its frames are
#: skipped. The default (up to megabytes on loopback) held tens of seconds of frames for a
#: stalled observer, which then saw them that late; this holds a fraction of a second at
#: the display rate, and still several frames of any size for a client that reads.
SEND_BUFFER = 65536

#: FIN set, opcode 1 (text): a whole text message in one frame.
_TEXT = 0x81
#: FIN set, opcode 8: a close frame.
_CLOSE = 0x88
#: Payload lengths above these take a 16-bit, then a 64-bit extended length (RFC 6455 5.2).
_SHORT, _MEDIUM = 125, 0xFFFF


def text_frame(payload: bytes) -> bytes:
    """The unmasked websocket frame of one whole text message (``payload``: its UTF-8)."""
    n = len(payload)
    if n <= _SHORT:
        head = bytes((_TEXT, n))
    elif n <= _MEDIUM:
        head = struct.pack("!BBH", _TEXT, 126, n)
    else:
        head = struct.pack("!BBQ", _TEXT, 127, n)
    return head + payload


def close_frame(code: int, reason: str) -> bytes:
    """The unmasked close frame with ``code`` and ``reason`` (cut to the 123 bytes a
    control frame has room for)."""
    body = struct.pack("!H", code) + reason.encode()[:123]
    return bytes((_CLOSE, len(body))) + body


class _Sansio(Protocol):
    """What is used of uvicorn's ``WebSocketsSansIOProtocol``."""

    transport: asyncio.Transport
    close_sent: bool
    handshake_complete: bool
    conn: Any


class Wire:
    """One websocket connection's transport, for whole frames written past the ASGI send.

    Build it with :meth:`of`, after the handshake (``websocket.accept``).
    """

    def __init__(self, protocol: _Sansio) -> None:
        self._protocol = protocol

    @classmethod
    def of(cls, ws: Any) -> Wire | None:
        """The wire of a starlette ``WebSocket`` served by uvicorn's websockets-sansio
        protocol (reached through the ASGI receive callable uvicorn hands to the app), or
        None for any other server."""
        from uvicorn.protocols.websockets.websockets_sansio_impl import (
            WebSocketsSansIOProtocol,
        )

        inner = getattr(getattr(ws, "_receive", None), "__self__", None)
        if not isinstance(inner, WebSocketsSansIOProtocol) or not inner.handshake_complete:
            return None
        sock = inner.transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        return cls(inner)

    def write(self, frame: bytes) -> bool:
        """Write ``frame`` (from :func:`text_frame`) if the connection is open and everything
        written before it has gone to the kernel; False when it is skipped: the connection
        is closing, or an earlier message still waits in the transport's buffer (a client
        that does not read fast enough gets the newest frame once it has caught up, never a
        queue)."""
        p = self._protocol
        transport = p.transport
        if (
            p.close_sent
            or transport.is_closing()
            or transport.get_write_buffer_size()
            or p.conn.state is not State.OPEN
        ):
            return False
        transport.write(frame)
        return True
