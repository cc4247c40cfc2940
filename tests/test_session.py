"""A trial's real robots (server.drivers.session), in process: what a driver is called in
messages, what a trial on it holds, the measured start, and RobotSession's open, tick check,
view and close against the UDP peer on 127.0.0.1 (every wait bounded, a fraction of a
second). tests/test_robot_trials.py runs the same session through real servers."""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterator
from typing import Any, cast

import numpy as np
import pytest

from server.drivers import session
from server.drivers.base import Driver
from server.drivers.mirror import MirrorPlant
from server.drivers.session import (
    DriverUnavailable,
    RobotSession,
    describe,
    driver_of,
    resources,
    with_measured_initial,
)
from server.drivers.udp import UdpDriver
from server.errors import Unavailable
from server.plant import KinematicPlant
from server.problems import ScenarioError
from server.scenario import Driver as DriverTable
from server.scenario import Scenario
from tests.peers.plants import Lab, lab

OFFSETS = [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]]
ETA0 = np.add([1.0, 1.0], OFFSETS)


def _scenario(table: dict[str, Any] | None, initial: Any = (1.5, 1.25)) -> Scenario:
    data: dict[str, Any] = {
        "name": "lab",
        "robots": {"count": 3, "initial": list(initial), "accessible": [2], "offsets": OFFSETS},
        "sim": {"dt": 0.02, "plant": "kinematic"},
    }
    if table is not None:
        data["driver"] = table
    return Scenario.parse(data)


def _table(**fields: Any) -> DriverTable:
    return DriverTable(**fields)


# -- describe and resources ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fields", "text"),
    [
        (
            {"kind": "rosbridge", "url": "ws://10.0.0.2:9090"},
            "rosbridge driver at ws://10.0.0.2:9090",
        ),
        (
            {
                "kind": "udp",
                "host": "10.0.0.5",
                "send_port": 7000,
                "listen_host": "0.0.0.0",
                "listen_port": 7001,
            },
            "udp driver (commands to 10.0.0.5:7000, poses on 0.0.0.0:7001)",
        ),
        ({"kind": "omni-serial", "port": "/dev/rfcomm3"}, "omni-serial driver on /dev/rfcomm3"),
        (
            {
                "kind": "omni-serial",
                "port": "/dev/rfcomm3",
                "pose_source": "udp",
                "listen_host": "0.0.0.0",
                "listen_port": 7002,
            },
            "omni-serial driver on /dev/rfcomm3 (poses on 0.0.0.0:7002)",
        ),
    ],
)
def test_describe_names_the_driver_and_where_its_robots_are(
    fields: dict[str, Any], text: str
) -> None:
    assert describe(_table(**fields)) == text


def test_rosbridge_robots_are_held_one_command_topic_each() -> None:
    held = resources(_table(kind="rosbridge", url="ws://10.0.0.2:9090/"), 2)
    assert held == {"ws://10.0.0.2:9090 /robot1/cmd_vel", "ws://10.0.0.2:9090 /robot2/cmd_vel"}
    # The same robots however the URL is written; other robots of the same bridge are free.
    assert held == resources(_table(kind="rosbridge", url="ws://10.0.0.2:9090"), 2)
    other = resources(_table(kind="rosbridge", url="ws://10.0.0.2:9090", cmd_topic="/b{i}/c"), 2)
    assert not held & other
    assert resources(_table(kind="rosbridge", url="ws://lab-X"), 1) == {
        "ws://lab-X /robot1/cmd_vel"
    }


def test_udp_robots_are_held_by_their_command_and_pose_addresses() -> None:
    held = resources(_table(kind="udp", host="10.0.0.5", send_port=7000, listen_port=7001), 3)
    assert held == {"udp commands to 10.0.0.5:7000", "udp poses on 127.0.0.1:7001"}
    # Port 0 is any free port: nothing to hold.
    assert resources(_table(kind="udp", listen_port=0), 3) == {"udp commands to 127.0.0.1:9870"}


def test_serial_robots_are_held_by_their_port_and_tracker() -> None:
    assert resources(_table(kind="omni-serial", port="/dev/rfcomm3"), 3) == {"serial /dev/rfcomm3"}
    tracked = resources(_table(kind="omni-serial", pose_source="udp", listen_port=7002), 3)
    assert tracked == {"serial /dev/rfcomm0", "udp poses on 127.0.0.1:7002"}
    untracked = resources(_table(kind="omni-serial", pose_source="udp", listen_port=0), 3)
    assert untracked == {"serial /dev/rfcomm0"}


# -- the measured start and the driver behind a plant -----------------------------------------


def test_the_measured_start_is_the_poses_minus_the_offsets() -> None:
    s = _scenario(None)
    eta = np.array([[1.7, 1.0], [1.45, 1.25], [1.1, 1.5]])
    measured = with_measured_initial(s, eta)
    np.testing.assert_allclose(measured.initial_list(), eta - OFFSETS, rtol=0, atol=1e-15)
    assert measured.name == s.name and measured.robots.offsets == s.robots.offsets


def test_a_measured_start_outside_the_field_is_refused_naming_it() -> None:
    with pytest.raises(ScenarioError) as err:
        with_measured_initial(_scenario(None), np.array([[9.0, 1.0], [1.0, 1.2], [0.8, 1.0]]))
    assert err.value.source == "the robots' measured poses"
    assert [p.field for p in err.value.problems] == ["robots.initial (robot 1)"]


def test_driver_of_finds_the_driver_behind_a_plant() -> None:
    with UdpDriver(3, send_port=9, listen_port=0) as d:
        assert driver_of(d) is d
        mirror = MirrorPlant(KinematicPlant(ETA0), d)
        assert driver_of(mirror) is d
    with pytest.raises(TypeError, match="expected a Driver or a MirrorPlant, got KinematicPlant"):
        driver_of(KinematicPlant(ETA0))


# -- RobotSession against the UDP peer ----------------------------------------------------------


@pytest.fixture
def udp_lab() -> Iterator[Lab]:
    with lab("udp", ETA0) as lb:
        yield lb


def test_a_closed_session_starts_where_the_robots_are(
    udp_lab: Lab, caplog: pytest.LogCaptureFixture
) -> None:
    s = _scenario(udp_lab.table)  # the file says 1.5, 1.25; the robots stand at 1.0, 1.0
    with caplog.at_level(logging.INFO, logger="server.drivers.session"):
        live = RobotSession.open(s, timeout=3.0)
    assert [r.getMessage() for r in caplog.records] == [
        f"{describe(cast(DriverTable, s.driver))}: ready (closed mode)"
    ]
    try:
        assert live.mode == "closed" and live.plant is live.driver
        assert isinstance(live.driver, UdpDriver)
        np.testing.assert_allclose(live.scenario.initial_list(), [[1.0, 1.0]] * 3, atol=1e-9)
        assert live.description == describe(cast(DriverTable, s.driver))
        assert any("udp link up" in line for line in live.startup)
        assert live.events() == []  # the start's events went to startup
        assert live.tick_check() == "no command sent yet"
        live.driver.step(np.zeros((3, 2)), 0.02)
        assert live.tick_check() is None
        view = live.view()
        assert {k: view[k] for k in ("kind", "mode", "address")} == {
            "kind": "udp",
            "mode": "closed",
            "address": live.description,
        }
        assert view["health"]["ok"] is True and len(view["health"]["pose_age"]) == 3
        sim = live.simulation()
        assert sim.plant is live.plant
    finally:
        live.close()
    commands = [m for m in udp_lab.peer.received() if m.get("type") == "cmd"]
    assert all(r["vx"] == r["vy"] == 0.0 for r in commands[-1]["robots"])


def test_a_mirror_session_keeps_the_scenarios_start(udp_lab: Lab) -> None:
    s = _scenario({**udp_lab.table, "mode": "mirror"})
    live = RobotSession.open(s, timeout=3.0)
    try:
        assert live.mode == "mirror" and live.scenario is s
        assert isinstance(live.plant, MirrorPlant) and live.plant.driver is live.driver
        live.halt()
        assert live.health().link
    finally:
        live.close()


def test_a_session_on_silent_robots_is_unavailable_and_closes_what_it_opened(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as quiet:
        quiet.bind(("127.0.0.1", 0))
        table = {
            "kind": "udp",
            "mode": "closed",
            "send_port": quiet.getsockname()[1],
            "listen_port": 0,
        }
        monkeypatch.setattr(session, "READY_TIMEOUT", 0.1)
        opened: list[Driver] = []
        real = session.make_plant_for

        def spy(s: Scenario) -> Any:
            plant = real(s)
            opened.append(plant)  # type: ignore[arg-type]
            return plant

        monkeypatch.setattr(session, "make_plant_for", spy)
        with pytest.raises(DriverUnavailable) as err:
            RobotSession.open(_scenario(table))
    assert str(err.value) == (
        f"udp driver (commands to 127.0.0.1:{table['send_port']}, poses on 127.0.0.1:0): "
        "not ready after 0.1 s: no pose yet from robot 1"
    )
    assert isinstance(err.value, Unavailable) and err.value.status == 503
    (d,) = opened
    with pytest.raises(Exception, match="closed"):
        d.send(np.zeros((3, 2)))


def test_a_session_whose_port_will_not_open_says_so() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        table = {"kind": "udp", "mode": "closed", "listen_port": port}
        with pytest.raises(DriverUnavailable) as err:
            RobotSession.open(_scenario(table), timeout=0.1)
    assert str(err.value).startswith(
        f"udp driver (commands to 127.0.0.1:9870, poses on 127.0.0.1:{port}): cannot start: "
    )
    assert f"cannot listen for poses on 127.0.0.1:{port}" in str(err.value)


def test_robots_standing_outside_the_field_are_refused_and_released() -> None:
    outside = np.add([[9.0, 1.0]], OFFSETS)
    with lab("udp", outside) as lb, pytest.raises(ScenarioError, match=r"robots\.initial"):
        RobotSession.open(_scenario(lb.table), timeout=3.0)


def test_a_scenario_without_robots_has_nothing_to_connect_to() -> None:
    with pytest.raises(
        ValueError, match=r"^the scenario has no \[driver\] table: nothing to connect to$"
    ):
        RobotSession.open(_scenario(None))
