"""Websocket fan-out: frames at the display rate, encoded once, newest only to a slow client.

The :class:`Broadcaster` of a trial wakes at the display rate (deadlines on the event loop
clock, ``server.frameclock``), takes the runner's newest tick, encodes one frame per role
with orjson and offers it to every client (``server.fanclient.Client``: one frame slot, a
slow client skips frames). The participant's frames have a clock of their own on the same
grid, which sends a frame late rather than skip it (``FrameClock.slack``).

Each trial's :class:`server.framestats.FrameStats` counts what the fan-out delivered: the
latency from a frame's encoding to the end of its send, and the frames of each role
(:meth:`Broadcaster.stats`).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson
from numpy.typing import NDArray

from server.fanclient import Client as Client  # still server.broadcast.Client for its users
from server.frameclock import PARTICIPANT_SLACK, RETRY_SHARE, FrameClock, sleep_until
from server.framestats import FrameStats
from server.linkwatch import LINKS_RATE
from server.protocol import VERSION
from server.rows import RowLayout
from server.runner import Latest
from server.scenario import Scenario
from server.wire import text_frame

FloatArray = NDArray[np.float64]

#: Most z points kept for the trail a (re)joining client gets.
TRAIL_POINTS = 2000
#: Trial seconds between trail points at the start (doubles each time the trail is halved).
TRAIL_SPACING = 0.05

_NUMPY = orjson.OPT_SERIALIZE_NUMPY

#: A trial's observer frame to the fan-out process (``server.fanout``): its bytes on the
#: wire, and its encoding time (``time.monotonic()``).
Publish = Callable[[bytes, float], None]


class Frames:
    """Builds the ``frame`` message of each role from a sample row (see ``protocol.Frame``).

    Parameters
    ----------
    scenario : Scenario
        For the robot count, the offsets d_i (eta = q + d) and the ``[display]`` flags.
    s0 : float
        The storage S[0], sent with the energy terms.
    layout : RowLayout, optional
        The rows' layout (``Simulation.layout``); by default ``RowLayout.for_scenario``.
    shown : callable (k) -> row or None, optional
        The row of an earlier tick k (``ShownRing.get``), for the participant's frame under a
        display link; None when it is no longer held.
    """

    def __init__(
        self,
        scenario: Scenario,
        s0: float,
        layout: RowLayout | None = None,
        shown: Callable[[int], FloatArray | None] | None = None,
    ) -> None:
        self.n = n = scenario.robots.count
        self.layout = RowLayout.for_scenario(scenario) if layout is None else layout
        self.offsets = np.array(scenario.offset_list(), dtype=np.float64).reshape(n, 2)
        self.display = scenario.display
        self.s0 = s0
        self.dt = scenario.sim.dt
        self._shown = shown
        # q_r's columns when it moves (the rows carry it only then), for the roles shown it.
        self._qr = self.layout.qr
        self._qr_shown = self._qr if self.display.reference else None

    def _head(self, latest: Latest, ts: float) -> dict[str, Any]:
        """What every role's frame carries: the tick, its time, u_h and the command echoed."""
        row, rl = latest.row, self.layout
        return {
            "type": "frame",
            "v": VERSION,
            "t": float(row[rl.t]),
            "k": latest.k,
            "ts": ts,
            "u": row[rl.u_h],
            "seq": latest.seq,
        }

    def participant(self, latest: Latest, ts: float) -> dict[str, Any]:
        """The participant's frame: the tick it is shown (under a display link an earlier
        one, ``latest.shown``), never the newer state; q_r, when it moves, always the
        newest tick's (the task is not delayed by the display link)."""
        shown = latest.shown
        if shown is None or shown == latest.k:
            msg = self._participant(latest, ts)
        else:
            earlier = None if self._shown is None else self._shown(shown)
            if earlier is not None:
                msg = self._participant(Latest(shown, earlier, latest.seq), ts)
            else:
                msg = self._older(latest, shown, ts)
        if self._qr_shown is not None:
            msg["qr"] = latest.row[self._qr_shown]
        return msg

    def _older(self, latest: Latest, shown: int, ts: float) -> dict[str, Any]:
        # Older than the ring: the newest row's zshown is still that tick's z; the robots of
        # that tick are gone, so none are sent (rather than newer ones).
        row, rl = latest.row, self.layout
        msg = {**self._head(latest, ts), "t": shown * self.dt, "k": shown}
        if self.display.z and rl.zshown is not None:
            msg["z"] = row[rl.zshown]
        return msg

    def _participant(self, latest: Latest, ts: float) -> dict[str, Any]:
        row, rl = latest.row, self.layout
        msg = self._head(latest, ts)
        if self.display.z:
            msg["z"] = row[rl.z]
        if self.display.robots:
            q = rl.positions(row)
            msg["q"] = q
            msg["eta"] = q + self.offsets
        return msg

    def observer(
        self,
        latest: Latest,
        ts: float,
        metrics: dict[str, Any] | None,
        overruns: int,
        links: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        row, rl = latest.row, self.layout
        q = rl.positions(row)
        msg = {
            **self._head(latest, ts),
            "z": row[rl.z],
            "q": q,
            "eta": q + self.offsets,
            "xi": rl.integrals(row),
            "energy": {
                "S_rob": float(row[rl.S_rob]),
                "S_ch": float(row[rl.S_ch]),
                "W": float(row[rl.W]),
                "S0": self.s0,
            },
            "metrics": metrics,
            "overruns": overruns,
        }
        if self._qr is not None:
            msg["qr"] = row[self._qr]
        if links is not None:
            msg["links"] = links
        return msg


class Trail:
    """z over the trial, evenly spaced in time, at most ``TRAIL_POINTS`` points: when full,
    every other point goes and the spacing doubles."""

    def __init__(self) -> None:
        self.points: list[tuple[float, float]] = []
        self.spacing = TRAIL_SPACING
        self._next = 0.0

    def add(self, t: float, z: FloatArray) -> None:
        if t + 1e-12 < self._next:
            return
        self.points.append((float(z[0]), float(z[1])))
        self._next = t + self.spacing
        if len(self.points) >= TRAIL_POINTS:
            self.points = self.points[::2]
            self.spacing *= 2


class Broadcaster:
    """A trial's fan-out: its clients and the task that feeds them frames.

    Parameters
    ----------
    frames : Frames
    latest : callable () -> Latest
        The runner's newest tick.
    extras : callable () -> (metrics so far, overruns)
        What observers get besides the sample.
    rate : float
        Frames per second.
    links : callable () -> dict or None, optional
        The links block of the observers' frames (``protocol.Links``), asked about
        ``LINKS_RATE`` times a second whether or not anyone watches (it also stores the
        trial's passivity events); the frames in between go without one.
    """

    def __init__(
        self,
        frames: Frames,
        latest: Callable[[], Latest],
        extras: Callable[[], tuple[dict[str, Any] | None, int]],
        rate: float,
        links: Callable[[], dict[str, Any] | None] | None = None,
    ) -> None:
        self.frames = frames
        self._latest = latest
        self._extras = extras
        self._links = links
        self.period = 1.0 / rate
        # Every how many published frames the links are looked at (at least once a frame).
        self._links_every = max(1, round(rate / LINKS_RATE))
        self._links_due = 0
        self.clients: set[Client] = set()
        self.trail = Trail()
        #: z as the participant was shown it (under a display link: late), for its hello.
        self.shown_trail = Trail()
        # The tick each role's frame showed last, and the trail's.
        self._last_k: int | None = None
        self._part_k: int | None = None
        self._trail_k: int | None = None
        retry = RETRY_SHARE * min(frames.dt, self.period)
        #: When the observers' (and the experimenter's) frames go, and the participant's:
        #: the same grid, but the participant's frame may go up to PARTICIPANT_SLACK periods
        #: late rather than be skipped (``FrameClock``).
        self.clock = FrameClock(self.period, retry)
        self.participant_clock = FrameClock(self.period, retry, PARTICIPANT_SLACK)
        self._task: asyncio.Task[None] | None = None
        self.frame_stats = FrameStats()
        #: The fan-out process's publisher of this trial's observer frame, once it has
        #: adopted a client of this trial (``server.fanout.Fanout.adopt``).
        self.fanout: Publish | None = None

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name="broadcast")

    async def aclose(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    def reset(self, frames: Frames) -> None:
        """Start over with ``frames`` (a new simulation of the same trial, e.g. one built
        from the robots' measured poses at the start): an empty trail, and the next tick
        is published even if its index was seen before."""
        self.frames = frames
        self.trail = Trail()
        self.shown_trail = Trail()
        self._last_k = self._part_k = self._trail_k = None

    def add(self, client: Client) -> None:
        """Register a client and give it the newest frame at once (a rejoin sees where
        the trial is without waiting for the next tick)."""
        self.clients.add(client)
        client.frame_stats = self.frame_stats
        at = time.monotonic()
        client.offer_frame(self._encoded(client.sees_all, self._latest()), at)

    def discard(self, client: Client) -> None:
        if client in self.clients:
            self.clients.discard(client)
            self.frame_stats.left(client)

    def stats(self) -> dict[str, Any]:
        """The trial's frame latency and frame counts so far (``FrameStats.result``; any
        thread)."""
        return {
            **self.frame_stats.result(self.clients),
            "frames_unpublished": {"late": self.clock.late, "no_tick": self.clock.idle},
            "participant_unpublished": {
                "late": self.participant_clock.late,
                "no_tick": self.participant_clock.idle,
            },
        }

    def send_all(self, build: Callable[[bool], dict[str, Any]]) -> None:
        """A control message to every client; ``build(sees_all)`` makes each role's."""
        texts = {sees: orjson.dumps(build(sees), option=_NUMPY).decode() for sees in (False, True)}
        for c in list(self.clients):
            c.send(texts[c.sees_all])

    def close_all(self, code: int, reason: str) -> None:
        for c in list(self.clients):
            c.close(code, reason)

    def _encoded(self, sees_all: bool, latest: Latest, links: dict[str, Any] | None = None) -> str:
        return self._raw(sees_all, latest, links).decode()

    def _raw(self, sees_all: bool, latest: Latest, links: dict[str, Any] | None = None) -> bytes:
        """A role's frame message as UTF-8 JSON."""
        ts = time.time()
        if sees_all:
            metrics, overruns = self._extras()
            msg = self.frames.observer(latest, ts, metrics, overruns, links)
        else:
            msg = self.frames.participant(latest, ts)
        return orjson.dumps(msg, option=_NUMPY)

    def publish(self, later: Callable[[Callable[[], None]], object] | None = None) -> bool:
        """One display frame of every role: the newest tick, if it is new, to every client.
        Whether there was a new tick (``_publish``)."""
        return any(self._publish(later, True, True))

    def _publish(
        self,
        later: Callable[[Callable[[], None]], object] | None,
        participant: bool,
        seeing: bool,
    ) -> tuple[bool, bool]:
        """The participant's frame (if ``participant``) and the other roles' (if
        ``seeing``): the newest tick, to each that did not show it yet. Whether each had a
        new tick. With ``later`` (the fan-out's task passes ``loop.call_soon``) the
        participant's frame goes now and the other roles' in the callback handed to it:
        every trial that publishes in this loop turn writes its participant's frame before
        any trial writes its observers'."""
        latest = self._latest()
        k = latest.k
        part = participant and k != self._part_k
        sees = seeing and k != self._last_k
        if part:
            self._part_k = k
        if sees:
            self._last_k = k
        if not (part or sees):
            return part, sees
        rl = self.frames.layout
        if k != self._trail_k:
            self._trail_k = k
            self.trail.add(float(latest.row[rl.t]), latest.row[rl.z])
            if latest.shown is not None and rl.zshown is not None:
                self.shown_trail.add(latest.shown * self.frames.dt, latest.row[rl.zshown])
            else:
                self.shown_trail.add(float(latest.row[rl.t]), latest.row[rl.z])
        links = None
        if sees and self._links is not None:
            self._links_due -= 1
            if self._links_due <= 0:
                self._links_due = self._links_every
                links = self._links()
        if not self.clients:
            return part, sees
        at = time.monotonic()  # the frames' encoding: their latency counts from here
        # The participant first: the one client whose latency is a closed loop (command ->
        # frame) does not wait behind every observer's send.
        if part:
            self._offer([c for c in self.clients if not c.sees_all], latest, None, at)
        seeing_clients = [c for c in self.clients if c.sees_all] if sees else []
        if seeing_clients:
            if later is None:
                self._offer(seeing_clients, latest, links, at)
            else:
                later(
                    lambda: self._offer(
                        [c for c in seeing_clients if c in self.clients], latest, links, at
                    )
                )
        return part, sees

    def _offer(
        self, clients: list[Client], latest: Latest, links: dict[str, Any] | None, at: float
    ) -> None:
        """Offer ``clients`` (all of one role's view: ``sees_all`` alike) ``latest``'s frame,
        encoded once, stamped ``at``."""
        if not clients:
            return
        sees = clients[0].sees_all
        raw = self._raw(sees, latest, links if sees else None)
        wire = text_frame(raw)
        # An adopted client's frame goes to the fan-out process, once for all of the trial's
        # (none before the broadcaster was told of it); the others' as before.
        direct = [c for c in clients if c.adopted is None]
        if len(direct) < len(clients) and self.fanout is not None:
            self.fanout(wire, at)
        if direct:
            text = raw.decode()
            for c in direct:
                c.offer_frame(text, at, wire)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        later = loop.call_soon
        # The participant's clock and the others': on the same grid, so both are due in
        # the same wake-up (and read the slot once) unless one frame is late or retried.
        part, seeing = self.participant_clock, self.clock
        now = loop.time()
        at_part, at_seeing = part.after(None, now), seeing.after(None, now)
        while True:
            when = min(at_part, at_seeing)
            if when > loop.time():
                await sleep_until(loop, when)
            now = max(loop.time(), when)  # a wake-up on time is due, to the clock's tick
            due_part, due_seeing = at_part <= now, at_seeing <= now
            fresh_part, fresh_seeing = self._publish(later, due_part, due_seeing)
            now = loop.time()
            if due_part:
                at_part = part.after(fresh_part, now)
            if due_seeing:
                at_seeing = seeing.after(fresh_seeing, now)
