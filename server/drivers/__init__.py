"""Real robots behind the ``Plant`` interface (issue 5), and the factory that picks a plant.

- :mod:`server.drivers.base`: the :class:`Driver` base (a ``Plant`` for ``closed`` mode): its
  command slot, pose cache, I/O threads and link lifecycle.
- :mod:`server.drivers.safety`: the :class:`SafetyFilter` every command passes through.
- :mod:`server.drivers.health`: what a driver reports (:class:`Health`, events, errors).
- :mod:`server.drivers.mirror`: the :class:`MirrorPlant` wrapper (``mirror`` mode).
- :mod:`server.drivers.paced`: :class:`Paced`, a plant stepped in real time.
- :mod:`server.drivers.rosbridge`: ROS 1 and ROS 2 robots through rosbridge's websocket.
- :mod:`server.drivers.omni_serial`: omnidirectional bases over a serial (Bluetooth) link.
- :mod:`server.drivers.udp`: one JSON datagram a tick, for a lab's own bridge.

:func:`make_plant_for` is what the simulation calls: the simulated plant when the scenario has
no ``[driver]`` table, a :class:`MirrorPlant` in ``mirror`` mode, the driver in ``closed``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from server.drivers.base import Driver
from server.drivers.health import DriverError, DriverEvent, Health
from server.drivers.mirror import MirrorPlant
from server.drivers.paced import Paced
from server.drivers.safety import SafetyFilter
from server.plant import Plant
from server.scenario import Scenario


def initial_poses(scenario: Scenario) -> np.ndarray[Any, np.dtype[np.float64]]:
    """The scenario's initial body positions eta_i(0) = q_i(0) + d_i, shape (n, 2), m."""
    return np.array(scenario.initial_list(), dtype=np.float64) + np.array(
        scenario.offset_list(), dtype=np.float64
    )


def make_driver(scenario: Scenario) -> Driver:
    """The driver that the scenario's ``[driver]`` table names, started (its I/O thread
    running). Fresh poses are required when the mode is ``closed`` or the commands need
    headings (rosbridge in the body frame, omni-serial with a pose source).

    Raises ValueError if the scenario has no ``[driver]`` table; OSError if a socket cannot
    be bound (the message names the address).
    """
    d = scenario.driver
    if d is None:
        raise ValueError("the scenario has no [driver] table: add one, e.g. kind = 'udp'")
    n = scenario.robots.count
    closed = d.mode == "closed"
    common: dict[str, Any] = {
        "max_speed": d.max_speed,
        "max_accel": d.max_accel,
        "pose_timeout": d.pose_timeout,
        "command_timeout": d.command_timeout,
        "initial": initial_poses(scenario),
        "n_obstacles": len(scenario.obstacles),
    }
    if d.kind == "rosbridge":
        from server.drivers.rosbridge import RosbridgeDriver

        return RosbridgeDriver(
            n,
            url=d.url,
            cmd_topic=d.cmd_topic,
            pose_topic=d.pose_topic,
            cmd_frame=d.cmd_frame,
            require_poses=closed or d.cmd_frame == "body",
            **common,
        )
    if d.kind == "udp":
        from server.drivers.udp import UdpDriver

        return UdpDriver(
            n,
            host=d.host,
            send_port=d.send_port,
            listen_host=d.listen_host,
            listen_port=d.listen_port,
            require_poses=closed,
            **common,
        )
    from server.drivers.omni_serial import OmniSerialDriver

    return OmniSerialDriver(
        n,
        port=d.port,
        baud=d.baud,
        wheel_angles=[math.radians(a) for a in d.wheel_angles],
        wheel_radius=d.wheel_radius,
        base_radius=d.base_radius,
        pose_source=d.pose_source,
        listen_host=d.listen_host,
        listen_port=d.listen_port,
        require_poses=closed or d.pose_source != "none",
        **common,
    )


def make_plant_for(scenario: Scenario) -> Plant:
    """The plant a trial of ``scenario`` runs on.

    - no ``[driver]``: the simulated plant that ``sim.plant`` names;
    - ``mode = "mirror"``: :class:`MirrorPlant` (the simulation, and the robots get the same
      limited velocities);
    - ``mode = "closed"``: the :class:`Driver` itself (positions are the measured poses).

    The caller owns the plant: ``close()`` it when the trial ends (that zeroes the robots).
    A driver-backed plant also has ``health()`` and ``events()``: see docs/robots.md.
    """
    from server.simulation import make_plant

    if scenario.driver is None:
        return make_plant(scenario)
    if scenario.driver.mode == "closed":
        return make_driver(scenario)
    sim = make_plant(scenario)
    try:
        return MirrorPlant(sim, make_driver(scenario))
    except BaseException:
        sim.close()
        raise


__all__ = [
    "Driver",
    "DriverError",
    "DriverEvent",
    "Health",
    "MirrorPlant",
    "Paced",
    "SafetyFilter",
    "initial_poses",
    "make_driver",
    "make_plant_for",
]
