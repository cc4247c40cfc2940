"""The watch over a live trial's real robots: their events to the record, the log and the
console; a pause when they cannot be moved; a resume once they are well again.

A trial on real robots (a scenario with a ``[driver]`` table, docs/robots.md) owns one
:class:`RobotWatch` from the moment its :class:`~server.drivers.session.RobotSession` is
open. While the trial runs, the runner checks after each tick whether the tick's command
reached the robots (a plain read, :meth:`RobotSession.tick_check`) and pauses itself at once
if not; :meth:`RobotWatch.checked` (runner thread) then hands the pause to the event loop.
The watch task (event loop, every ``WATCH_PERIOD`` s) moves the driver's events into the
trial's events, the log and ``status`` messages, pauses a running trial whose driver turned
unhealthy, and resumes a trial that the driver paused once the driver has been healthy for
``RESUME_SETTLE`` s.

A trial's start on real robots goes through :func:`connect`: it refuses while another live
trial holds (or is connecting to) any of the same robots (:func:`claim`), then opens the
session in a worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Iterable
from typing import Any, Literal, Protocol

from server.drivers.session import DriverUnavailable, RobotSession, describe, resources
from server.errors import Conflict
from server.recorder import Recorder
from server.scenario import Driver as DriverTable
from server.scenario import Scenario, ScenarioError

log = logging.getLogger(__name__)

#: How often the watcher of a trial on real robots reads the driver's events and health (s).
WATCH_PERIOD = 0.02
#: A trial that the driver paused resumes once the driver has been healthy this long (s).
RESUME_SETTLE = 0.1

#: Who paused a trial (recorded with the pause event).
PausedBy = Literal["experimenter", "participant", "driver", "server"]


class Watched(Protocol):
    """What the watch needs of its trial (a :class:`server.trial.LiveTrial`)."""

    @property
    def id(self) -> str: ...
    @property
    def state(self) -> str: ...
    @property
    def paused_by(self) -> PausedBy | None: ...
    @property
    def closing(self) -> bool: ...
    @property
    def recorder(self) -> Recorder: ...
    @property
    def finished(self) -> asyncio.Event: ...
    @property
    def loop(self) -> asyncio.AbstractEventLoop: ...
    @property
    def t(self) -> float: ...

    # What they return (the landing of the control: LiveTrial's future) is not awaited here.
    def pause(self, reason: str = "pause", by: PausedBy = "experimenter") -> object: ...
    def resume(self, reason: str = "resume") -> object: ...
    def status(self, reason: str) -> None: ...


class RobotWatch:
    """The watch over one trial's robots.

    Parameters
    ----------
    trial : Watched
        The trial it pauses and resumes, and whose events it records.
    robots : RobotSession
        The trial's open robot session.
    """

    def __init__(self, trial: Watched, robots: RobotSession) -> None:
        self.trial = trial
        self.robots = robots
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        """Start watching (event loop; once)."""
        if self._task is None:
            self._task = self.trial.loop.create_task(self._watch(), name=f"robots-{self.trial.id}")

    def stop(self) -> None:
        """The trial ended (event loop): the last events in, the watch task cancelled."""
        self.drain()
        if self._task is not None:
            self._task.cancel()

    def checked(self, reason: str, t: float) -> None:
        """Runner thread: the runner paused itself after a tick whose command did not reach
        the robots; the trial pauses on the event loop."""
        with contextlib.suppress(RuntimeError):  # the loop is closing: shutdown zeroes them
            self.trial.loop.call_soon_threadsafe(self.driver_pause, reason)

    def driver_pause(self, reason: str) -> None:
        """The driver cannot move the robots: pause (unless already paused: an
        experimenter's pause stays the experimenter's)."""
        trial = self.trial
        if trial.state == "running":
            log.warning("trial %s paused at t = %.2f s: %s", trial.id, trial.t, reason)
            trial.pause(f"driver: {reason}", by="driver")

    async def _watch(self) -> None:
        """Events to the record, the log and the console; pause on bad health between
        ticks; resume a trial the driver paused once it has been healthy a while."""
        trial, robots = self.trial, self.robots
        healthy_since: float | None = None
        while not trial.finished.is_set():
            try:
                # Health while paused too: its changes tell the console whether the robots
                # could go on (as events), whoever paused.
                health = robots.health()
                self.drain()
                if trial.state == "running":
                    healthy_since = None
                    if not health.ok:
                        self.driver_pause(health.reason)
                elif trial.state == "paused" and trial.paused_by == "driver" and not trial.closing:
                    now = time.monotonic()
                    if not health.ok:
                        healthy_since = None
                    elif healthy_since is None:
                        healthy_since = now
                    elif now - healthy_since >= RESUME_SETTLE:
                        healthy_since = None
                        trial.resume("driver: healthy again")
            except Exception:  # keep watching: the tick's own check still pauses the trial
                log.exception("trial %s: watching the robots failed", trial.id)
            await asyncio.sleep(WATCH_PERIOD)

    def drain(self) -> None:
        """The driver's events since the last call: recorded (kind ``driver``, with the
        wall time ``at`` it happened), logged, and sent to every client as a ``status``."""
        events = self.robots.events()
        if not events:
            return
        trial = self.trial
        mono, wall, t = time.monotonic(), time.time(), trial.t
        for e in events:
            at = wall - (mono - e.t)
            trial.recorder.event(
                trial.id, t, "driver", {"event": e.kind, "message": e.message, "at": at}
            )
            well = e.kind in ("link-restored", "healthy")
            log.log(logging.INFO if well else logging.WARNING, "trial %s: %s", trial.id, e.message)
            trial.status(f"driver: {e.message}")


class Holder(Protocol):
    """A live trial, as :func:`claim` sees it."""

    @property
    def id(self) -> str: ...
    @property
    def state(self) -> str: ...
    @property
    def n(self) -> int: ...
    @property
    def driver(self) -> DriverTable | None: ...
    @property
    def robots(self) -> RobotSession | None: ...
    @property
    def connecting(self) -> bool: ...


def claim(trial: Holder, peers: Iterable[Holder]) -> None:
    """Refuse (Conflict) if another live trial holds any of ``trial``'s robots."""
    assert trial.driver is not None
    mine = resources(trial.driver, trial.n)
    for other in peers:
        if other is trial or other.driver is None:
            continue
        holds = other.robots is not None and other.state in ("running", "paused")
        if not (holds or other.connecting):
            continue
        shared = mine & resources(other.driver, other.n)
        if shared:
            raise Conflict(
                f"cannot start trial {trial.id}: trial {other.id} ({other.state}) drives "
                f"the same robots ({sorted(shared)[0]}); stop it first"
            )


class Starting(Holder, Protocol):
    """A live trial, as :func:`connect` sees it."""

    connecting: bool

    @property
    def scenario(self) -> Scenario: ...
    @property
    def closing(self) -> bool: ...
    @property
    def recorder(self) -> Recorder: ...

    def status(self, reason: str) -> None: ...


async def connect(trial: Starting, table: DriverTable, peers: Iterable[Holder]) -> RobotSession:
    """Open the robots of a ``created`` trial (event loop; the blocking part in a worker
    thread, at most ``READY_TIMEOUT`` s). Raises Conflict (another trial holds the same
    robots, the server is shutting down, or the trial changed meanwhile), DriverUnavailable
    (naming the driver, its address and why) or ScenarioError (measured poses that are no
    valid start), each also recorded as a ``driver`` event and told to the console."""
    if trial.connecting:
        raise Conflict(f"cannot start trial {trial.id}: it is connecting to its robots")
    if trial.closing:
        raise Conflict(f"cannot start trial {trial.id}: the server is shutting down")
    claim(trial, peers)
    trial.connecting = True
    trial.status(f"driver: connecting to the {describe(table)}")
    opening = asyncio.ensure_future(asyncio.to_thread(RobotSession.open, trial.scenario))
    try:
        # Shielded: if this request is cancelled, the thread still finishes, and a
        # session it opened is closed rather than left sending to the robots.
        session = await asyncio.shield(opening)
    except asyncio.CancelledError:
        opening.add_done_callback(close_when_opened)
        raise
    except (DriverUnavailable, ScenarioError) as exc:
        log.warning("trial %s: cannot start: %s", trial.id, exc)
        trial.recorder.event(trial.id, 0.0, "driver", {"event": "unavailable", "message": str(exc)})
        trial.status(f"driver: {exc}")
        raise
    finally:
        trial.connecting = False
    if trial.state != "created" or trial.closing:
        await asyncio.to_thread(session.close)
        why = "the server is shutting down" if trial.closing else f"it is {trial.state}"
        raise Conflict(f"cannot start trial {trial.id}: {why}")
    return session


def ready_event(robots: RobotSession) -> dict[str, Any]:
    """The ``driver`` event of robots that are ready for the trial."""
    return {
        "event": "ready",
        "message": f"{robots.description}: ready ({robots.mode} mode)",
        "mode": robots.mode,
        "startup": list(robots.startup),
    }


def robots_view(
    table: DriverTable | None, robots: RobotSession | None, state: str
) -> dict[str, Any] | None:
    """A trial's robots for the API: kind, mode, address, health (None before the start),
    or None for a simulated trial."""
    if table is None:
        return None
    if robots is not None and state in ("running", "paused"):
        return robots.view()
    return {"kind": table.kind, "mode": table.mode, "address": describe(table), "health": None}


def close_when_opened(opening: asyncio.Future[RobotSession]) -> None:
    """Done-callback of an abandoned connection attempt: close what it opened (in a thread
    of its own: closing waits for the final zero to leave)."""
    if opening.cancelled() or opening.exception() is not None:
        return
    session = opening.result()
    threading.Thread(target=session.close, name="hrn-close-robots", daemon=True).start()
