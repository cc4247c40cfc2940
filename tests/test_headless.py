"""Headless runs (server/headless.py) in process: what ``hrn run`` computes and writes, and
how a run on robots holds its time while they are stopped (a session of our own stands in
for the robots: it steps the kinematic plant and says when a tick did not reach them)."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import export, headless
from server.operator import make_operator, with_operator
from server.plant import KinematicPlant
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation
from tests.servers import FAST


def fast(**sim: Any) -> Scenario:
    return Scenario.parse({**FAST, "sim": {**FAST["sim"], **sim}})


def test_a_run_has_a_row_per_tick_handed_to_its_sink_in_chunks() -> None:
    s = fast()
    chunks: list[np.ndarray] = []
    ticks = headless.CHUNK + 10
    result = headless.run(
        s, duration=ticks * s.sim.dt, sink=lambda rows: chunks.append(rows.copy())
    )
    assert result.rows.shape == (ticks, RowLayout(6).width)
    assert [len(c) for c in chunks] == [headless.CHUNK, 10]
    np.testing.assert_array_equal(np.concatenate(chunks), result.rows)
    np.testing.assert_allclose(result.rows[:, 0], np.arange(ticks) * s.sim.dt, atol=1e-9)
    assert result.summary["ticks"] == ticks
    assert result.summary["metrics"]["samples"] == ticks


def test_a_run_lasts_the_scenarios_duration_with_its_operator_by_default() -> None:
    s = fast(duration=0.5)
    default = headless.run(s)
    assert len(default.rows) == 50 and default.summary["ticks"] == 50
    same = headless.run(s, operator=make_operator(s))
    np.testing.assert_array_equal(default.rows, same.rows)
    other = headless.run(s, operator=make_operator(with_operator(s, "proportional:gain=1.0")))
    assert not np.array_equal(default.rows[:, 3:5], other.rows[:, 3:5])  # u_h differs


def test_the_summary_is_the_scenario_the_operator_and_the_measures() -> None:
    s = fast(duration=0.3)
    summary = headless.run(s).summary
    assert set(summary) == {"scenario", "operator", "dt", "ticks", "metrics"}
    assert summary["scenario"] == s.resolved().model_dump(mode="json")
    assert summary["operator"] == s.operator.model_dump(mode="json", exclude_none=True)
    assert summary["dt"] == 0.01 and summary["ticks"] == 30
    metrics = summary["metrics"]
    assert metrics["s0"] == Simulation(s).s0
    assert metrics["contacts"] == Simulation(s).contacts().as_dict()
    assert metrics["samples"] == 30


def test_write_gives_the_csv_and_the_json_of_a_run(tmp_path: Path) -> None:
    # More rows than one slice of the CSV (16384): the file is the same as one write.
    rows = np.random.default_rng(3).normal(size=(16390, RowLayout(1).width))
    result = headless.RunResult(rows, {"ticks": 16390, "x": [1.5]})
    out = tmp_path / "a" / "b"
    headless.write(result, out)
    export.write_samples(tmp_path / "whole.csv", [rows], 1)
    assert (out / "samples.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()
    text = (out / "summary.json").read_text(encoding="utf-8")
    assert text == export.summary_json(result.summary)
    headless.write(result, tmp_path / "c", samples=False)
    assert not (tmp_path / "c" / "samples.csv").exists()
    assert json.loads((tmp_path / "c" / "summary.json").read_text()) == result.summary


def test_progress_goes_to_stderr_when_it_is_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    monkeypatch.setattr(headless.sys, "stderr", tty)
    assert headless.progress_stream() is tty


def test_a_bar_draws_after_a_second_and_ends_its_line(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [10.0]
    monkeypatch.setattr(headless.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    bar = headless._Bar(out, 200)
    now[0] = 10.999
    bar.update(20)
    bar.close()
    assert out.getvalue() == ""  # under a second: nothing drawn, no newline either
    now[0] = 14.0
    bar.update(50)
    assert out.getvalue() == "\r[#######.......................]  25.0%    4.0s,  12.0s left"
    bar.update(200)
    assert out.getvalue().endswith("\r[##############################] 100.0%    4.0s,   0.0s left")
    bar.close()
    assert out.getvalue().endswith("left\n")
    zero = io.StringIO()
    empty = headless._Bar(zero, 0)  # a run of no ticks: no division by zero
    now[0] = 20.0
    empty.update(0)
    assert "  0.0%" in zero.getvalue() and "0.0s left" in zero.getvalue()


def test_a_run_draws_its_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = iter(np.arange(0.0, 100.0, 1.5))
    monkeypatch.setattr(headless.time, "monotonic", lambda: float(next(clock)))
    out = io.StringIO()
    headless.run(fast(duration=0.2), progress=out)
    assert out.getvalue().endswith("100.0%    1.5s,   0.0s left\n")


# -- on robots -------------------------------------------------------------------------------


@dataclass
class Healthy:
    ok: bool
    reason: str = ""


@dataclass
class Robots:
    """A RobotSession's face: the kinematic plant as the robots; ``stops``: the ticks
    (1-based) whose command did not reach them; ``sick``: how many health checks fail."""

    scenario: Scenario
    stops: set[int] = field(default_factory=set)
    sick: int = 0
    description: str = "test robots at nowhere"
    calls: list[str] = field(default_factory=list)
    plant: KinematicPlant = field(init=False)
    ticks: int = 0

    def __post_init__(self) -> None:
        sim = Simulation(self.scenario)
        assert isinstance(sim.plant, KinematicPlant)
        self.plant = sim.plant

    def tick_check(self) -> str | None:
        self.ticks += 1
        return "link lost: test" if self.ticks in self.stops else None

    def halt(self) -> None:
        self.calls.append(f"halt {self.ticks}")

    def health(self) -> Healthy:
        self.calls.append("health")
        self.sick -= 1
        return Healthy(self.sick < 0, "sick")

    def close(self) -> None:
        self.calls.append("close")


def on_robots(
    monkeypatch: pytest.MonkeyPatch, robots: Robots, **kw: Any
) -> tuple[headless.RunResult, str]:
    opened: list[tuple[Scenario, float | None]] = []

    def open_(scenario: Scenario, timeout: float | None = None) -> Robots:
        opened.append((scenario, timeout))
        return robots

    monkeypatch.setattr(headless.RobotSession, "open", open_)
    log = io.StringIO()
    result = headless.run_on_robots(robots.scenario, log=log, timeout=2.5, **kw)
    assert opened == [(robots.scenario, 2.5)]
    return result, log.getvalue()


def test_a_run_on_robots_is_the_simulations_run_in_real_time(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = fast(duration=0.1)
    chunks: list[np.ndarray] = []
    robots = Robots(s)
    result, log = on_robots(monkeypatch, robots, sink=lambda r: chunks.append(r.copy()))
    sim = headless.run(s)
    np.testing.assert_array_equal(result.rows, sim.rows)
    assert result.summary == sim.summary
    np.testing.assert_array_equal(np.concatenate(chunks), sim.rows)
    assert robots.calls == ["close"]
    assert log.splitlines() == [
        "hrn run: test robots at nowhere: ready; running 10 ticks in real time",
        "hrn run: test robots at nowhere: robots zeroed, link closed",
    ]


def test_a_run_on_robots_holds_its_time_while_they_are_stopped(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    s = fast(duration=0.1)
    robots = Robots(s, stops={4}, sick=2)
    result, log = on_robots(monkeypatch, robots, duration=0.08)
    assert len(result.rows) == 8  # every tick, none skipped while stopped
    np.testing.assert_array_equal(result.rows, headless.run(s, duration=0.08).rows)
    # Halted after tick 4, then healthy checks for ROBOT_SETTLE s before going on.
    assert robots.calls[0] == "halt 4" and robots.calls[-1] == "close"
    checks = robots.calls[1:-1]
    assert set(checks) == {"health"}
    assert len(checks) >= 2 + headless.ROBOT_SETTLE / headless.ROBOT_POLL * 0.5
    assert log.splitlines()[1:3] == [
        "hrn run: t = 0.04 s: robots stopped: link lost: test; waiting for the driver",
        "hrn run: t = 0.04 s: driver healthy again: going on",
    ]


def test_a_run_on_robots_waits_for_health_to_last(monkeypatch: pytest.MonkeyPatch) -> None:
    # Healthy, sick, then healthy: the settling time starts again after each sick check.
    answers = iter([True, False] + [True] * 1000)
    times: list[float] = []

    class Flaky:
        def health(self) -> Healthy:
            times.append(headless.time.monotonic())
            return Healthy(next(answers))

    headless._wait_healthy(Flaky())  # type: ignore[arg-type]
    assert times[-1] - times[2] >= headless.ROBOT_SETTLE
    assert times[-1] - times[2] < headless.ROBOT_SETTLE + 10 * headless.ROBOT_POLL


def test_the_robots_are_released_when_a_run_on_them_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    s = fast(duration=0.1)
    robots = Robots(s)

    def broken(t: float, z: Any, q_r: Any) -> tuple[float, float]:
        raise RuntimeError("operator broke")

    class Broken:
        command = staticmethod(broken)

    with pytest.raises(RuntimeError, match="operator broke"):
        on_robots(monkeypatch, robots, operator=Broken())
    assert robots.calls == ["close"]


class Clocked:
    """An operator whose command is a function of the time it is given: u_h = (0.01 t, 0)."""

    def command(self, t: float, z: Any, q_r: Any) -> tuple[float, float]:
        return 0.01 * t, 0.0


def test_the_operator_is_asked_at_each_ticks_time(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(headless, "CHUNK", 3)  # several chunks in a few ticks
    s = fast(duration=0.1)
    result = headless.run(s, operator=Clocked())
    np.testing.assert_allclose(result.rows[:, 3], 0.01 * result.rows[:, 0], rtol=0, atol=1e-15)
    assert result.rows[-1, 3] == pytest.approx(0.01 * 0.09)
    robots = Robots(s)
    on, _ = on_robots(monkeypatch, robots, operator=Clocked())
    np.testing.assert_array_equal(on.rows, result.rows)
    assert on.summary == result.summary


def test_a_run_on_robots_moves_the_robots(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(headless, "CHUNK", 4)
    s = fast(duration=0.1)
    robots = Robots(s)
    start = robots.plant.poses()
    result, _ = on_robots(monkeypatch, robots)
    # The robots' own plant was stepped: its bodies are where an 11th sample would see them.
    moved = robots.plant.poses()
    assert not np.array_equal(moved, start)
    one_more = headless.run(s, duration=0.11).rows[-1]
    offsets = np.array(s.offset_list())
    np.testing.assert_allclose(moved, RowLayout(6).positions(one_more) + offsets, atol=1e-12)
    np.testing.assert_array_equal(result.rows, headless.run(s).rows)
    assert robots.ticks == 10


class Flushed(io.StringIO):
    def __init__(self) -> None:
        super().__init__()
        self.flushes = 0

    def flush(self) -> None:
        self.flushes += 1
        super().flush()


def test_each_line_of_a_run_on_robots_is_flushed(monkeypatch: pytest.MonkeyPatch) -> None:
    robots = Robots(fast(duration=0.02))
    monkeypatch.setattr(headless.RobotSession, "open", lambda scenario, timeout=None: robots)
    log = Flushed()
    headless.run_on_robots(robots.scenario, log=log)
    assert log.getvalue().count("\n") == 2 and log.flushes >= 2


def test_progress_is_none_when_stderr_is_not_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(headless.sys, "stderr", io.StringIO())
    assert headless.progress_stream() is None


def test_a_run_without_progress_draws_nothing_however_long(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = iter(np.arange(0.0, 1000.0, 5.0))
    monkeypatch.setattr(headless.time, "monotonic", lambda: float(next(clock)))
    assert len(headless.run(fast(duration=0.05)).rows) == 5


def test_a_bar_of_one_tick_and_a_bar_at_exactly_one_second(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    now = [0.0]
    monkeypatch.setattr(headless.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    bar = headless._Bar(out, 1)
    now[0] = 1.0  # a second exactly: drawn
    bar.update(1)
    assert "100.0%" in out.getvalue()


def test_run_to_writes_what_write_writes_on_the_robots_or_not(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """hrn run: samples.csv from a second process as the run goes, then summary.json, into
    a folder that may exist; on the robots unless told not to; for the duration asked."""
    table = {"kind": "rosbridge", "mode": "closed", "url": "ws://127.0.0.1:9"}
    s = Scenario.parse({**FAST, "sim": {**FAST["sim"], "duration": 0.5}, "driver": table})
    robots = Robots(s)
    opened: list[Scenario] = []

    def open_(scenario: Scenario, timeout: float | None = None) -> Robots:
        opened.append(scenario)
        return robots

    monkeypatch.setattr(headless.RobotSession, "open", open_)
    log = io.StringIO()
    on = headless.run_to(s, tmp_path / "robots" / "out", duration=0.03, log=log)
    assert robots.calls == ["close"] and "3 ticks in real time" in log.getvalue()
    assert len(on.rows) == 3 and opened == [s]
    robots.calls.clear()
    out = tmp_path / "sim"
    out.mkdir()
    clock = iter(np.arange(0.0, 1000.0, 1.5))
    monkeypatch.setattr(headless.time, "monotonic", lambda: float(next(clock)))
    bar = io.StringIO()
    sim = headless.run_to(s, out, duration=0.03, progress=bar, robots=False, log=log)
    assert robots.calls == [] and "100.0%" in bar.getvalue()
    headless.write(headless.run(s, duration=0.03), tmp_path / "ref")
    for name in ("samples.csv", "summary.json"):
        expected = (tmp_path / "ref" / name).read_bytes()
        assert (out / name).read_bytes() == expected, name
        assert (tmp_path / "robots" / "out" / name).read_bytes() == expected, name
    assert len(sim.rows) == 3


@pytest.mark.parametrize("model", ["proportional", "precision"])
def test_a_headless_operator_aims_at_q_r_of_each_tick_through_its_reaction_delay(
    model: str,
) -> None:
    """On a steps reference the rows' u_h is the model's law on the rows' own qr and z,
    d = reaction_delay / h ticks old: the model saw q_r(t), not the starting position."""
    from server.scenario import load
    from server.transfer import respond, transfer

    path = Path(__file__).resolve().parent.parent / "scenarios" / "identify-operator.toml"
    s = load(path, ['sim.plant="kinematic"', "sim.duration=40"])
    s = with_operator(s, f"{model}:gain=0.8,vmax=50,reaction_delay=0.3,lag=0.2")
    result = headless.run(s)
    rl = result.layout
    assert rl is not None and rl.qr is not None
    rows = result.rows
    e = rows[:, rl.qr] - rows[:, rl.z]
    assert np.ptp(rows[:, rl.qr], axis=0).max() > 0.2  # the reference did jump
    want = respond(transfer(model, s.sim.dt, 0.8, 0.3, 0.2), e)
    np.testing.assert_allclose(rows[:, rl.u_h], want, rtol=0, atol=1e-12)
