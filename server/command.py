"""The participant's command path, sans I/O: clamp, rate limit, dead-man, flood.

Nothing here reads a clock, a socket or the database: every call gets the time ``now`` (s, on
any monotonic clock), so the rules are tested exactly with an injected clock
(tests/test_command.py). The websocket layer parses a message (``server.protocol``, the one
place where client numbers are checked) and hands the command to the trial, which asks its
:class:`CommandGate`; the runner thread asks the same gate for u_h before each tick.

- **Rate limit**: a token bucket of ``rate`` tokens per second holding at most ``burst``
  tokens (``max(BURST_MIN, rate * BURST_SECONDS)``), full at the start: a command takes one
  token or is dropped. Dropped commands are counted, not stored one by one: the trial records
  one ``rate-limited`` event per ``REPORT_PERIOD`` with the count.
- **Clamp**: a command faster than vmax is scaled down to it (``server.speed.cap``).
- **Dead-man** (:func:`applied`, the one place of the rule): a command older than
  ``deadman`` s counts as zero (a command exactly ``deadman`` s old still applies), and the
  tick is *stale*; no command yet, or one an emergency stop zeroed, is zero but not stale.
- **Flood** (:class:`Flood`, one per connection): at most ``limit`` messages a second are
  read from a client (the rest waits in its socket); one that keeps the reader at that limit
  for ``FLOOD_SECONDS`` seconds in a row is closed with code 1008.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from server.speed import cap

#: Burst allowance of the command rate limit, in seconds of the steady rate.
BURST_SECONDS = 0.1
#: The smallest burst allowance (commands), whatever the rate.
BURST_MIN = 2.0
#: Counts of dropped commands are reported at most this often (s).
REPORT_PERIOD = 1.0
#: A connection is closed after this many seconds in a row at its message limit.
FLOOD_SECONDS = 3
#: A connection's message limit, as a multiple of the command rate (at least FLOOD_MIN).
FLOOD_FACTOR = 4.0
#: The smallest message limit of a connection (messages/s).
FLOOD_MIN = 200.0
#: Tolerance of the token count, so that a refill summed from inexact float steps
#: (0.2 + 0.2 + ... ) still makes a whole token when it should.
_EPS = 1e-9

Status = Literal["ok", "clamped", "rate-limited", "ignored"]
#: A command as accepted: u_h (m/s, 2), its seq (-1: none) and when it was received (s, on
#: the clock of ``now``; -inf: none, or zeroed by an emergency stop).
Accepted = tuple[float, float, int, float]
#: u_h to apply (m/s, 2), the seq of the command it came from (-1: none), and whether the
#: dead-man rule zeroed it (stale).
Input = tuple[float, float, int, bool]

_NONE: Accepted = (0.0, 0.0, -1, -math.inf)


def applied(cmd: Accepted, now: float, deadman: float) -> Input:
    """The dead-man rule: the command ``cmd`` as applied at ``now`` (s).

    Zero once it is older than ``deadman`` s (exactly ``deadman`` old still applies), the seq
    staying that of the command; ``stale`` is True only then, when a command that was sent
    has run out, so a trial's stale share counts the ticks a participant's command came too
    late. No command (received -inf: none yet, or zeroed by an emergency stop) is zero and
    not stale. The API process and the worker processes both apply it.
    """
    uh_x, uh_y, seq, received = cmd
    if now - received > deadman:
        return 0.0, 0.0, seq, received != -math.inf
    return uh_x, uh_y, seq, False


@dataclass(frozen=True, slots=True)
class Verdict:
    """What became of one command."""

    status: Status
    u_h: tuple[float, float]
    """As accepted (m/s): clamped to vmax; (0, 0) if dropped or ignored."""


class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` held, full at the start.

    Parameters
    ----------
    rate : float
        Tokens per second, > 0.
    burst : float
        Most tokens held, >= 1.
    """

    def __init__(self, rate: float, burst: float) -> None:
        if not (0.0 < rate < math.inf and 1.0 <= burst < math.inf):
            raise ValueError(f"a token bucket needs rate > 0 and burst >= 1, got {rate}, {burst}")
        self.rate = rate
        self.burst = burst
        self._tokens = burst
        self._at: float | None = None

    def take(self, now: float) -> bool:
        """Take one token at time ``now`` (s); False (and nothing taken) if there is none."""
        at = self._at
        tokens = self._tokens
        if at is not None and now > at:
            tokens = min(self.burst, tokens + (now - at) * self.rate)
        if at is None or now > at:
            self._at = now
        if tokens >= 1.0 - _EPS:
            self._tokens = tokens - 1.0
            return True
        self._tokens = tokens
        return False


class CommandGate:
    """The rules of a trial's participant commands (see the module docstring).

    Parameters
    ----------
    rate : float
        Most commands accepted per second (``display.command_rate``).
    deadman : float
        A command older than this (s) counts as zero (``display.deadman``).

    The accepted command is one tuple, swapped whole, so the runner thread reads it without
    a lock while the event loop writes it.
    """

    def __init__(self, rate: float, deadman: float) -> None:
        self.deadman = deadman
        self.burst = max(BURST_MIN, rate * BURST_SECONDS)
        self._bucket = TokenBucket(rate, self.burst)
        # (uh_x, uh_y, seq, receive time): the accepted command.
        self._accepted = _NONE
        #: Called with the accepted command (raw) whenever it changes, in the thread that
        #: changed it: a trial stepped in a worker puts it in its shared slot.
        self.listener: Callable[[Accepted], None] | None = None
        self._dropped = 0
        self._reported: float | None = None
        self.dropped_total = 0

    def offer(
        self, seq: int, u_h: tuple[float, float], now: float, vmax: float, human: bool = True
    ) -> Verdict:
        """A command received at ``now``: rate-limit it, then (if a human drives) clamp it
        to vmax and make it the command applied. ``seq`` is echoed by the frames."""
        if not self._bucket.take(now):
            self._dropped += 1
            self.dropped_total += 1
            if self._reported is None:
                self._reported = now  # the first drop opens a report period
            return Verdict("rate-limited", (0.0, 0.0))
        if not human:
            return Verdict("ignored", (0.0, 0.0))
        accepted = cap(u_h[0], u_h[1], vmax)
        self._cmd = (accepted[0], accepted[1], seq, now)
        return Verdict("ok" if accepted == u_h else "clamped", accepted)

    def drops_due(self, now: float) -> int:
        """Commands dropped since the last report, if a report is due at ``now`` (at most
        once per ``REPORT_PERIOD`` after the first drop), else 0."""
        if self._dropped and self._reported is not None and now - self._reported >= REPORT_PERIOD:
            return self._take_drops(now)
        return 0

    def drops(self, now: float) -> int:
        """Commands dropped since the last report, reported now (a disconnect, the end)."""
        return self._take_drops(now) if self._dropped else 0

    def _take_drops(self, now: float) -> int:
        n, self._dropped = self._dropped, 0
        self._reported = now
        return n

    @property
    def command(self) -> Accepted:
        """The accepted command, raw: (uh_x, uh_y, seq, received)."""
        return self._accepted

    @property
    def _cmd(self) -> Accepted:
        return self._accepted

    @_cmd.setter
    def _cmd(self, cmd: Accepted) -> None:
        self._accepted = cmd
        listener = self.listener
        if listener is not None:
            listener(cmd)

    def current(self, now: float) -> Input:
        """u_h to apply at ``now``, its seq and whether it is stale (:func:`applied`)."""
        return applied(self._accepted, now, self.deadman)

    def reset(self) -> None:
        """Forget the command (a participant joined or left)."""
        self._cmd = _NONE

    def zero(self) -> None:
        """Zero the command now, keeping its seq (an emergency stop)."""
        self._cmd = (0.0, 0.0, self._cmd[2], -math.inf)


class Flood:
    """One connection's read budget: at most ``limit`` messages a second are read.

    :meth:`arrive` counts a message and says how long to wait before reading the next: 0
    under the limit, else until the current one-second window ends. The websocket layer
    waits, so a flood costs the event loop at most ``limit`` messages a second; the rest
    waits in the client's socket buffers (TCP pushes back on the sender). A client that
    fills ``seconds`` windows in a row is :attr:`flooding`, and is closed with 1008.

    Parameters
    ----------
    limit : float
        Messages per second read (``flood_limit(command_rate)``).
    seconds : int
        Full windows in a row before the connection counts as a flood.
    """

    def __init__(self, limit: float, seconds: int = FLOOD_SECONDS) -> None:
        self.limit = limit
        self.seconds = seconds
        self._start: float | None = None
        self._count = 0
        self._full = 0

    @property
    def flooding(self) -> bool:
        return self._full >= self.seconds

    def arrive(self, now: float) -> float:
        """Count one message at ``now`` (s); return the seconds to wait before the next."""
        start = self._start
        if start is None:
            start = self._start = now
        elif now - start >= 1.0:
            full = self._count >= self.limit
            if now - start < 2.0:  # the next window, which holds this message
                self._full = self._full + 1 if full else 0
                start = self._start = start + 1.0
            else:  # a whole window without a message breaks the run
                self._full = 0
                start = self._start = now
            self._count = 0
        self._count += 1
        if self._count >= self.limit:
            return max(0.0, start + 1.0 - now)
        return 0.0

    def reason(self) -> str:
        """The close reason (at most 123 bytes)."""
        return (
            f"message flood: {self.limit:g} messages/s or more for {self.seconds} s "
            "(limit FLOOD_FACTOR x command_rate)"
        )


def flood_limit(command_rate: float) -> float:
    """Messages per second a connection may send: FLOOD_FACTOR x the command rate, at least
    FLOOD_MIN (pings and commands alike)."""
    return max(FLOOD_MIN, FLOOD_FACTOR * command_rate)
