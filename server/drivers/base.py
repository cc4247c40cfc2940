"""The driver base: real robots behind the ``Plant`` interface, and the thread and link
lifecycle that every driver shares.

A :class:`Driver` is a ``Plant`` whose bodies are real robots (``closed`` mode): ``step``
queues the tick's velocities for the driver's own I/O thread and returns the latest measured
body positions at once, never waiting on the network. What flows through it: commands from
the tick to the I/O thread (a command slot), poses from the I/O thread to the tick (a pose
cache), and the link's state, health and events to whoever runs it. Subclasses
(:mod:`server.drivers.rosbridge`, :mod:`server.drivers.omni_serial`,
:mod:`server.drivers.udp`) add the link itself. Next to it:
:mod:`server.drivers.safety` (the safety filter), :mod:`server.drivers.health` (what a
driver reports), :mod:`server.drivers.mirror` (``mirror`` mode) and
:mod:`server.drivers.paced` (real-time pacing).

Safety, in the order a command meets it:

1. :class:`SafetyFilter` caps each robot's speed (m/s) and the change of its velocity between
   ticks (m/s^2) before anything leaves the process.
2. While the driver is unhealthy (link lost, or a required pose older than ``pose_timeout``)
   every command is replaced by zero; :meth:`Driver.health` says why, for a runner to pause
   the trial and show the reason.
3. A dead-man in the I/O thread sends zero by itself when no command has arrived for
   ``command_timeout`` seconds (the tick stopped, or the process hangs).
4. ``halt()`` and ``close()`` send zero to every robot; an exception inside ``step`` zeroes
   the robots before it propagates; each new connection starts by sending zero.

Threads: the tick and the I/O thread share only a command slot (the latest command wins; a
command is a state, not an event) and a pose cache, each under one lock. Times are
``time.monotonic()`` seconds; staleness is judged by when a pose *arrived*, so the robots'
clocks need not agree with ours.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from server.drivers.health import DriverError, DriverEvent, EventKind, Health
from server.drivers.safety import (
    DEFAULT_MAX_ACCEL,
    DEFAULT_MAX_SPEED,
    SafetyFilter,
    check_command,
)
from server.plant import Contacts, FloatArray

log = logging.getLogger(__name__)

#: A pose older than this stops the robots (s).
DEFAULT_POSE_TIMEOUT = 0.2
#: Dead-man: with no new command for this long the driver sends zero by itself (s).
DEFAULT_COMMAND_TIMEOUT = 0.5
#: The latest command is sent again this often, for robots whose own watchdog wants a
#: steady stream (s).
KEEPALIVE_PERIOD = 0.1
#: Reconnection backoff: first wait, factor, longest wait (s, 1, s).
BACKOFF_FIRST = 0.05
BACKOFF_FACTOR = 2.0
BACKOFF_MAX = 2.0
#: How long ``close`` waits for the final zero to leave, and for the I/O threads to end (s).
FLUSH_TIMEOUT = 0.5
JOIN_TIMEOUT = 2.0
#: Events kept for ``events()`` between two reads.
EVENT_LOG_LENGTH = 1000

#: Names kept importable from here (the drivers and tests import them from the base).
__all__ = [
    "DEFAULT_MAX_ACCEL",
    "DEFAULT_MAX_SPEED",
    "Backoff",
    "Driver",
    "DriverError",
    "DriverEvent",
    "EventKind",
    "Health",
    "SafetyFilter",
    "check_command",
]


class Backoff:
    """Waits between reconnection attempts: first, first*factor, ... up to a maximum (s)."""

    def __init__(
        self, first: float = BACKOFF_FIRST, factor: float = BACKOFF_FACTOR, top: float = BACKOFF_MAX
    ) -> None:
        self.first, self.factor, self.top = first, factor, top
        self._next = first

    def next(self) -> float:
        """The wait before the next attempt (s); each call lengthens the following one."""
        wait = self._next
        self._next = min(self.top, self._next * self.factor)
        return wait

    def reset(self) -> None:
        self._next = self.first


class Driver(ABC):
    """A ``Plant`` whose bodies are real robots; subclasses add the link.

    The tick's side (``step``, ``send``, ``halt``, ``health``, ``poses``) never blocks on I/O.
    The I/O side (a subclass's thread) takes commands with :meth:`_take_command` or
    :meth:`_wait_command`, reports with :meth:`_mark_sent`, :meth:`_store_pose`,
    :meth:`_link_up` and :meth:`_link_down`, and stops when :attr:`_stopping` is set.

    Parameters
    ----------
    count : int
        Number of robots n (ids 1..n).
    max_speed, max_accel : float
        Safety limits per robot (m/s, m/s^2).
    pose_timeout : float
        A required pose older than this makes the driver unhealthy (s).
    command_timeout : float
        Dead-man timeout (s).
    require_poses : bool
        Whether fresh poses are needed to move (``closed`` mode, or commands in the body
        frame). If not, staleness is reported in ``pose_age`` but does not stop the robots.
    initial : array with shape (n, 2), optional
        Body positions eta (m) that ``poses()`` returns until each robot's first pose.
    n_obstacles : int
        So that ``contacts()`` has the simulated plants' shape (a driver senses no contact).
    keepalive : float
        The latest command is sent again this often (s).
    clock : callable
        Monotonic seconds; tests may pass a fake one.
    """

    kind: ClassVar[str] = "driver"

    def __init__(
        self,
        count: int,
        *,
        max_speed: float = DEFAULT_MAX_SPEED,
        max_accel: float = DEFAULT_MAX_ACCEL,
        pose_timeout: float = DEFAULT_POSE_TIMEOUT,
        command_timeout: float = DEFAULT_COMMAND_TIMEOUT,
        require_poses: bool = True,
        initial: FloatArray | None = None,
        n_obstacles: int = 0,
        keepalive: float = KEEPALIVE_PERIOD,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if count < 1:
            raise ValueError(f"count must be >= 1 robot, got {count}")
        if not pose_timeout > 0:
            raise ValueError(f"pose_timeout must be > 0 (s), got {pose_timeout!r}")
        if not command_timeout > 0:
            raise ValueError(f"command_timeout must be > 0 (s), got {command_timeout!r}")
        self._n = int(count)
        self.filter = SafetyFilter(self._n, max_speed, max_accel)
        self.pose_timeout = float(pose_timeout)
        self.command_timeout = float(command_timeout)
        self.require_poses = bool(require_poses)
        self.keepalive = float(keepalive)
        self._clock = clock
        self._contacts = Contacts.zeros(self._n, n_obstacles)
        self._zero = np.zeros((self._n, 2))

        # The command slot (tick -> I/O).
        self._cmd_lock = threading.Condition()
        self._cmd = np.zeros((self._n, 2))
        self._cmd_seq = 0
        self._cmd_time = clock()
        self._sent_seq = -1
        self._dead = False

        # The pose cache (I/O -> tick).
        self._pose_lock = threading.Lock()
        if initial is None:
            self._eta = np.zeros((self._n, 2))
        else:
            self._eta = np.array(initial, dtype=np.float64).reshape(self._n, 2)
        self._heading = np.zeros(self._n)
        self._stamp = np.full(self._n, -math.inf)
        self._out = self._eta.copy()

        # Link state and events.
        self._state_lock = threading.Lock()
        self._link = False
        self._link_reason = "not connected yet"
        self._was_ok = True
        self._last_reason = ""
        self._ever_ok = False
        self._events: deque[DriverEvent] = deque(maxlen=EVENT_LOG_LENGTH)

        self._stopping = threading.Event()
        # The filter belongs to the tick's thread; the I/O side only asks for a reset.
        self._reset_filter = threading.Event()
        self._threads: list[threading.Thread] = []
        self._closed = False
        # What the latest send() judged by: read by a runner after each tick, for free.
        self._tick_health = Health(ok=False, reason="no command sent yet", link=False)

    # -- Plant -----------------------------------------------------------------------------

    @property
    def count(self) -> int:
        return self._n

    def poses(self) -> FloatArray:
        """Latest measured body positions eta, shape (n, 2), m (the initial ones until a
        robot's first pose). A fresh array."""
        with self._pose_lock:
            return self._eta.copy()

    def headings(self) -> FloatArray:
        """Latest measured headings, shape (n,), rad (0 until a robot's first pose)."""
        with self._pose_lock:
            return self._heading.copy()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        """Limit ``velocity`` (shape (n, 2), m/s, world frame), queue it for the robots and
        return the latest measured body positions (shape (n, 2), m; reused by the next
        call). Never blocks on I/O. The robots move in real time, not by ``dt * velocity``.
        Raises (after zeroing the robots) for a malformed command."""
        try:
            self.send(self.limit(velocity, dt))
        except BaseException:
            self.halt()
            raise
        with self._pose_lock:
            np.copyto(self._out, self._eta)
        return self._out

    def contacts(self) -> Contacts:
        """All zeros: a driver senses no contact."""
        return self._contacts

    def halt(self) -> None:
        """Zero every robot now: the filter forgets its state and a zero command is queued
        ahead of anything else. Does not wait for it to leave (see :meth:`flush`)."""
        self.filter.reset()
        self._queue(self._zero)

    def close(self) -> None:
        """Halt, wait (at most ``FLUSH_TIMEOUT``) for the zero to leave, stop the I/O
        threads and release the link. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.halt()
        self.flush(FLUSH_TIMEOUT)
        self._stopping.set()
        with self._cmd_lock:
            self._cmd_lock.notify_all()
        self._wake()
        self._stop_io()
        for thread in self._threads:
            thread.join(JOIN_TIMEOUT)
            if thread.is_alive():
                log.error("%s driver: I/O thread %s did not stop", self.kind, thread.name)
        self._release()

    def __enter__(self) -> Driver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the driver's own API --------------------------------------------------------------

    def limit(self, velocity: FloatArray, dt: float) -> FloatArray:
        """``velocity`` (shape (n, 2), m/s) through the safety filter; a new array."""
        if self._reset_filter.is_set():
            self._reset_filter.clear()
            self.filter.reset()
        return self.filter.apply(check_command(velocity, self._n), dt)

    def send(self, command: FloatArray) -> FloatArray:
        """Queue an already limited command (shape (n, 2), m/s) for the robots, or zero
        while the driver is unhealthy; return what was queued. Never blocks on I/O."""
        if self._closed:
            raise DriverError(f"{self.kind} driver is closed: it sends nothing more")
        command = check_command(command, self._n)
        health = self._tick_health = self.health()
        if not health.ok:
            self.filter.reset()
            command = self._zero
        self._queue(command)
        return command

    @property
    def tick_health(self) -> Health:
        """The health the latest :meth:`send` (so the latest ``step``) judged by: whether
        that tick's command reached the robots or was replaced by zero. A plain read, for
        a runner to check after every tick without a second :meth:`health` (docs/robots.md)."""
        return self._tick_health

    def health(self) -> Health:
        """Link state and pose ages; not ok when the robots must not move, with the reason.
        Health changes are recorded as events."""
        now = self._clock()
        with self._pose_lock:
            ages = now - self._stamp
        with self._state_lock:
            link, link_reason = self._link, self._link_reason
        reason = ""
        if not link:
            reason = f"link lost: {link_reason}"
        elif self.require_poses:
            worst = int(np.argmax(ages))
            if not math.isfinite(ages[worst]):
                reason = f"no pose yet from robot {worst + 1}"
            elif ages[worst] > self.pose_timeout:
                reason = (
                    f"pose from robot {worst + 1} is {ages[worst]:.2f} s old "
                    f"(limit {self.pose_timeout:g} s)"
                )
        ok = not reason
        self._note_health(ok, reason)
        return Health(ok=ok, reason=reason, link=link, pose_age=tuple(ages.tolist()))

    def events(self) -> list[DriverEvent]:
        """Events since the last call (link lost/restored, health changes, dead-man)."""
        out = []
        with self._state_lock:
            while self._events:
                out.append(self._events.popleft())
        return out

    def flush(self, timeout: float) -> bool:
        """Wait until the latest queued command has left the process (or the link is
        down, or ``timeout`` seconds passed); True if it left. Not for the tick."""
        deadline = time.monotonic() + timeout
        with self._cmd_lock:
            while self._sent_seq < self._cmd_seq:
                left = deadline - time.monotonic()
                if left <= 0 or not self._link or self._stopping.is_set():
                    return self._sent_seq >= self._cmd_seq
                self._cmd_lock.wait(min(left, 0.05))
            return True

    def wait_ready(self, timeout: float) -> Health:
        """Block until the driver is healthy (link up, every required pose fresh) or
        ``timeout`` seconds passed; return the health. For before a trial, not the tick."""
        deadline = time.monotonic() + timeout
        while True:
            health = self.health()
            if health.ok or time.monotonic() >= deadline:
                return health
            self._stopping.wait(0.01)

    # -- for subclasses: the I/O side ------------------------------------------------------

    def _start(self, *targets: Callable[[], None]) -> None:
        """Start one daemon thread per target (the I/O loops)."""
        for target in targets:
            name = f"{self.kind}-driver-{getattr(target, '__name__', 'io')}"
            thread = threading.Thread(target=self._guard(target), name=name, daemon=True)
            self._threads.append(thread)
            thread.start()

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except BaseException as exc:  # a bug in an I/O loop: say so, stop the robots
                self._link_down(f"I/O thread failed: {exc!r}")
                self._event("error", f"{self.kind} driver I/O thread failed: {exc!r}")
                log.exception("%s driver: I/O thread failed", self.kind)

        return run

    def _take_command(self) -> tuple[int, FloatArray]:
        """The latest command (seq, copy of shape (n, 2), m/s): zero once the dead-man
        timeout has passed since the last new command, and zero while unhealthy (so that a
        repeated command stops as soon as a pose goes stale). Never blocks long."""
        with self._cmd_lock:
            idle = self._clock() - self._cmd_time
            if idle > self.command_timeout and self._cmd.any():
                self._cmd[:] = 0.0
                self._dead = True
                message = f"no command for {idle:.2f} s: robots zeroed (dead-man)"
            else:
                message = ""
            seq, cmd = self._cmd_seq, self._cmd.copy()
        if cmd.any() and not self.health().ok:  # e.g. poses went stale since the last tick
            cmd[:] = 0.0
        if message:
            self._reset_filter.set()
            self._event("dead-man", message)
            log.warning("%s driver: %s", self.kind, message)
        return seq, cmd

    def _wait_command(self, timeout: float, after: int) -> tuple[int, FloatArray]:
        """Wait up to ``timeout`` s for a command newer than seq ``after`` (or stop), then
        return :meth:`_take_command`. For threaded I/O loops."""
        with self._cmd_lock:
            if self._cmd_seq <= after and not self._stopping.is_set():
                self._cmd_lock.wait(timeout)
        return self._take_command()

    def _mark_sent(self, seq: int) -> None:
        """Command ``seq`` has left the process."""
        with self._cmd_lock:
            if seq > self._sent_seq:
                self._sent_seq = seq
                self._cmd_lock.notify_all()

    def _store_pose(self, index: int, x: float, y: float, heading: float | None) -> None:
        """A measured pose of robot ``index + 1`` (0-based index): position (m), heading
        (rad, or None when the source gives none). Non-finite poses are ignored."""
        if not (0 <= index < self._n and math.isfinite(x) and math.isfinite(y)):
            return
        now = self._clock()
        with self._pose_lock:
            self._eta[index, 0] = x
            self._eta[index, 1] = y
            if heading is not None and math.isfinite(heading):
                self._heading[index] = heading
            self._stamp[index] = now

    def _link_up(self, detail: str) -> None:
        with self._state_lock:
            was, self._link = self._link, True
            self._link_reason = ""
        if not was:
            self._event("link-restored", f"{self.kind} link up: {detail}")
            log.info("%s driver: link up: %s", self.kind, detail)

    def _link_down(self, reason: str) -> None:
        """The link is gone: robots count as zeroed (nothing reaches them), the command
        slot is zeroed so that a reconnection starts from rest."""
        with self._state_lock:
            was, self._link = self._link, False
            changed = was or reason != self._link_reason
            self._link_reason = reason
        self._reset_filter.set()
        with self._cmd_lock:
            self._cmd[:] = 0.0
            self._cmd_lock.notify_all()
        if was:
            self._event("link-lost", f"{self.kind} link lost: {reason}")
            log.warning("%s driver: link lost: %s", self.kind, reason)
        elif changed:
            log.debug("%s driver: still down: %s", self.kind, reason)

    def _sleep(self, seconds: float) -> bool:
        """Sleep unless stopping; True if the driver is stopping."""
        return self._stopping.wait(seconds)

    def _wake(self) -> None:  # noqa: B027 (an optional hook)
        """Wake the I/O side after a new command (threads wait on the command condition;
        an asyncio loop overrides this)."""

    def _stop_io(self) -> None:  # noqa: B027 (an optional hook)
        """Tell the I/O side to stop (``_stopping`` is already set); override to also
        interrupt a blocking call."""

    @abstractmethod
    def _release(self) -> None:
        """Release sockets and ports; called once, after the I/O threads were told to stop
        and joined."""

    # -- internals -------------------------------------------------------------------------

    def _queue(self, command: FloatArray) -> None:
        with self._cmd_lock:
            np.copyto(self._cmd, command)
            self._cmd_seq += 1
            self._cmd_time = self._clock()
            self._dead = False
            self._cmd_lock.notify_all()
        self._wake()

    def _event(self, kind: EventKind, message: str) -> None:
        with self._state_lock:
            self._events.append(DriverEvent(self._clock(), kind, message))

    def _note_health(self, ok: bool, reason: str) -> None:
        with self._state_lock:
            if ok == self._was_ok and (ok or reason.split(" is ")[0] == self._last_reason):
                return
            self._was_ok = ok
            self._last_reason = reason.split(" is ")[0]
            starting = not self._ever_ok  # not healthy yet since it started: no alarm
            self._ever_ok = self._ever_ok or ok
        if ok:
            self._event("healthy", f"{self.kind} driver healthy" + ("" if starting else " again"))
        else:
            self._event("unhealthy", f"robots stopped: {reason}")
            level = logging.INFO if starting else logging.WARNING
            log.log(level, "%s driver: robots stopped: %s", self.kind, reason)
