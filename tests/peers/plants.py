"""Each driver wired to its peer (a *rig*), and plant factories for the shared conformance
suite: the rigs paced in real time (``server.drivers.paced.Paced``) so that ``step(v, dt)``
moves the robots for ``dt`` seconds. The peers publish poses at 100 Hz, so a measured pose
lags the robot by at most 10 ms: under 1 mm at the suite's speeds (<= 0.07 m/s)."""

from __future__ import annotations

import math
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.drivers.base import Driver
from server.drivers.omni_serial import DEFAULT_WHEEL_ANGLES, OmniSerialDriver
from server.drivers.paced import Paced
from server.drivers.rosbridge import RosbridgeDriver
from server.drivers.udp import UdpDriver
from server.plant import FloatArray
from tests.peers.robots import SimRobots
from tests.peers.rosbridge import RosbridgePeer
from tests.peers.serial import SerialPeer
from tests.peers.udp import UdpPeer

KINDS = ("rosbridge", "udp", "omni-serial")
POSE_RATE = 100.0  # Hz
READY = 5.0  # s
#: Headings of the peers' robots (rad): not 0, so that the frame rotations are exercised.
HEADINGS = (0.3, -1.2, 2.5, 3.1, -2.9, 0.0)
#: The serial robots' wheels: angles (rad), wheel radius (m), base radius (m).
WHEELS = (DEFAULT_WHEEL_ANGLES, 0.024, 0.06)
#: The suite sends a new random velocity every tick: no acceleration limit in the way.
SUITE_LIMITS: dict[str, Any] = {"max_speed": 0.5, "max_accel": 1000.0}


@dataclass
class Rig:
    """A driver, its peer and the peer's simulated robots; ``close`` closes all three."""

    driver: Driver
    peer: Any
    robots: SimRobots
    tmp: str | None = None

    def close(self) -> None:
        try:
            self.driver.close()
        finally:
            self.peer.close()
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rig(
    kind: str,
    initial: FloatArray,
    headings: Sequence[float] | None = None,
    rate: float = POSE_RATE,
    ready: bool = True,
    **driver_args: Any,
) -> Rig:
    """Start the peer of ``kind`` with robots at ``initial`` (shape (n, 2), m) and a driver
    connected to it (waiting until it is healthy, if ``ready``)."""
    n = len(initial)
    if headings is None:
        headings = HEADINGS[:n] if n <= len(HEADINGS) else [0.0] * n
    robots = SimRobots(initial, np.array(headings, dtype=float))
    args: dict[str, Any] = {"initial": initial, **driver_args}
    tmp = None
    peer: Any
    make: Callable[[], Driver]
    if kind == "rosbridge":
        peer = RosbridgePeer(robots, rate=rate)
        make = lambda: RosbridgeDriver(n, url=peer.url, **args)  # noqa: E731
    elif kind == "udp":
        peer = UdpPeer(robots, rate=rate)
        make = lambda: UdpDriver(n, send_port=peer.port, listen_port=0, **args)  # noqa: E731
    elif kind == "omni-serial":
        tmp = tempfile.mkdtemp(prefix="hrn-serial-")
        path = Path(tmp) / "rfcomm0"
        peer = SerialPeer(robots, path, *WHEELS, rate=rate)
        angles, wheel_radius, base_radius = WHEELS
        make = lambda: OmniSerialDriver(  # noqa: E731
            n,
            str(path),
            wheel_angles=angles,
            wheel_radius=wheel_radius,
            base_radius=base_radius,
            **args,
        )
    else:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    try:
        driver = make()
    except BaseException:
        peer.close()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    out = Rig(driver, peer, robots, tmp)
    if ready:
        health = driver.wait_ready(READY)
        if not health.ok:
            out.close()
            raise RuntimeError(f"{kind} driver not ready: {health.reason}")
    return out


class PeerPlant(Paced):
    """A rig's driver, paced in real time; closing it closes the whole rig."""

    def __init__(self, r: Rig) -> None:
        super().__init__(r.driver)
        self.rig = r

    def close(self) -> None:
        self.rig.close()


def _factory(kind: str) -> Callable[[FloatArray, Sequence[object]], PeerPlant]:
    def make(initial: FloatArray, obstacles: Sequence[object]) -> PeerPlant:
        return PeerPlant(rig(kind, initial, n_obstacles=len(obstacles), **SUITE_LIMITS))

    make.__name__ = f"{kind.replace('-', '_')}_plant"
    return make


FACTORIES: dict[str, Callable[[FloatArray, Sequence[object]], PeerPlant]] = {
    kind: _factory(kind) for kind in KINDS
}


@dataclass
class Lab:
    """A peer and its simulated robots, for a server to reach: ``table`` is the scenario's
    ``[driver]`` table that points at the peer (the server builds the driver itself)."""

    peer: Any
    robots: SimRobots
    table: dict[str, Any]
    tmp: str | None = None

    def close(self) -> None:
        try:
            self.peer.close()
        finally:
            if self.tmp is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> Lab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def lab(
    kind: str,
    initial: FloatArray,
    mode: str = "closed",
    headings: Sequence[float] | None = None,
    rate: float = POSE_RATE,
    **table: Any,
) -> Lab:
    """Start the peer of ``kind`` with robots at ``initial`` (shape (n, 2), m); ``table``
    entries are added to the ``[driver]`` table (limits, timeouts)."""
    n = len(initial)
    if headings is None:
        headings = HEADINGS[:n] if n <= len(HEADINGS) else [0.0] * n
    robots = SimRobots(initial, np.array(headings, dtype=float))
    tmp = None
    peer: Any
    out: dict[str, Any] = {"kind": kind, "mode": mode, **table}
    if kind == "rosbridge":
        peer = RosbridgePeer(robots, rate=rate)
        out["url"] = peer.url
    elif kind == "udp":
        peer = UdpPeer(robots, rate=rate)
        out.update(send_port=peer.port, listen_port=0)  # the peer answers where commands come from
    elif kind == "omni-serial":
        tmp = tempfile.mkdtemp(prefix="hrn-serial-")
        path = Path(tmp) / "rfcomm0"
        peer = SerialPeer(robots, path, *WHEELS, rate=rate)
        angles, wheel_radius, base_radius = WHEELS
        out.update(
            port=str(path),
            wheel_angles=[math.degrees(a) for a in angles],
            wheel_radius=wheel_radius,
            base_radius=base_radius,
        )
    else:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return Lab(peer, robots, out, tmp)
