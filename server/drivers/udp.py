"""``udp``: one JSON datagram a tick with every robot's command, poses back the same way.

For a lab's own bridge (a ROS node, a motion-capture relay, a microcontroller on Wi-Fi).
The driver binds one UDP socket to ``listen_host:listen_port`` (127.0.0.1 by default),
receives pose datagrams there and sends command datagrams from it to ``host:send_port``, so a
bridge can answer to the address a command came from.

Command datagram (driver -> bridge), world frame, one per new command and the latest again
every ``keepalive`` seconds; ``t`` is seconds since the driver started, ``seq`` counts the
datagrams sent (so a bridge can drop one that arrives out of order)::

    {"type": "cmd", "v": 1, "seq": 17, "t": 12.345, "frame": "world",
     "robots": [{"id": 1, "vx": 0.1, "vy": -0.05}, {"id": 2, "vx": 0.0, "vy": 0.0}]}

Pose datagram (bridge -> driver), any subset of robots, ``theta`` (rad) optional::

    {"type": "poses", "v": 1, "robots": [{"id": 1, "x": 1.20, "y": 0.85, "theta": 0.31}]}

Ids are 1-based; x, y in m; vx, vy in m/s. More than ``ROBOTS_PER_DATAGRAM`` robots are
split over several datagrams with the same ``seq``.
"""

from __future__ import annotations

import json
import math
import socket
import threading
from collections.abc import Callable
from typing import Any, ClassVar

from server.drivers.base import Backoff, Driver
from server.plant import FloatArray

VERSION = 1
#: Robots per command datagram (a 64 KiB datagram holds about 1500).
ROBOTS_PER_DATAGRAM = 500
#: Largest datagram read (bytes).
MAX_DATAGRAM = 65535
#: Socket read timeout: how often the receiver checks for stop (s).
READ_TIMEOUT = 0.05

PoseStore = Callable[[int, float, float, "float | None"], None]


def encode_commands(velocity: FloatArray, seq: int, t: float) -> list[bytes]:
    """Command datagrams for ``velocity`` (shape (n, 2), m/s, world frame); one unless
    n > ``ROBOTS_PER_DATAGRAM``."""
    rows = velocity.tolist()
    out = []
    for start in range(0, len(rows), ROBOTS_PER_DATAGRAM):
        robots = [
            {"id": i, "vx": vx, "vy": vy}
            for i, (vx, vy) in enumerate(rows[start : start + ROBOTS_PER_DATAGRAM], start + 1)
        ]
        message = {
            "type": "cmd",
            "v": VERSION,
            "seq": seq,
            "t": round(t, 6),
            "frame": "world",
            "robots": robots,
        }
        out.append(json.dumps(message, separators=(",", ":")).encode())
    return out


def decode_poses(data: bytes, count: int) -> list[tuple[int, float, float, float | None]]:
    """(0-based index, x m, y m, theta rad or None) for each robot in a pose datagram;
    ValueError saying what was expected and what arrived otherwise."""
    try:
        message = json.loads(data)
    except ValueError as exc:
        raise ValueError(f"a pose datagram is JSON, got {data[:80]!r} ({exc})") from None
    if not isinstance(message, dict) or message.get("type") != "poses":
        raise ValueError(
            f"expected {{'type': 'poses', 'v': 1, 'robots': [...]}}, got {str(message)[:120]}"
        )
    if message.get("v", VERSION) != VERSION:
        raise ValueError(f"pose datagram version {VERSION} expected, got {message.get('v')!r}")
    robots = message.get("robots")
    if not isinstance(robots, list):
        raise ValueError(f"'robots' must be a list of poses, got {robots!r}"[:200])
    out = []
    for item in robots:
        try:
            i = int(item["id"])
            x, y = float(item["x"]), float(item["y"])
            theta = item.get("theta")
            heading = None if theta is None else float(theta)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(
                f"each pose is {{'id': 1.., 'x': m, 'y': m, 'theta': rad}}, got {item!r} ({exc!r})"[
                    :300
                ]
            ) from None
        if not 1 <= i <= count:
            raise ValueError(f"pose for robot {i}: ids are 1..{count}")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"pose for robot {i} is not finite: x={x}, y={y}")
        out.append((i - 1, x, y, heading))
    return out


class PoseListener:
    """Receives pose datagrams on a bound UDP socket and stores them; shared by the UDP
    driver and by omni-serial's ``pose_source = "udp"`` (a camera tracker).

    Parameters
    ----------
    count : int
        Number of robots n.
    store : callable
        ``store(index, x, y, theta)`` for each pose (0-based index; m, m, rad or None).
    stopping : threading.Event
        Set when the owner stops; ``run`` returns soon after.
    host, port : str, int
        Where to bind (port 0: any free port; see :attr:`address`). Raises OSError naming
        the address if it cannot bind.
    """

    def __init__(
        self, count: int, store: PoseStore, stopping: threading.Event, host: str, port: int
    ) -> None:
        self.count = count
        self.store = store
        self.stopping = stopping
        self.bad_datagrams = 0
        self.last_error = ""
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"cannot listen for poses on {host}:{port}: {exc}") from exc
        self.sock.settimeout(READ_TIMEOUT)
        self.address: tuple[str, int] = self.sock.getsockname()[:2]

    def run(self) -> None:
        """Receive until ``stopping`` is set (the owner's I/O thread)."""
        while not self.stopping.is_set():
            try:
                data, _ = self.sock.recvfrom(MAX_DATAGRAM)
            except TimeoutError:
                continue
            except ConnectionRefusedError:  # an ICMP echo of our own send: no bridge yet
                continue
            except OSError as exc:
                if self.stopping.is_set():
                    return
                self.last_error = f"receiving poses failed: {exc}"
                self.stopping.wait(READ_TIMEOUT)
                continue
            try:
                poses = decode_poses(data, self.count)
            except ValueError as exc:
                self.bad_datagrams += 1
                self.last_error = str(exc)
                continue
            for index, x, y, heading in poses:
                self.store(index, x, y, heading)

    def close(self) -> None:
        self.sock.close()


class UdpDriver(Driver):
    """Command datagrams to a lab's bridge, pose datagrams from it.

    Parameters
    ----------
    count : int
        Number of robots n.
    host, send_port : str, int
        Where commands go (default 127.0.0.1:9870).
    listen_host, listen_port : str, int
        Where poses arrive (default 127.0.0.1:9871; port 0 picks a free one).
    **limits
        The :class:`Driver` parameters.
    """

    kind: ClassVar[str] = "udp"

    def __init__(
        self,
        count: int,
        host: str = "127.0.0.1",
        send_port: int = 9870,
        listen_host: str = "127.0.0.1",
        listen_port: int = 9871,
        **limits: Any,
    ) -> None:
        super().__init__(count, **limits)
        self.target = (host, int(send_port))
        self.listener = PoseListener(
            count, self._store_pose, self._stopping, listen_host, listen_port
        )
        self._t0 = self._clock()
        self._sends = 0
        # Connectionless: the link is up once the socket is bound; a failing send takes it
        # down, the next good one brings it back.
        self._link_up(f"sending to {host}:{send_port} from {self.address[0]}:{self.address[1]}")
        self._start(self._sender, self.listener.run)

    @property
    def address(self) -> tuple[str, int]:
        """The local (host, port) that receives poses and sends commands."""
        return self.listener.address

    def _sender(self) -> None:
        backoff = Backoff()
        sent = -1
        self._send(-1, self._zero)
        while not self._stopping.is_set():
            seq, cmd = self._wait_command(self.keepalive, sent)
            if self._stopping.is_set():
                break
            if self._send(seq, cmd):
                sent = seq
                backoff.reset()
                self._link_up(f"sending to {self.target[0]}:{self.target[1]}")
            else:
                self._sleep(backoff.next())
        self._send(-1, self._zero)

    def _send(self, seq: int, cmd: FloatArray) -> bool:
        try:
            self._sends += 1
            for datagram in encode_commands(cmd, self._sends, self._clock() - self._t0):
                self.listener.sock.sendto(datagram, self.target)
        except OSError as exc:
            if not self._stopping.is_set():
                self._link_down(f"sending to {self.target[0]}:{self.target[1]} failed: {exc}")
            return False
        self._mark_sent(seq)
        return True

    def _release(self) -> None:
        self.listener.close()

    def __repr__(self) -> str:
        return f"UdpDriver(count={self.count}, target={self.target}, listen={self.address})"
