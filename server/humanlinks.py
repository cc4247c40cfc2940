"""The human's own links: the frames the participant is shown, the commands the robots get.

Two links, each one lane of a :class:`server.links.Schedule` (``[display]``: ``delay``,
``jitter``, ``loss`` for the frames; ``command_delay``, ``command_jitter``, ``command_loss``
for the commands), each carrying one 2-vector a tick (docs/model.md, "The human's links"):

- the *display* link carries the frame of tick k, z[k], sent at k; it is shown from the
  first tick >= k + d, d the message's arrival offset (>= 1 tick);
- the *command* link carries u_h[k] as the participant (or the operator model) sent it at
  tick k; the robots get it from tick k + d on.

The receiver of either link holds the newest-sent message that has arrived: a message sent
before the one held is ignored when it arrives (so jitter never shows an older frame after
a newer one), and a lost message leaves the last one held. Until the first message arrives
the display shows the state of tick 0, and the robots get zero. These links carry no energy
(the paper's human port is at the robots: W is measured with the command the robots got).

Sans-I/O: no clock here, only tick numbers. A direction whose keys are all zero has no link
at all (the caller keeps today's path, at no cost).
"""

from __future__ import annotations

import heapq

import numpy as np
from numpy.typing import NDArray

from server import links
from server.links import LinkSpec, Schedule
from server.scenario import Display, Scenario

FloatArray = NDArray[np.float64]

__all__ = ["HumanLinks", "Link", "commands_active", "display_active"]


def display_active(display: Display) -> bool:
    """Whether the frames the participant sees go through a link (any of ``delay``,
    ``jitter``, ``loss`` non-zero)."""
    return bool(display.delay or display.jitter or display.loss)


def commands_active(display: Display) -> bool:
    """Whether the commands go through a link (any of ``command_delay``,
    ``command_jitter``, ``command_loss`` non-zero)."""
    return bool(display.command_delay or display.command_jitter or display.command_loss)


class Link:
    """One lane carrying a 2-vector a tick; the receiver holds the newest-sent arrived one.

    Parameters
    ----------
    schedule : Schedule
        When each message arrives (lanes = 1); ``emit`` is called once per sent message,
        with the send tick.
    tick : int
        The send tick of the value held at the start (a message sent at or before it is
        ignored when it arrives).
    value : array with shape (2,)
        The value held at the start.
    """

    def __init__(self, schedule: Schedule, tick: int, value: FloatArray) -> None:
        self.schedule = schedule
        #: The send tick of the value held.
        self.tick = tick
        #: The value held, shape (2,): written in place (callers may keep a view).
        self.value = np.array(value, dtype=np.float64)
        # In flight: (arrival tick, send tick, x, y); at most max_ticks entries.
        self._flight: list[tuple[int, int, float, float]] = []

    def send(self, k: int, x: float, y: float) -> None:
        """Send the message of tick k (k increasing from call to call)."""
        offsets, _ = self.schedule.emit(k)
        d = int(offsets[0])
        if d >= 1:  # links.LOST and links.UNSENT never arrive
            heapq.heappush(self._flight, (k + d, k, x, y))

    def receive(self, k: int) -> None:
        """Take what has arrived by tick k: the newest-sent message, if newer than the one
        held, is held from now on."""
        flight = self._flight
        while flight and flight[0][0] <= k:
            _, sent, x, y = heapq.heappop(flight)
            if sent > self.tick:
                self.tick = sent
                self.value[0] = x
                self.value[1] = y

    @property
    def in_flight(self) -> int:
        """Messages sent and not arrived yet (lost ones are not counted)."""
        return len(self._flight)


class HumanLinks:
    """The display and command links of one simulation; either may be absent (None).

    Built by :meth:`of` for a scenario (None when no human link is set) and changed live
    by :meth:`update`: a link switched on starts from what the participant saw (the
    display) or what the robots got (the commands), a link changed keeps its messages in
    flight (only later messages follow the new keys), a link switched off is gone.
    """

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.display: Link | None = None
        self.commands: Link | None = None

    @classmethod
    def of(cls, scenario: Scenario, k: int, z: FloatArray, u: FloatArray) -> HumanLinks | None:
        """The links of ``scenario`` at tick k (z[k] shown, u the command the robots got
        last), or None when neither is set."""
        if not links.human_active(scenario.display):
            return None
        out = cls(scenario.sim.dt)
        out.update(scenario, k, z, u)
        return out

    def update(self, scenario: Scenario, k: int, z: FloatArray, u: FloatArray) -> None:
        """Apply the ``[display]`` link keys of ``scenario`` at tick k, between two steps:
        the frame of tick k has been shown (z[k]), the command of tick k not sent yet."""
        d = scenario.display
        if display_active(d):
            schedule = Schedule(
                LinkSpec.for_display(scenario), self.dt, links.seed(scenario, "display"), k + 1
            )
            if self.display is None:
                self.display = Link(schedule, k, z)
            else:
                self.display.schedule = schedule
        else:
            self.display = None
        if commands_active(d):
            schedule = Schedule(
                LinkSpec.for_commands(scenario), self.dt, links.seed(scenario, "commands"), k
            )
            if self.commands is None:
                # Held: what the robots got last (zero before the first tick).
                self.commands = Link(schedule, k - 1, u)
            else:
                self.commands.schedule = schedule
        else:
            self.commands = None
