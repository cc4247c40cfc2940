"""A serial peer on a pseudo-terminal pair: the driver opens ``path`` (a symlink to the pty's
slave, as /dev/rfcomm0 names a Bluetooth link), the peer holds the master, decodes the wheel
frames, turns them into base motion with the forward kinematics and writes each robot's pose
frame back at ``rate`` Hz. ``frames`` lists (t, Frame) received. ``drop`` closes the pty (the
link vanishes, as when a Bluetooth robot goes out of range) and opens a new one behind the
same path after a while."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty
from collections.abc import Sequence
from pathlib import Path

from server.drivers.omni_serial import (
    KIND_WHEELS,
    Frame,
    FrameDecoder,
    encode_pose,
    forward,
)
from tests.peers.robots import SimRobots


class SerialPeer:
    def __init__(
        self,
        robots: SimRobots,
        path: Path,
        wheel_angles: Sequence[float],
        wheel_radius: float,
        base_radius: float,
        rate: float = 50.0,
        publishing: bool = True,
    ) -> None:
        self.robots = robots
        self.path = Path(path)
        self.kin = (tuple(wheel_angles), wheel_radius, base_radius)
        self.period = 1.0 / rate
        self.publishing = publishing
        self.frames: list[tuple[float, Frame]] = []
        self.decoder = FrameDecoder()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._fds: tuple[int, int] | None = None
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="serial-peer", daemon=True)
        self._thread.start()

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes as they are
        os.set_blocking(master, False)
        tmp = self.path.with_suffix(".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        os.replace(tmp, self.path)
        with self._lock:
            self._fds = (master, slave)

    def _close_pty(self) -> None:
        with self._lock:
            fds, self._fds = self._fds, None
        if fds is not None:
            for fd in fds:
                os.close(fd)

    def drop(self, down_for: float) -> threading.Thread:
        """Close the link now; open a new pty behind ``path`` after ``down_for`` s."""
        self._close_pty()
        self.robots.stop()

        def back() -> None:
            if not self._stop.wait(down_for):
                self._open_pty()

        t = threading.Thread(target=back, daemon=True)
        t.start()
        return t

    def received(self) -> list[Frame]:
        with self._lock:
            return [f for _, f in self.frames]

    def _run(self) -> None:
        next_t = time.monotonic() + self.period
        while not self._stop.is_set():
            with self._lock:
                fds = self._fds
            if fds is None:
                self._stop.wait(0.01)
                continue
            master = fds[0]
            timeout = max(0.0, next_t - time.monotonic())
            try:
                ready, _, _ = select.select([master], [], [], timeout)
                data = os.read(master, 4096) if ready else b""
            except OSError:  # no one has the slave open (the driver is reconnecting)
                data = b""
                self._stop.wait(0.005)
            for frame in self.decoder.feed(data):
                self._apply(frame)
            if time.monotonic() >= next_t:
                next_t += self.period
                if self.publishing:
                    self._write_poses(master)

    def _apply(self, frame: Frame) -> None:
        with self._lock:
            self.frames.append((time.monotonic(), frame))
        if frame.kind != KIND_WHEELS or not 1 <= frame.robot <= self.robots.count:
            return
        i = frame.robot - 1
        _, heading, _ = self.robots.state()
        v, _omega = forward(list(frame.values), float(heading[i]), *self.kin)
        self.robots.set_world(i, float(v[0]), float(v[1]))

    def _write_poses(self, master: int) -> None:
        eta, heading, _ = self.robots.state()
        data = b"".join(
            encode_pose(k + 1, float(eta[k, 0]), float(eta[k, 1]), float(heading[k]))
            for k in range(self.robots.count)
        )
        with contextlib.suppress(OSError):  # buffer full while no one reads, or closing
            os.write(master, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._close_pty()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> SerialPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
