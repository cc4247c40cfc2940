"""A live trial's participant: the one connection that may send commands, what becomes of
each command, and what the trial does when the participant joins or leaves.

A :class:`server.trial.LiveTrial` owns one :class:`Seat`. Everything here runs on the event
loop except :meth:`Seat.input`, which the runner thread calls before each tick:

- a command (:meth:`Seat.command`) goes through the trial's
  :class:`server.command.CommandGate` (rate limit, clamp to vmax, dead-man); accepted and
  ignored commands are recorded one row each, dropped ones as counts in ``rate-limited``
  events, at most one a second;
- a join (:meth:`Seat.join`) gives the control back to the participant after a model took
  over, resumes a trial paused by the participant's disconnect, and starts an ``autostart``
  trial;
- a leave (:meth:`Seat.leave`: the connection dropped, or its heartbeat lapsed) follows
  ``display.on_disconnect``: ``pause``, ``model`` (the scenario's operator model takes
  over) or ``continue`` (zero input once the dead-man timeout passes).
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING, Any

from server.broadcast import Client
from server.capacity import AtCapacity
from server.command import CommandGate, Verdict
from server.drivers.session import DriverUnavailable
from server.errors import Conflict
from server.protocol import Command
from server.scenario import ScenarioError

if TYPE_CHECKING:
    from server.trial import LiveTrial

log = logging.getLogger(__name__)

#: The participant is told of dropped commands at most this often (s).
RATE_WARNING_PERIOD = 1.0


class Seat:
    """The participant's seat in ``trial``: at most one client in it, and its commands
    (clock: ``time.monotonic``)."""

    def __init__(self, trial: LiveTrial) -> None:
        self.trial = trial
        display = trial.display
        self.gate = CommandGate(display.command_rate, display.deadman)
        self.client: Client | None = None
        self.has_joined = False
        self._rate_warned = -math.inf

    def input(self) -> tuple[float, float, int, bool]:
        """Runner thread: u_h (m/s) to apply now, the seq of its command and whether it is
        stale: the accepted command, zero once older than the dead-man timeout
        (``server.command.applied``)."""
        return self.gate.current(time.monotonic())

    def command(self, cmd: Command, now: float) -> Verdict:
        """Take a participant command received at ``now`` (``time.monotonic``); return what
        became of it (``ok``, ``clamped``, ``rate-limited``, ``ignored``, and u_h as
        accepted). Accepted and ignored commands are recorded one row each; dropped ones are
        counted, and the count recorded as a ``rate-limited`` event once a second."""
        trial, gate = self.trial, self.gate
        u_h = (cmd.vx, cmd.vy)
        verdict = gate.offer(cmd.seq, u_h, now, trial.vmax, human=trial.control == "human")
        if verdict.status != "rate-limited":
            wall = time.time()
            trial.recorder.command(
                trial.id, wall, trial.t, cmd.seq, u_h, verdict.u_h, verdict.status
            )
        dropped = gate.drops_due(now)
        if dropped:
            self._dropped(dropped)
        return verdict

    def _dropped(self, count: int) -> None:
        """Record ``count`` commands dropped by the rate limit since the last report."""
        trial = self.trial
        trial.recorder.event(
            trial.id,
            trial.t,
            "rate-limited",
            {"dropped": count, "command_rate": trial.display.command_rate},
        )

    def rate_warning_due(self, now: float) -> bool:
        """Whether to tell the participant about dropped commands (at most once per
        ``RATE_WARNING_PERIOD``); ``now`` on ``time.monotonic``."""
        if now - self._rate_warned >= RATE_WARNING_PERIOD:
            self._rate_warned = now
            return True
        return False

    def join(self, client: Client) -> None:
        """A participant connected (the caller checked there was none)."""
        trial = self.trial
        self.client = client
        rejoin, self.has_joined = self.has_joined, True
        t = trial.t
        trial.recorder.event(trial.id, t, "rejoin" if rejoin else "connect", {})
        self.gate.reset()
        if trial.control == "model" and not trial.model_spec:
            trial.control = "human"
            trial.recorder.event(trial.id, t, "human_takeover", {})
        trial.status("connect")
        if trial.state == "paused" and trial.pause_reason == "disconnect":
            trial.resume("rejoin")
        elif trial.state == "created" and trial.record.autostart:
            if trial.ready:
                try:
                    trial.start()
                except AtCapacity as exc:
                    self._refused(exc)
            else:
                trial.loop.create_task(self._autostart(), name=f"autostart-{trial.id}")

    async def _autostart(self) -> None:
        try:
            await self.trial.begin()
        except AtCapacity as exc:
            self._refused(exc)
        except (Conflict, DriverUnavailable, ScenarioError) as exc:
            log.warning("trial %s: autostart failed: %s", self.trial.id, exc)

    def _refused(self, exc: AtCapacity) -> None:
        """The autostart found no place: the trial stays ``created`` (the experimenter may
        start it later), the refusal is recorded and every client is told."""
        trial = self.trial
        log.warning("trial %s: autostart refused: %s", trial.id, exc)
        trial.recorder.event(trial.id, 0.0, "at-capacity", {"reason": str(exc), **exc.extra()})
        trial.status(f"waiting: {exc}")

    def leave(self, client: Client, why: str | None = None) -> None:
        """The participant's connection dropped (or its heartbeat lapsed: ``why``): follow
        ``display.on_disconnect``."""
        if self.client is not client:
            return
        trial = self.trial
        self.client = None
        self.gate.reset()
        dropped = self.gate.drops(time.monotonic())
        if dropped:
            self._dropped(dropped)
        if trial.state in ("finished", "interrupted"):
            return
        policy = trial.display.on_disconnect
        t = trial.t
        data: dict[str, Any] = {"policy": policy}
        if why is not None:
            data["reason"] = why
        trial.recorder.event(trial.id, t, "disconnect", data)
        if policy == "pause" and trial.state == "running":
            trial.pause("disconnect", by="participant")
        elif policy == "pause" and trial.state == "paused" and trial.paused_by == "driver":
            # The driver's pause would resume by itself: it is the participant's now.
            trial.pause_reason, trial.paused_by = "disconnect", "participant"
            trial.recorder.event(
                trial.id, t, "pause", {"reason": "disconnect", "by": "participant"}
            )
            trial.status("disconnect")
        elif policy == "model":
            trial.take_over()
            trial.recorder.event(
                trial.id,
                t,
                "model_takeover",
                {"model": trial.scenario.operator.model, "gain": trial.gain, "vmax": trial.vmax},
            )
            trial.status("disconnect")
        else:
            trial.status("disconnect")
