"""``hrn check-driver`` (server.drivers.check), in process: the report it prints, its exit
code and the robots zeroed on every way out, on robots that move on a fake clock
(tests/peers/clocked.py), so the real-time pacing takes no time. tests/test_cli.py runs the
command itself against the UDP peer."""

from __future__ import annotations

import argparse
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.conformance import RULES
from server.drivers import check, initial_poses, paced
from server.drivers.check import check_driver
from server.drivers.session import DriverUnavailable, RobotSession, describe
from server.scenario import Scenario
from tests.peers.clocked import ClockRobots, FakeTime

TABLE: dict[str, Any] = {"kind": "udp", "mode": "closed", "send_port": 9870, "listen_port": 9871}
WHAT = "udp driver (commands to 127.0.0.1:9870, poses on 127.0.0.1:9871)"


def _scenario(**table: Any) -> Scenario:
    return Scenario.parse(
        {
            "name": "lab",
            "robots": {
                "count": 3,
                "initial": [1.0, 1.0],
                "accessible": [2],
                "offsets": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]],
            },
            "sim": {"dt": 0.02, "plant": "kinematic"},
            "driver": {**TABLE, **table},
        }
    )


class Lab:
    """The robots check_driver connects to: each open() builds ClockRobots on one clock."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, **robots: Any) -> None:
        self.clock = FakeTime()
        self.robots_args = robots
        self.opened: list[ClockRobots] = []
        self.timeouts: list[float] = []
        self.error: Exception | None = None
        monkeypatch.setattr(paced, "time", self.clock)
        monkeypatch.setattr(check, "time", self.clock)
        lab = self

        class Session(RobotSession):
            @classmethod
            def open(cls, scenario: Scenario, timeout: float | None = None) -> RobotSession:
                assert scenario.driver is not None and timeout is not None
                lab.timeouts.append(timeout)
                if lab.error is not None:
                    raise lab.error
                d = scenario.driver
                driver = ClockRobots(
                    initial_poses(scenario),
                    lab.clock,
                    max_speed=d.max_speed,
                    max_accel=d.max_accel,
                    require_poses=d.mode == "closed",
                    **lab.robots_args,
                )
                lab.opened.append(driver)
                startup = tuple(e.message for e in driver.events())
                return cls(scenario, driver, driver, describe(d), startup)

        self.session = Session
        monkeypatch.setattr(check, "RobotSession", Session)

    @property
    def driver(self) -> ClockRobots:
        (d,) = self.opened
        return d


def _run(s: Scenario, **kw: Any) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = check_driver(s, out=out, err=err, **kw)
    return code, out.getvalue(), err.getvalue()


def test_robots_that_follow_pass_every_rule_and_are_zeroed(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch)
    code, out, err = _run(_scenario(), timeout=3.0)
    assert (code, err) == (0, "")
    lines = out.splitlines()
    assert lines[0] == (
        f"checking the {WHAT}: 3 robots, closed mode, dt = 0.02 s, speeds up to 0.05 m/s, "
        "tolerance 0.01 m"
    )
    assert lines[1] == "  clocked link up: in memory"
    assert [line.split()[:2] for line in lines[2:-2]] == [["pass", rule] for rule in RULES]
    assert lines[2].startswith("  pass  protocol           Paced(ClockRobots) has")
    assert lines[-2:] == ["robots zeroed, link closed", f"{WHAT}: every rule passed"]
    assert lab.timeouts == [3.0]
    assert not lab.driver.received[-1].any() and lab.driver.released == 1


def test_the_speeds_stay_under_half_the_drivers_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch)
    code, out, _ = _run(_scenario(max_speed=0.06, max_accel=100.0), speed=0.2)
    assert code == 0, out
    assert "speeds up to 0.03 m/s" in out.splitlines()[0]
    speeds = np.sqrt((np.array(lab.driver.received) ** 2).sum(axis=2))
    assert 0.025 < speeds.max() <= 0.03 + 1e-12


def test_a_slower_speed_asked_for_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch)
    code, out, _ = _run(_scenario(max_speed=0.3, max_accel=100.0), speed=0.02)
    assert code == 0, out
    assert "speeds up to 0.02 m/s" in out.splitlines()[0]
    speeds = np.sqrt((np.array(lab.driver.received) ** 2).sum(axis=2))
    assert 0.015 < speeds.max() <= 0.02 + 1e-12


def test_the_changes_stay_under_half_the_drivers_acceleration(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    lab = Lab(monkeypatch)
    code, out, _ = _run(_scenario(max_speed=0.3, max_accel=0.5))
    assert code == 0, out
    sent = np.array(lab.driver.received)
    # Between two ticks a command changes by at most max_accel / 2 * dt = 0.005 m/s, so the
    # safety filter (0.5 m/s^2) never alters one: every command arrived as the check sent it.
    jumps = np.sqrt((np.diff(sent, axis=0) ** 2).sum(axis=2)).max(axis=1)
    moving = (np.abs(sent[1:]).sum(axis=(1, 2)) > 0) & (np.abs(sent[:-1]).sum(axis=(1, 2)) > 0)
    assert 0.004 < jumps[moving].max() <= 0.25 * 0.02 + 1e-12


def test_the_driver_is_held_to_the_scenarios_robots(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch)
    real = lab.session.open

    def one_more(scenario: Scenario, timeout: float | None = None) -> RobotSession:
        four = _scenario()
        data = four.model_dump(mode="json")
        data["robots"]["count"] = 4
        data["robots"]["offsets"] = [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0], [0.0, -0.2]]
        session = real(Scenario.parse(data), timeout)
        return RobotSession(scenario, session.plant, session.driver, session.description)

    monkeypatch.setattr(lab.session, "open", one_more)
    code, out, _ = _run(_scenario())
    assert code == 1
    assert "  FAIL  count              count is 4, expected 3 (the scenario's robots)" in out


def test_the_driver_is_held_to_the_scenarios_obstacles(monkeypatch: pytest.MonkeyPatch) -> None:
    Lab(monkeypatch)  # the robots' driver counts no obstacle
    data = _scenario().model_dump(mode="json")
    data["obstacles"] = [{"kind": "circle", "center": [3.0, 2.0], "radius": 0.1}]
    code, out, _ = _run(Scenario.parse(data))
    assert code == 1
    assert (
        "  FAIL  contacts           contacts().obstacle_events has shape (0,), expected (1,)" in out
    )


def test_robots_that_slip_fail_free_motion_and_the_rest_is_not_run(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    lab = Lab(monkeypatch, slip=0.5)
    code, out, err = _run(_scenario(), tolerance=0.002)
    assert code == 1
    assert "  pass  command-untouched " in out
    assert "  FAIL  free-motion        tick " in out and "m from eta + dt v" in out
    after = list(RULES)[list(RULES).index("free-motion") + 1 :]
    for rule in after:
        assert f"  ----  {rule:<18} not run (an earlier rule failed)\n" in out
    assert out.count("not run") == len(after) == 3
    assert out.endswith("robots zeroed, link closed\n")
    assert "driver health" not in out  # the robots are healthy, only slow
    assert err.startswith(f"error: {WHAT}: plant check: rule 'free-motion' broken: tick ")
    assert not lab.driver.received[-1].any() and lab.driver.released == 1


def test_a_failure_on_unhealthy_robots_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch, publish=True)
    # The robots stop publishing once connected: every command after that is zeroed.
    real_open = lab.session.open

    def open_then_silence(scenario: Scenario, timeout: float | None = None) -> RobotSession:
        session = real_open(scenario, timeout)
        lab.driver.publish = False
        return session

    monkeypatch.setattr(lab.session, "open", open_then_silence)
    code, out, err = _run(_scenario())
    assert code == 1
    assert "  driver health: pose from robot 1 is " in out and "(limit 0.2 s)" in out
    assert "rule '" in err


def test_no_poses_skip_free_motion_and_say_why(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch, publish=False)
    code, out, err = _run(_scenario(mode="mirror"))
    assert (code, err) == (0, "")
    assert (
        "  no poses from every robot (this driver does not need them in mirror mode): free "
        "motion cannot be measured\n" in out
    )
    assert "  skip  free-motion        skipped by the caller\n" in out
    assert "  pass  halt " in out
    assert out.endswith(f"{WHAT}: every rule passed (free-motion skipped)\n")
    # It waited POSE_WAIT for the poses (on the fake clock), then went on at once.
    assert 1000.0 + check.POSE_WAIT <= lab.driver.received_at[0] <= 1000.0 + check.POSE_WAIT + 0.02


def test_poses_that_arrive_within_the_wait_are_measured(monkeypatch: pytest.MonkeyPatch) -> None:
    lab = Lab(monkeypatch, publish=False)
    real_sleep = lab.clock.sleep

    def sleep(seconds: float) -> None:
        real_sleep(seconds)
        if lab.clock.now > 1000.5:  # the first poses arrive half a second in
            for d in lab.opened:
                d.publish = True
                d.advance(0.0)

    lab.clock.sleep = sleep  # type: ignore[method-assign]
    code, out, _ = _run(_scenario(mode="mirror"))
    assert code == 0, out
    assert "  pass  free-motion " in out and "skipped" not in out
    assert 1000.5 < lab.driver.received_at[0] <= 1000.52  # checked as soon as they came


def test_a_soft_issue_is_printed_as_a_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    Lab(monkeypatch)
    code, out, _ = _run(_scenario(), tolerance=0.5)
    assert code == 0
    assert "  warning: the free motion took the bodies at most " in out
    assert "a plant that never moves would pass too" in out


def test_robots_that_cannot_be_reached_are_an_error_naming_them(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    lab = Lab(monkeypatch)
    lab.error = DriverUnavailable(f"{WHAT}: not ready after 1 s: no pose yet from robot 1")
    code, out, err = _run(_scenario(), timeout=1.0)
    assert code == 1
    assert err == f"error: {WHAT}: not ready after 1 s: no pose yet from robot 1\n"
    assert out.startswith("checking the ") and "  pass " not in out


def test_a_scenario_without_a_driver_table_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    s = Scenario.parse({"name": "sim-only", "sim": {"plant": "kinematic"}})
    code, out, err = _run(s)
    assert (code, out) == (1, "")
    assert err == (
        "error: scenario 'sim-only' has no [driver] table: check-driver checks the robots "
        "that a [driver] table names (docs/robots.md)\n"
    )
    # Without streams of its own, the report goes to stdout and errors to stderr.
    assert check_driver(s) == 1
    assert capsys.readouterr().err == err


def test_the_report_goes_to_stdout_by_default(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    Lab(monkeypatch)
    assert check_driver(_scenario()) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith(f"checking the {WHAT}: ") and captured.err == ""


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hrn")
    check.add_command(parser.add_subparsers())
    return parser.parse_args(["check-driver", *argv])


def test_the_command_line_passes_its_options(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    path = tmp_path / "lab.toml"
    path.write_text(_scenario().to_toml())
    seen: list[tuple[Scenario, dict[str, float]]] = []

    def fake(s: Scenario, **kw: float) -> int:
        seen.append((s, kw))
        return 7

    monkeypatch.setattr(check, "check_driver", fake)
    args = _parse(
        str(path),
        "--set",
        "driver.send_port=9999",
        "--tolerance",
        "0.003",
        "--speed",
        "0.04",
        "--timeout",
        "2.5",
    )
    assert args.func(args) == 7
    ((s, kw),) = seen
    assert s.driver is not None and s.driver.send_port == 9999
    assert kw == {"tolerance": 0.003, "speed": 0.04, "timeout": 2.5}
    defaults = _parse(str(path))
    assert (defaults.tolerance, defaults.speed, defaults.timeout) == (0.01, 0.05, 5.0)


def test_the_command_documents_itself(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="hrn")
    check.add_command(parser.add_subparsers())
    parser.print_help()
    assert "check a scenario's [driver] against its robots (small, slow motions)" in " ".join(
        capsys.readouterr().out.split()
    )
    with pytest.raises(SystemExit):
        _parse("--help")
    text = " ".join(capsys.readouterr().out.split())
    for words in (
        "Connect to the robots of SCENARIO's [driver] table and check that the driver keeps "
        "the Plant contract (server.plant.check_plant): shapes, refusals, free motion, halt, "
        "close. Exit 0 if every rule passes, 1 otherwise.",
        "a scenario TOML file with a [driver] table",
        "driver.host=10.0.0.5",
        "how closely free motion must follow eta + dt v (m, default 0.01)",
        "top commanded speed (m/s, default 0.05; at most half the driver's max_speed)",
        "seconds to wait for the driver to be healthy (default 5)",
    ):
        assert words in text, words


@pytest.mark.parametrize("option", ["--tolerance", "--speed", "--timeout"])
@pytest.mark.parametrize("value", ["0", "-1", "inf"])
def test_the_command_line_refuses_a_bad_number(
    option: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "lab.toml"
    path.write_text(_scenario().to_toml())
    args = _parse(str(path), option, value)
    assert args.func(args) == 1
    assert capsys.readouterr().err == (
        f"error: {option} must be a positive number, got {float(value)!r}\n"
    )
