"""A UDP bridge peer: receives the driver's command datagrams, drives simulated robots
(world frame) and sends pose datagrams back to the address the commands came from (or to
``reply_to``) at ``rate`` Hz. ``datagrams`` lists (t, decoded JSON) received."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from typing import Any

from tests.peers.robots import SimRobots


class UdpPeer:
    def __init__(
        self,
        robots: SimRobots,
        rate: float = 50.0,
        reply_to: tuple[str, int] | None = None,
        with_theta: bool = True,
    ) -> None:
        self.robots = robots
        self.period = 1.0 / rate
        self.reply_to = reply_to
        self.with_theta = with_theta
        self.datagrams: list[tuple[float, dict[str, Any]]] = []
        self.publishing = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._down = threading.Event()
        self.sock = self._bind(0)
        self.port: int = self.sock.getsockname()[1]
        self._threads = [
            threading.Thread(target=self._receive, name="udp-peer-rx", daemon=True),
            threading.Thread(target=self._publish, name="udp-peer-tx", daemon=True),
        ]
        for t in self._threads:
            t.start()

    @staticmethod
    def _bind(port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))
        sock.settimeout(0.05)
        return sock

    def received(self) -> list[dict[str, Any]]:
        with self._lock:
            return [m for _, m in self.datagrams]

    def drop(self, down_for: float) -> threading.Thread:
        """Go silent (no poses, commands ignored) for ``down_for`` s, then come back."""
        self._down.set()
        self.robots.stop()

        def back() -> None:
            if not self._stop.wait(down_for):
                self._down.clear()

        t = threading.Thread(target=back, daemon=True)
        t.start()
        return t

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if self._down.is_set():
                continue
            message = json.loads(data)
            with self._lock:
                self.datagrams.append((time.monotonic(), message))
            if self.reply_to is None:
                self.reply_to = addr
            if message.get("type") == "cmd":
                for r in message["robots"]:
                    self.robots.set_world(int(r["id"]) - 1, float(r["vx"]), float(r["vy"]))

    def _publish(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period
            if self._stop.wait(max(0.0, next_t - time.monotonic())):
                return
            if self._down.is_set() or not self.publishing or self.reply_to is None:
                continue
            eta, heading, _ = self.robots.state()
            robots = []
            for k in range(self.robots.count):
                pose: dict[str, Any] = {"id": k + 1, "x": eta[k, 0], "y": eta[k, 1]}
                if self.with_theta:
                    pose["theta"] = heading[k]
                robots.append(pose)
            data = json.dumps({"type": "poses", "v": 1, "robots": robots}).encode()
            with contextlib.suppress(OSError):
                self.sock.sendto(data, self.reply_to)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.sock.close()

    def __enter__(self) -> UdpPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
