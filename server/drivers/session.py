"""A trial's real robots: connect before the trial, judge every tick, zero on every way out.

:class:`RobotSession` is what a runner (the live server's, or ``hrn run``'s) holds for the
length of one trial on real robots. It builds the plant with :func:`make_plant_for`, waits
until the driver is healthy (or says why it is not, naming the driver and its address), and
in ``closed`` mode resolves the scenario's initial positions from the measured poses
(q_i(0) = eta_i - d_i), so that the channel's history starts where the robots really are.

Sans-asyncio, like the drivers: :meth:`RobotSession.open` blocks (run it in a worker thread
from an event loop); everything else is a cheap read or a non-blocking queue put, except
:meth:`RobotSession.close`, which waits (at most ~0.5 s) for the final zero to leave.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.drivers import make_plant_for
from server.drivers.base import Driver, DriverError, DriverEvent, Health
from server.drivers.mirror import MirrorPlant
from server.errors import Unavailable
from server.plant import FloatArray, Plant
from server.scenario import Driver as DriverTable
from server.scenario import Scenario
from server.simulation import Simulation

log = logging.getLogger(__name__)

#: How long a trial waits at its start for the driver to be healthy (s).
READY_TIMEOUT = 5.0


class DriverUnavailable(DriverError, Unavailable):
    """The robots cannot be used now (no link, no fresh poses, a port that will not open):
    the message names the driver, its address and why. The live server answers 503."""


def describe(d: DriverTable) -> str:
    """The driver and where its robots are, for messages: e.g. ``"rosbridge driver at
    ws://10.0.0.2:9090"`` or ``"udp driver (commands to 127.0.0.1:9870, poses on
    127.0.0.1:9871)"``."""
    if d.kind == "rosbridge":
        return f"rosbridge driver at {d.url}"
    if d.kind == "udp":
        return (
            f"udp driver (commands to {d.host}:{d.send_port}, "
            f"poses on {d.listen_host}:{d.listen_port})"
        )
    where = f"omni-serial driver on {d.port}"
    if d.pose_source == "udp":
        where += f" (poses on {d.listen_host}:{d.listen_port})"
    return where


def resources(d: DriverTable, count: int) -> frozenset[str]:
    """What a trial on this driver holds exclusively: two trials whose sets meet would
    command the same robots (or fight for one port), so only one may run at a time."""
    if d.kind == "rosbridge":
        url = d.url.rstrip("/")
        return frozenset(f"{url} {d.cmd_topic.format(i=i)}" for i in range(1, count + 1))
    held = set()
    if d.kind == "udp":
        held.add(f"udp commands to {d.host}:{d.send_port}")
    else:
        held.add(f"serial {d.port}")
    if (d.kind == "udp" or d.pose_source == "udp") and d.listen_port:
        held.add(f"udp poses on {d.listen_host}:{d.listen_port}")
    return frozenset(held)


def with_measured_initial(scenario: Scenario, eta: FloatArray) -> Scenario:
    """``scenario`` (resolved) with ``robots.initial`` set to q_i(0) = eta_i - d_i for the
    measured body positions ``eta`` (shape (n, 2), m). Raises ScenarioError, naming
    ``robots.initial`` and the values, if the measured positions are not a valid start."""
    data: dict[str, Any] = scenario.resolved().model_dump(mode="json")
    offsets = np.array(scenario.offset_list(), dtype=np.float64)
    q0 = np.asarray(eta, dtype=np.float64).reshape(offsets.shape) - offsets
    data["robots"]["initial"] = [[float(x), float(y)] for x, y in q0]
    return Scenario.parse(data, source="the robots' measured poses")


def driver_of(plant: Plant) -> Driver:
    """The driver behind a plant that :func:`make_plant_for` built for a ``[driver]``."""
    if isinstance(plant, Driver):
        return plant
    if isinstance(plant, MirrorPlant):
        return plant.driver
    raise TypeError(f"expected a Driver or a MirrorPlant, got {type(plant).__name__}")


@dataclass
class RobotSession:
    """One trial's real robots.

    Attributes
    ----------
    scenario : Scenario
        The scenario the trial runs: in ``closed`` mode, resolved with the measured initial
        positions (record this one); in ``mirror`` mode, the one given.
    plant : Plant
        The :class:`Driver` (closed) or the :class:`MirrorPlant` (mirror). Owned.
    driver : Driver
        The driver itself (the plant, or the one the mirror sends to).
    description : str
        :func:`describe` of the ``[driver]`` table.
    startup : tuple of str
        The driver's events while connecting, as sentences (they are taken out of
        :meth:`events`, which then reports only what happens after the start).
    """

    scenario: Scenario
    plant: Plant
    driver: Driver
    description: str
    startup: tuple[str, ...] = ()
    """What the driver said while connecting (link up, first poses), oldest first."""

    @classmethod
    def open(cls, scenario: Scenario, timeout: float | None = None) -> RobotSession:
        """Connect to the robots of ``scenario``'s ``[driver]`` and wait (at most
        ``timeout`` s, default ``READY_TIMEOUT``) until the driver is healthy. Blocks: not
        for an event loop.

        Raises DriverUnavailable naming the driver, the address and the reason (a port
        that will not bind or open, no link, no fresh pose within ``timeout``), with
        nothing left open; ScenarioError if the measured poses are not a valid start.
        """
        table = scenario.driver
        if table is None:
            raise ValueError("the scenario has no [driver] table: nothing to connect to")
        what = describe(table)
        if timeout is None:
            timeout = READY_TIMEOUT
        try:
            plant = make_plant_for(scenario)
        except (OSError, DriverError, ValueError) as exc:
            raise DriverUnavailable(f"{what}: cannot start: {exc}") from exc
        try:
            driver = driver_of(plant)
            health = driver.wait_ready(timeout)
            if not health.ok:
                raise DriverUnavailable(f"{what}: not ready after {timeout:g} s: {health.reason}")
            resolved = scenario
            if table.mode == "closed":
                resolved = with_measured_initial(scenario, driver.poses())
        except BaseException:
            plant.close()
            raise
        startup = tuple(e.message for e in driver.events())
        log.info("%s: ready (%s mode)", what, table.mode)
        return cls(resolved, plant, driver, what, startup)

    @property
    def mode(self) -> str:
        """``"mirror"`` or ``"closed"``."""
        assert self.scenario.driver is not None  # open() refuses a scenario without one
        return self.scenario.driver.mode

    def simulation(self, live: bool = False) -> Simulation:
        """The trial's simulation, stepping this session's plant (``live``: a server
        trial's, whose rows carry the live columns, see ``Simulation``)."""
        return Simulation(self.scenario, plant=self.plant, live=live)

    def tick_check(self) -> str | None:
        """After a tick: None if its command reached the robots, else why the robots were
        stopped (a runner pauses the trial). A plain attribute read, for every tick."""
        health = self.driver.tick_health
        return None if health.ok else health.reason

    def health(self) -> Health:
        """The driver's health now (locks and a clock read, not for every tick; thread-safe)."""
        return self.driver.health()

    def events(self) -> list[DriverEvent]:
        """The driver's events since the last call."""
        return self.driver.events()

    def halt(self) -> None:
        """Zero every robot now (queued ahead of anything else; does not wait)."""
        self.plant.halt()

    def close(self) -> None:
        """Zero the robots, wait (<= ~0.5 s) for it to leave, release the link. Idempotent."""
        self.plant.close()

    def view(self) -> dict[str, Any]:
        """What the experimenter sees of the robots: kind, mode, address, health now."""
        assert self.scenario.driver is not None
        return {
            "kind": self.scenario.driver.kind,
            "mode": self.mode,
            "address": self.description,
            "health": self.health().as_dict(),
        }
