"""When the fan-out process dies (``server.fanout``): its exit is reaped and told, the
sockets it held are closed with ``LOST_CLOSE`` from the API process's duplicates, and it is
replaced up to ``RESTARTS`` times, after which observers stay on the event loop."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import subprocess
from collections.abc import Iterable

from server.wire import close_frame

log = logging.getLogger("server.fanout")

#: The close code of an adopted client whose fan-out process died (1011: internal error).
LOST_CLOSE = 1011
#: How many times a fan-out process that died is replaced.
RESTARTS = 3
#: Seconds a socket closed with ``LOST_CLOSE`` stays open for its close frame to go out.
LOST_LINGER = 1.0


class Deaths:
    """The fan-out process's deaths: how many (against ``RESTARTS``), whether the server is
    stopping it (an exit then is no death), and the sockets closed with ``LOST_CLOSE``
    that stay open ``LOST_LINGER`` s more."""

    def __init__(self) -> None:
        self.count = 0
        self.stopping = False
        self.lingering: set[socket.socket] = set()

    @property
    def usable(self) -> bool:
        """Whether a fan-out process may still be started (not past its restarts)."""
        return self.count <= RESTARTS

    def give_up(self) -> None:
        """No fan-out process from now on (one could not even start)."""
        self.count = RESTARTS + 1

    def buried(
        self,
        proc: subprocess.Popen[bytes] | None,
        loop: asyncio.AbstractEventLoop | None,
        observers: int,
    ) -> None:
        """The process ``proc`` is gone (its channel closed), with ``observers`` sockets:
        reap it, count the death unless the server stopped it, and say so."""
        pid, code = (None, None) if proc is None else (proc.pid, reap(proc, loop))
        if self.stopping:
            log.info("fan-out process %s stopped (exit code %s)", pid, code)
            return
        self.count += 1
        log.error(
            "fan-out process %s died (exit code %s): its %d observers are closed with %d; %s",
            pid,
            code,
            observers,
            LOST_CLOSE,
            "the next observer starts a new one"
            if self.usable
            else "observers stay on the event loop from now on",
        )

    def close(self, socks: Iterable[socket.socket], loop: asyncio.AbstractEventLoop | None) -> None:
        """Close the sockets of a process that died with ``LOST_CLOSE`` (``lost``)."""
        frame = close_frame(LOST_CLOSE, "the server's fan-out process died; reconnect")
        for sock in socks:
            lost(sock, frame, loop, self.lingering)

    def aclose(self) -> None:
        """Close the sockets still lingering now."""
        for sock in list(self.lingering):
            sock.close()
        self.lingering.clear()


def lost(
    sock: socket.socket,
    frame: bytes,
    loop: asyncio.AbstractEventLoop | None,
    lingering: set[socket.socket],
) -> None:
    """Close an adopted socket whose fan-out process died: the close frame, the end of the
    stream, and the descriptor ``LOST_LINGER`` s later (at once, unread data would reset
    the connection before the client read the close)."""
    with contextlib.suppress(OSError):
        sock.setblocking(False)
        sock.send(frame)
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_WR)
    if loop is None or loop.is_closed():
        sock.close()
        return

    def drop() -> None:
        with contextlib.suppress(OSError):
            while sock.recv(65536):
                pass
        sock.close()
        lingering.discard(sock)

    lingering.add(sock)
    loop.call_later(LOST_LINGER, drop)


def reap(proc: subprocess.Popen[bytes], loop: asyncio.AbstractEventLoop | None) -> int | None:
    """The exit code of a fan-out process whose channel closed (it has exited, or is about
    to: else it is killed and waited for in a thread)."""
    try:
        return proc.wait(0.1)
    except subprocess.TimeoutExpired:
        proc.kill()
        if loop is not None and not loop.is_closed():
            loop.run_in_executor(None, proc.wait)
        return None
