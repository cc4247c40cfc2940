"""One stepping thread for many trials: a worker's trials on a shared tick grid.

Why: with a thread per trial, K trials at dt = 10 ms wake 100 K times a second, and each
wake-up is a futex, a GIL handoff and a context switch, a cost of its own beside the ticks'
arithmetic that grows with K (docs/speed.md measures both). A group wakes once per grid
point and steps every trial that is due in that one wake-up.

The grid: ``origin + j dt`` for each dt, ``origin`` the ``time.monotonic()`` at which the
group was made. A trial's deadlines (re)start, at its start, resume or resync, at the next
grid point of its dt (:meth:`TickGroup.point`), at most one dt later than on a thread of its
own, so that the trials of one dt are due at the same instants. With ``phases`` P > 1 the
grid of a trial is shifted by p dt / P, p its phase (the one with the fewest trials when it
joined): a wake-up then steps about K / P trials, P times per dt, which trades wake-ups for
the lateness a round's work gives its last trial (docs/speed.md measures both).

A round: the thread asks every trial when its next tick is due (``Runner._next_due``, the
rule a runner's own thread follows too) and steps each one that is due (``Runner._tick``,
the same tick), earliest deadline first, ties in an order that rotates by one at each round
of more than one trial (the r-th such round starts at the r-th trial, in the order they were
added) so that no trial is always last; then it looks again at once (a trial behind
catches up by stepping without waiting, as on its own thread) or, with nothing due, sleeps
until the earliest deadline (untimed when nothing runs: no busy loop). A trial that stops
ends there (its last rows, ``on_end``); one whose tick raised ends with ``"error"``, and the
others go on.

Each trial measures its lateness against its own deadline, so the last trial of a round is
late by the round's work before it; the group keeps the lateness of the first and of the last
step of each round (:meth:`TickGroup.timing`) to show how much.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import TYPE_CHECKING

from server.histogram import quantile
from server.runner import LATENESS_BIN, LATENESS_BINS, EndReason, raise_priority

if TYPE_CHECKING:
    from server.runner import Runner

log = logging.getLogger(__name__)

#: Seconds ``close`` waits for the group's thread.
CLOSE_TIMEOUT = 5.0


class TickGroup:
    """Steps its runners (``Runner(..., group=this)``) on one thread, on a shared tick grid.

    Parameters
    ----------
    name : str
        The thread's name.
    phases : int
        Phase offsets of the grid the trials are spread over, >= 1 (1: all on one grid).
    """

    def __init__(self, name: str = "hrn-ticks", phases: int = 1) -> None:
        if isinstance(phases, bool) or not isinstance(phases, int) or phases < 1:
            raise ValueError(f"a tick group needs phases >= 1 (an int), got {phases!r}")
        self.name = name
        self.phases = phases
        self.origin = time.monotonic()
        #: Set by any change to a member (pause, resume, stop...) and by add: the thread
        #: looks again at once.
        self.wake = threading.Event()
        self.priority = "normal"
        """The thread's scheduling (``raise_priority``), once a realtime runner joined."""
        self.rounds = 0
        """Wake-ups that stepped at least one tick."""
        self.steps = 0
        """Ticks stepped."""
        self._lock = threading.Lock()
        self._members: list[Runner] = []
        self._phase: dict[Runner, int] = {}
        self._thread: threading.Thread | None = None
        self._closing = False
        self._want_priority = False
        self._first = [0] * LATENESS_BINS
        self._last = [0] * LATENESS_BINS
        self._last_max = 0.0

    # -- any thread ----------------------------------------------------------------------------

    def point(self, now: float, dt: float, origin: float | None = None) -> int:
        """The index j of the first grid point of ``dt``, ``origin + j dt`` (the group's
        origin by default), at or after ``now`` (s on ``time.monotonic()``)."""
        at = self.origin if origin is None else origin
        return max(0, math.ceil((now - at) / dt))

    def grid(self, runner: Runner, now: float) -> tuple[float, int]:
        """``runner``'s grid, its origin (s) and the index of its first point at or after
        ``now``: its deadlines are ``origin + j dt`` from there on."""
        dt = runner.dt
        origin = self.origin + self._phase.get(runner, 0) * dt / self.phases
        return origin, self.point(now, dt, origin)

    def add(self, runner: Runner) -> None:
        """Step ``runner`` from the next grid point of its dt on (``Runner.start`` calls
        this); starts the thread at the first."""
        if runner.group is not self:
            raise ValueError("a runner joins the group it was made with (Runner(group=...))")
        with self._lock:
            if self._closing:
                raise RuntimeError(f"tick group {self.name} is closed: no trial may join")
            held = [0] * self.phases
            for phase in self._phase.values():
                held[phase] += 1
            self._phase[runner] = held.index(min(held))
            runner._restart(time.monotonic())
            runner.priority = self.priority
            self._members.append(runner)
            self._want_priority |= runner.realtime
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name=self.name, daemon=True)
                self._thread.start()
        self.wake.set()

    @property
    def members(self) -> int:
        """Trials stepped now."""
        return len(self._members)

    def stepping(self) -> bool:
        """Whether the calling thread is the group's (which must not wait for itself)."""
        return threading.current_thread() is self._thread

    def timing(self) -> dict[str, float | int | str]:
        """Rounds, ticks, the thread's priority, and the lateness (s) of the first and of the
        last tick of each round against its deadline, p50 and p99 (upper bin edges), the
        last's max."""
        first, last, n = list(self._first), list(self._last), self.rounds
        return {
            "rounds": n,
            "steps": self.steps,
            "priority": self.priority,
            "first_p50": quantile(first, n, 0.50, LATENESS_BIN),
            "first_p99": quantile(first, n, 0.99, LATENESS_BIN),
            "last_p50": quantile(last, n, 0.50, LATENESS_BIN),
            "last_p99": quantile(last, n, 0.99, LATENESS_BIN),
            "last_max": self._last_max,
        }

    def close(self, timeout: float = CLOSE_TIMEOUT) -> None:
        """End the thread; the trials still in the group end with ``"stop"`` first."""
        with self._lock:
            self._closing = True
            thread = self._thread
        self.wake.set()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    # -- the group's thread --------------------------------------------------------------------

    def _loop(self) -> None:
        wake, monotonic = self.wake, time.monotonic
        nbins, width = LATENESS_BINS - 1, LATENESS_BIN
        turn = 0
        while True:
            wake.clear()
            with self._lock:
                if self._closing:
                    break
                members = list(self._members)
                raise_now = self._want_priority and self.priority == "normal"
                self._want_priority = False
            if raise_now:
                self._raise()
            now = monotonic()
            n = len(members)
            due: list[tuple[float, int, Runner]] = []
            earliest = math.inf
            for i, runner in enumerate(members):
                at = runner._next_due(now)
                if at is None:
                    self._end(runner, "stop")
                elif at <= now:
                    due.append((at, (i - turn) % n, runner))
                elif at < earliest:
                    earliest = at
            if not due:
                wake.wait(None if earliest == math.inf else earliest - monotonic())
                continue
            if len(due) > 1:
                # Counted only here: rounds of one trial between them (another dt, a trial
                # catching up) would otherwise give the shared rounds one order every time.
                turn += 1
                due.sort(key=_order)
            last = len(due) - 1
            ended: list[tuple[Runner, EndReason]] = []
            for place, (at, _, runner) in enumerate(due):
                if place == 0:
                    self._first[min(int((monotonic() - at) / width), nbins)] += 1
                if place == last:
                    late = monotonic() - at
                    self._last[min(int(late / width), nbins)] += 1
                    if late > self._last_max:
                        self._last_max = late
                try:
                    if runner._tick():
                        ended.append((runner, "duration"))
                except Exception as exc:
                    ended.append((runner, runner._failed(exc)))
            self.rounds += 1
            self.steps += len(due)
            # Ended once the round is counted: whoever reads the timing on an end finds its
            # last tick in it.
            for runner, reason in ended:
                self._end(runner, reason)
        with self._lock:
            left, self._members = self._members, []
        for runner in left:
            self._end(runner, "stop")

    def _raise(self) -> None:
        priority = raise_priority()
        with self._lock:
            self.priority = priority
            for runner in self._members:
                runner.priority = priority

    def _end(self, runner: Runner, reason: EndReason) -> None:
        with self._lock:
            if runner in self._members:
                self._members.remove(runner)
            self._phase.pop(runner, None)
        try:
            runner._finish(reason)
        except Exception:
            # The others go on: the group's thread is theirs too.
            log.exception("tick group %s: the end of a trial failed", self.name)


def _order(entry: tuple[float, int, Runner]) -> tuple[float, int]:
    """Earliest deadline first, then the round's rotating place."""
    return entry[0], entry[1]
