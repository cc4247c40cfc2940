"""When a trial's frames go: a display clock without I/O (``FrameClock``), and the sleep
until a time on the event loop's clock that the broadcaster's task uses with it
(``server.broadcast.Broadcaster``)."""

from __future__ import annotations

import asyncio
import math

#: A frame that found no new tick while the trial ticks looks again after this share of a
#: tick (or of a display period, if shorter), until the next frame is due.
RETRY_SHARE = 0.5
#: Periods the participant's frame may lag its deadline and still go (the observers': 1).
PARTICIPANT_SLACK = 2


class FrameClock:
    """When a trial's frames go (sans I/O: the broadcaster's task sleeps and publishes).

    Frame i is due at i * ``period`` on the event loop's clock. Every trial's fan-out at
    the same rate so wakes on the same grid: the loop runs them all in one turn, and a
    client process gets one burst of frames a period rather than a wake-up per trial (a
    wake-up costs the sender's send and the client more than the frame itself). A frame
    more than a period late skips the frames it missed (no burst to catch up). A frame that
    finds no new tick while the trial is ticking (the one before it went late and took the
    newest, or the tick lands late) looks again every ``retry`` s until the next frame is
    due: it goes when the tick lands, not a whole period later. A trial that had no new
    tick all period (paused, ended) is looked at once a period, and counted only in the
    first such period.

    ``slack`` is how many periods a frame may lag its deadline and still go (and still wait
    for its tick): 1 for the observers (the rule above), ``PARTICIPANT_SLACK`` = 2 for the
    participant, the one client in a closed loop. A stall of the loop (a full garbage
    collection took 32 ms at K = 20) then costs the participant no frame: the frame it
    delayed goes late, and the next ones go with the next ticks (one frame per new tick,
    none more than ``slack`` periods late), until they are back on the grid.
    """

    def __init__(self, period: float, retry: float, slack: int = 1) -> None:
        if slack < 1:
            raise ValueError(f"slack: expected at least 1 period, got {slack}")
        self.period = period
        self.retry = retry
        self.slack = slack
        self.i: int | None = None  # the frame due last
        self._moving = False  # whether the last frame looked at had a new tick
        #: Display periods with no frame: skipped because the fan-out woke more than a
        #: period late (``late``), or, while the trial ticked, with no tick newer than the
        #: last frame's even at the looks again (``idle``; a trial not yet started, paused
        #: or ended counts none: the first period of a pause counts one).
        self.late = 0
        self.idle = 0

    def after(self, fresh: bool | None, now: float) -> float:
        """After a look (``fresh`` as for :meth:`looked`; None before the first): the loop
        time of the next look, ``now`` or earlier to look at once."""
        if fresh is not None:
            again = self.looked(fresh, now)
            if again is not None:
                return again
        at = self.next(now)
        return now if at is None else at

    def next(self, now: float) -> float | None:
        """The next frame: the loop time to sleep until, None to look at once."""
        period = self.period
        i = math.floor(now / period) if self.i is None else self.i
        i += 1
        behind = now - i * period
        if behind > self.slack * period:  # as late as that still goes: skip to it
            missed = math.floor(behind / period) - (self.slack - 1)
            self.late += missed
            i += missed
        self.i = i
        return i * period if behind < 0 else None

    def looked(self, fresh: bool, now: float) -> float | None:
        """After a look at the trial's newest tick (``fresh``: it was new, and the frame
        went): the loop time of the next look in this period, or None."""
        if fresh:
            self._moving = True
            return None
        assert self.i is not None, "next() before looked()"
        if self._moving and (self.i + self.slack) * self.period - now > self.retry:
            return now + self.retry
        if self._moving:  # a ticking trial's period without a frame
            self.idle += 1
        self._moving = False
        return None


async def sleep_until(loop: asyncio.AbstractEventLoop, when: float) -> None:
    """Sleep until the loop's clock reads ``when`` (``asyncio.sleep`` takes a delay, which
    would put each caller's wake-up a little off the shared grid)."""
    woken: asyncio.Future[None] = loop.create_future()
    handle = loop.call_at(when, _wake, woken)
    try:
        await woken
    finally:
        handle.cancel()


def _wake(woken: asyncio.Future[None]) -> None:
    if not woken.done():
        woken.set_result(None)
