"""``omni-serial``: omnidirectional bases driven wheel by wheel over a serial link.

The paper's own pipeline: world-frame velocities, rotated by each robot's measured heading into
its body frame, become wheel angular velocities (inverse kinematics of a 3- or 4-wheel omni
base) and travel as framed packets over a serial port. A Bluetooth SPP link appears as one
(``/dev/rfcomm0`` on Linux, ``COM5`` on Windows), so does a USB radio hub that relays frames to
several robots by id.

Kinematics. Wheel k sits at angle alpha_k around the base centre (from the body x axis, rad),
at distance R (``base_radius``), and drives tangentially, counter-clockwise positive, with a
wheel of radius r. With v_b = Rot(-theta) v_world the body-frame velocity and omega the yaw
rate, its angular velocity is::

    w_k = (-sin(alpha_k) v_b,x + cos(alpha_k) v_b,y + R omega) / r            (rad/s)

:func:`inverse` computes w from (v_world, omega, theta); :func:`forward` is its left inverse
(least squares for 4 wheels, exact for 3), so ``forward(inverse(v)) == v`` for every heading.

The frames (server/drivers/omniframes.py, which has their layout): one per robot per
command, little-endian, header 0xA5, kind ('W' wheel speeds, 'P' pose), robot id, the values
as float32, CRC-8.

A 3-wheel command is 17 bytes: six robots take 102 bytes, 8.9 ms at 115200 baud. A writer that
cannot keep up sends the latest command when it is free (older ones are dropped, never
queued), so the link's capacity bounds the command rate, not the latency.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import serial

from server.drivers.base import Backoff, Driver
from server.drivers.omniframes import HEADER as HEADER
from server.drivers.omniframes import KIND_POSE as KIND_POSE
from server.drivers.omniframes import KIND_WHEELS as KIND_WHEELS
from server.drivers.omniframes import KINDS as KINDS
from server.drivers.omniframes import MAX_VALUES as MAX_VALUES
from server.drivers.omniframes import OVERHEAD as OVERHEAD
from server.drivers.omniframes import Frame as Frame
from server.drivers.omniframes import FrameDecoder as FrameDecoder
from server.drivers.omniframes import FrameError as FrameError
from server.drivers.omniframes import crc8 as crc8
from server.drivers.omniframes import decode as decode
from server.drivers.omniframes import encode as encode
from server.drivers.omniframes import encode_pose as encode_pose
from server.drivers.omniframes import encode_wheels as encode_wheels
from server.drivers.udp import PoseListener
from server.plant import FloatArray

#: Serial read timeout: how often the reader checks for stop (s).
READ_TIMEOUT = 0.05
#: A write that takes longer than this counts as a lost link (s).
WRITE_TIMEOUT = 0.25

#: The paper's robots (TOSADENSHI TDO48) are 3-wheel omni bases; their dimensions are not
#: published, so these are placeholders to replace with your robot's: wheels at 90, 210 and
#: 330 degrees (rad), wheel radius (m), base radius (m).
DEFAULT_WHEEL_ANGLES = (math.pi / 2, 7 * math.pi / 6, 11 * math.pi / 6)
DEFAULT_WHEEL_RADIUS = 0.024
DEFAULT_BASE_RADIUS = 0.06
#: What a failing or vanishing port raises (pyserial wraps most OSErrors; a port closed by
#: another thread meanwhile gives TypeError or ValueError).
_PORT_ERRORS = (serial.SerialException, OSError, ValueError, TypeError)


# -- kinematics ----------------------------------------------------------------------------


def wheel_matrix(
    wheel_angles: Sequence[float], wheel_radius: float, base_radius: float
) -> FloatArray:
    """J with w = J [v_b,x, v_b,y, omega]: shape (k, 3), rows (-sin a, cos a, R) / r.

    Parameters
    ----------
    wheel_angles : sequence of k floats
        Wheel positions around the base (rad from the body x axis), k = 3 or 4.
    wheel_radius, base_radius : float
        r and R (m), > 0.

    Raises ValueError for another wheel count, a non-positive radius or wheels that cannot
    produce every planar motion (J of rank < 3).
    """
    a = np.asarray(wheel_angles, dtype=np.float64)
    if a.ndim != 1 or len(a) not in (3, 4):
        raise ValueError(f"wheel_angles: 3 or 4 angles (rad), got {np.ravel(a).tolist()}")
    if not (wheel_radius > 0 and base_radius > 0):
        raise ValueError(
            f"wheel_radius and base_radius must be > 0 (m), got {wheel_radius!r}, {base_radius!r}"
        )
    j: FloatArray = (
        np.column_stack([-np.sin(a), np.cos(a), np.full(len(a), base_radius)]) / wheel_radius
    )
    if np.linalg.matrix_rank(j) < 3:
        raise ValueError(
            f"wheels at {np.degrees(a).round(3).tolist()} degrees cannot move the base in "
            "every direction (the wheel matrix has rank < 3)"
        )
    return j


def inverse(
    v_world: FloatArray,
    omega: float,
    heading: float,
    wheel_angles: Sequence[float],
    wheel_radius: float,
    base_radius: float,
) -> FloatArray:
    """Wheel angular velocities for a base motion.

    Parameters
    ----------
    v_world : array with shape (2,)
        Velocity of the base centre in the world frame (m/s).
    omega : float
        Yaw rate (rad/s, counter-clockwise).
    heading : float
        theta, the body x axis' angle from the world x axis (rad).
    wheel_angles, wheel_radius, base_radius
        As in :func:`wheel_matrix` (rad, m, m).

    Returns
    -------
    array with shape (k,)
        w_k (rad/s), in ``wheel_angles``' order.
    """
    c, s = math.cos(heading), math.sin(heading)
    vx, vy = float(v_world[0]), float(v_world[1])
    body = np.array([c * vx + s * vy, -s * vx + c * vy, omega])
    wheels: FloatArray = wheel_matrix(wheel_angles, wheel_radius, base_radius) @ body
    return wheels


def forward(
    wheel_speeds: FloatArray,
    heading: float,
    wheel_angles: Sequence[float],
    wheel_radius: float,
    base_radius: float,
) -> tuple[FloatArray, float]:
    """The base motion for given wheel angular velocities (least squares for 4 wheels).

    Parameters
    ----------
    wheel_speeds : array with shape (k,)
        w_k (rad/s).
    heading : float
        theta (rad).
    wheel_angles, wheel_radius, base_radius
        As in :func:`wheel_matrix`.

    Returns
    -------
    v_world : array with shape (2,)
        World-frame velocity (m/s).
    omega : float
        Yaw rate (rad/s).
    """
    j = wheel_matrix(wheel_angles, wheel_radius, base_radius)
    w = np.asarray(wheel_speeds, dtype=np.float64)
    if w.shape != (len(j),):
        raise ValueError(f"wheel_speeds: expected shape ({len(j)},) (rad/s), got {w.shape}")
    vbx, vby, omega = np.linalg.lstsq(j, w, rcond=None)[0]
    c, s = math.cos(heading), math.sin(heading)
    return np.array([c * vbx - s * vby, s * vbx + c * vby]), float(omega)


def inverse_many(velocity: FloatArray, headings: FloatArray, j: FloatArray) -> FloatArray:
    """:func:`inverse` for every robot at once, with omega = 0.

    Parameters
    ----------
    velocity : array with shape (n, 2)
        World-frame velocities (m/s).
    headings : array with shape (n,)
        rad.
    j : array with shape (k, 3)
        :func:`wheel_matrix`.

    Returns
    -------
    array with shape (n, k)
        Wheel angular velocities (rad/s).
    """
    c, s = np.cos(headings), np.sin(headings)
    vbx = c * velocity[:, 0] + s * velocity[:, 1]
    vby = -s * velocity[:, 0] + c * velocity[:, 1]
    return np.outer(vbx, j[:, 0]) + np.outer(vby, j[:, 1])


# -- the driver ----------------------------------------------------------------------------


class OmniSerialDriver(Driver):
    """Wheel-speed frames to omnidirectional robots over one serial port.

    Parameters
    ----------
    count : int
        Number of robots n (frame ids 1..n).
    port : str
        Serial device, or any pyserial URL (``loop://``, ``rfc2217://host:port``).
    baud : int
        Baud rate.
    wheel_angles : sequence of 3 or 4 floats
        rad from the body x axis.
    wheel_radius, base_radius : float
        m.
    pose_source : {"serial", "udp", "none"}
        Where poses (and the headings the inverse kinematics needs) come from: 'P' frames on
        the same port, pose datagrams on ``listen_host:listen_port`` (see ``server.drivers.udp``),
        or nowhere (heading 0, mirror mode only).
    **limits
        The :class:`Driver` parameters.
    """

    kind: ClassVar[str] = "omni-serial"

    def __init__(
        self,
        count: int,
        port: str,
        baud: int = 115200,
        wheel_angles: Sequence[float] = DEFAULT_WHEEL_ANGLES,
        wheel_radius: float = DEFAULT_WHEEL_RADIUS,
        base_radius: float = DEFAULT_BASE_RADIUS,
        pose_source: str = "serial",
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        **limits: Any,
    ) -> None:
        if pose_source not in ("serial", "udp", "none"):
            raise ValueError(f"pose_source must be 'serial', 'udp' or 'none', got {pose_source!r}")
        if count > 255:
            raise ValueError(f"omni-serial frames carry robot ids 1..255, got {count} robots")
        super().__init__(count, **limits)
        self.port = port
        self.baud = int(baud)
        self.wheel_angles = tuple(float(a) for a in wheel_angles)
        self.j = wheel_matrix(self.wheel_angles, wheel_radius, base_radius)
        self.pose_source = pose_source
        self.bad_frames = 0
        self._ser: serial.SerialBase | None = None
        self._port_lock = threading.Lock()
        self._port_ready = threading.Event()
        self._listener: PoseListener | None = None
        if pose_source == "udp":
            self._listener = PoseListener(
                count, self._store_pose, self._stopping, listen_host, listen_port
            )
        targets = [self._writer]
        if pose_source == "serial":
            targets.append(self._reader)
        if self._listener is not None:
            targets.append(self._listener.run)
        self._start(*targets)

    @property
    def pose_address(self) -> tuple[str, int] | None:
        """Where pose datagrams are received (pose_source 'udp'), else None."""
        return None if self._listener is None else self._listener.address

    def frames(self, command: FloatArray) -> bytes:
        """The wheel frames for a command (shape (n, 2), m/s, world frame), robots 1..n in
        order, rotated by the latest measured headings."""
        wheels = inverse_many(command, self.headings(), self.j)
        return b"".join(encode_wheels(i, row) for i, row in enumerate(wheels.tolist(), start=1))

    # -- I/O side --------------------------------------------------------------------------

    def _open(self) -> serial.SerialBase:
        return serial.serial_for_url(
            self.port, baudrate=self.baud, timeout=READ_TIMEOUT, write_timeout=WRITE_TIMEOUT
        )

    def _writer(self) -> None:
        """Owns the port: opens it (with backoff), zeroes the robots, then writes each new
        command (and the latest again every keepalive)."""
        backoff = Backoff()
        sent = -1
        while not self._stopping.is_set():
            ser = self._ser
            if ser is None:
                try:
                    ser = self._open()
                except (serial.SerialException, OSError, ValueError) as exc:
                    # pyserial's message already names the port.
                    text = str(exc)
                    self._link_down(text if self.port in text else f"{self.port}: {text}")
                    self._sleep(backoff.next())
                    continue
                with self._port_lock:
                    self._ser = ser
                self._port_ready.set()
                backoff.reset()
                if not self._write(ser, -1, np.zeros((self.count, 2))):
                    continue
                self._link_up(f"{self.port} open at {self.baud} baud")
                sent = -1
            seq, cmd = self._wait_command(self.keepalive, sent)
            if self._stopping.is_set():
                break
            if self._write(ser, seq, cmd):
                sent = seq
        ser = self._ser
        if ser is not None:  # the last word is zero
            self._write(ser, self._take_command()[0], np.zeros((self.count, 2)))

    def _write(self, ser: serial.SerialBase, seq: int, cmd: FloatArray) -> bool:
        try:
            ser.write(self.frames(cmd))
        except _PORT_ERRORS as exc:
            self._drop_port(ser, f"write to {self.port} failed: {exc}")
            return False
        self._mark_sent(seq)
        return True

    def _reader(self) -> None:
        """Reads 'P' frames into the pose cache while the port is open."""
        decoder = FrameDecoder()
        while not self._stopping.is_set():
            ser = self._ser
            if ser is None:
                self._port_ready.wait(READ_TIMEOUT)
                decoder = FrameDecoder()
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except _PORT_ERRORS as exc:
                if not self._stopping.is_set():
                    self._drop_port(ser, f"read from {self.port} failed: {exc}")
                continue
            for frame in decoder.feed(data):
                if frame.kind == KIND_POSE and len(frame.values) == 3:
                    x, y, heading = frame.values
                    self._store_pose(frame.robot - 1, x, y, heading)
            self.bad_frames = decoder.errors

    def _drop_port(self, ser: serial.SerialBase, reason: str) -> None:
        """Close a failed port (once, whichever thread saw it first); the writer reopens."""
        with self._port_lock:
            if self._ser is not ser:
                return
            self._ser = None
            self._port_ready.clear()
        self._link_down(reason)
        _close_quietly(ser)
        with self._cmd_lock:
            self._cmd_lock.notify_all()

    def _stop_io(self) -> None:
        ser = self._ser
        if ser is not None and hasattr(ser, "cancel_read"):
            with contextlib.suppress(*_PORT_ERRORS):
                ser.cancel_read()

    def _release(self) -> None:
        with self._port_lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            _close_quietly(ser)
        if self._listener is not None:
            self._listener.close()

    def __repr__(self) -> str:
        return f"OmniSerialDriver(count={self.count}, port={self.port!r}, baud={self.baud})"


def _close_quietly(ser: serial.SerialBase) -> None:
    with contextlib.suppress(*_PORT_ERRORS):
        ser.close()
