"""The human's own links (server/humanlinks.py, through Simulation): what the participant is
shown and what the robots get, each delayed by exactly what ``[display]`` says."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import export, headless, links
from server.humanlinks import HumanLinks, Link, commands_active, display_active
from server.links import LinkSpec, Schedule
from server.operator import make_operator
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation
from tests.servers import FAST

DT = 0.01


def scenario(**display: Any) -> Scenario:
    return Scenario.parse({**FAST, "display": display})


def moving(k: int) -> tuple[float, float]:
    """A command that differs every tick, so that a delay of one tick shows."""
    return 0.3 * np.sin(0.05 * k), 0.2 * np.cos(0.031 * k) + 0.001 * k


def run(s: Scenario, ticks: int) -> tuple[Simulation, dict[str, np.ndarray]]:
    """Step ``ticks`` ticks with :func:`moving`; every tick's z, shown z, shown tick, row."""
    sim = Simulation(s)
    z, shown, shown_tick, rows = [], [], [], []
    for k in range(ticks):
        z.append(sim.z)
        shown.append(sim.shown_z)
        shown_tick.append(sim.shown_tick)
        rows.append(sim.step(moving(k)).row.copy())
    out = {
        "z": np.array(z),
        "shown": np.array(shown),
        "tick": np.array(shown_tick),
        "rows": np.array(rows),
    }
    return sim, out


def arrivals(s: Scenario, stream: str, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Each message's arrival offset from its own schedule (what the link must follow)."""
    spec = LinkSpec.for_display(s) if stream == "display" else LinkSpec.for_commands(s)
    sched = Schedule(spec, DT, links.seed(s, stream))  # type: ignore[arg-type]
    off = np.array([int(sched.emit(k)[0][0]) for k in range(ticks)])
    return off, np.arange(ticks)


def newest_arrived(off: np.ndarray, m: int, first: int) -> int | None:
    """By brute force: the newest send tick j >= first whose message arrived by tick m."""
    best = None
    for j in range(first, m + 1):
        if off[j] >= 1 and j + off[j] <= m:
            best = j
    return best


def test_without_human_links_nothing_changes_and_nothing_runs() -> None:
    s = scenario()
    assert not display_active(s.display) and not commands_active(s.display)
    sim, out = run(s, 40)
    assert sim.human is None and sim.layout == RowLayout(6)
    np.testing.assert_array_equal(out["shown"], out["z"])
    np.testing.assert_array_equal(out["tick"], np.arange(40))
    np.testing.assert_array_equal(out["rows"][:, sim.layout.u_h], [moving(k) for k in range(40)])
    assert sim.shown_tick == sim.k == 40
    np.testing.assert_array_equal(sim.shown_z, sim.z)


@pytest.mark.parametrize("delay", [0.01, 0.05, 0.104, 0.3])
def test_the_display_shows_the_frame_of_tick_k_from_tick_k_plus_d(delay: float) -> None:
    s = scenario(delay=delay)
    d = max(1, round(delay / DT))
    sim, out = run(s, 120)
    assert sim.human is not None and sim.human.commands is None
    k = np.arange(120)
    np.testing.assert_array_equal(out["tick"], np.maximum(0, k - d))
    np.testing.assert_array_equal(out["shown"], out["z"][np.maximum(0, k - d)])
    # the row records what was shown; the robots got the command at once
    rl = sim.layout
    assert rl == RowLayout(6, ("zshown",)) and rl.zshown is not None
    np.testing.assert_array_equal(out["rows"][:, rl.zshown], out["shown"])
    np.testing.assert_array_equal(out["rows"][:, rl.z], out["z"])
    np.testing.assert_array_equal(out["rows"][:, rl.u_h], [moving(k) for k in range(120)])


@pytest.mark.parametrize("delay", [0.01, 0.07, 0.25])
def test_the_robots_get_the_command_of_tick_k_from_tick_k_plus_d(delay: float) -> None:
    s = scenario(command_delay=delay)
    d = max(1, round(delay / DT))
    sim, out = run(s, 100)
    assert sim.human is not None and sim.human.display is None
    sent = np.array([moving(k) for k in range(100)])
    got = out["rows"][:, sim.layout.u_h]
    np.testing.assert_array_equal(got[:d], 0.0)  # zero until the first arrives
    np.testing.assert_array_equal(got[d:], sent[: 100 - d])
    # the row keeps the command as sent beside it (uhsent), exactly
    assert sim.layout.uhsent is not None
    np.testing.assert_array_equal(out["rows"][:, sim.layout.uhsent], sent)
    # the display is not delayed; the row carries zshown (a human link is set) = z
    np.testing.assert_array_equal(out["tick"], np.arange(100))
    assert sim.layout.zshown is not None
    np.testing.assert_array_equal(out["rows"][:, sim.layout.zshown], out["z"])


def test_w_is_measured_with_the_command_the_robots_got() -> None:
    sim, out = run(scenario(command_delay=0.05), 60)
    rows, rl = out["rows"], sim.layout
    zbar = rows[:, rl.z] - np.array(FAST["reference"]["position"])
    w = np.concatenate([[0.0], np.cumsum(DT * (zbar * rows[:, rl.u_h]).sum(axis=1))])
    np.testing.assert_allclose(rows[:, rl.W], w[:-1], rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "keys",
    [
        {"delay": 0.05, "loss": 0.4},
        {"delay": 0.05, "jitter": 0.04},
        {"delay": 0.02, "jitter": 0.05, "loss": 0.3},
        {"jitter": 0.03},
    ],
)
def test_the_display_shows_the_newest_sent_frame_arrived_held(keys: dict[str, float]) -> None:
    s = scenario(**keys)
    ticks = 400
    off, _ = arrivals(s, "display", ticks)
    _, out = run(s, ticks)
    for m in range(ticks):
        j = newest_arrived(off, m, first=1)
        want = 0 if j is None else j
        assert out["tick"][m] == want, m
    np.testing.assert_array_equal(out["shown"], out["z"][out["tick"]])
    # jitter never shows an older frame after a newer one
    assert (np.diff(out["tick"]) >= 0).all()
    held = int((np.diff(out["tick"]) == 0).sum())
    assert held > 0  # losses and reordering hold a frame, or this test shows nothing


def test_jitter_reorders_the_frames_so_that_the_hold_is_tested() -> None:
    s = scenario(delay=0.05, jitter=0.04)
    off, k = arrivals(s, "display", 400)
    arrive = k + off
    # some frame arrives before one sent earlier: the older one must be ignored then
    assert (np.diff(arrive) < 0).any()


def test_a_lost_frame_leaves_the_last_one_held() -> None:
    s = scenario(delay=0.03, loss=0.5)
    off, _ = arrivals(s, "display", 200)
    assert (off == links.LOST).sum() > 50
    _, out = run(s, 200)
    lost = [j for j in range(1, 197) if off[j] == links.LOST]
    for j in lost:
        # the tick frame j would have been shown: still an older frame
        assert out["tick"][j + 3] < j


@pytest.mark.parametrize(
    "keys", [{"command_loss": 0.4, "command_delay": 0.03}, {"command_jitter": 0.05}]
)
def test_the_robots_get_the_newest_sent_command_arrived_held(keys: dict[str, float]) -> None:
    s = scenario(**keys)
    ticks = 300
    off, _ = arrivals(s, "commands", ticks)
    sim, out = run(s, ticks)
    got = out["rows"][:, sim.layout.u_h]
    for m in range(ticks):
        j = newest_arrived(off, m, first=0)
        want = (0.0, 0.0) if j is None else moving(j)
        assert tuple(got[m]) == want, m


def test_display_and_command_links_draw_from_their_own_streams() -> None:
    both = scenario(delay=0.02, jitter=0.03, command_delay=0.02, command_jitter=0.03)
    off_d, _ = arrivals(both, "display", 300)
    off_c, _ = arrivals(both, "commands", 300)
    assert (off_d != off_c).any()
    sim, out = run(both, 300)
    for m in range(0, 300, 7):
        j = newest_arrived(off_d, m, first=1)
        assert out["tick"][m] == (0 if j is None else j)
        j = newest_arrived(off_c, m, first=0)
        want = (0.0, 0.0) if j is None else moving(j)
        assert tuple(out["rows"][m, sim.layout.u_h]) == want


def test_a_link_switched_on_live_starts_from_what_was_shown_and_what_the_robots_got() -> None:
    sim = Simulation(scenario())
    assert sim.human is None
    for k in range(20):
        sim.step(moving(k))
    z20 = sim.z
    sim.set_human_links(scenario(delay=0.05, command_delay=0.03))
    assert sim.human is not None and sim.shown_tick == 20
    np.testing.assert_array_equal(sim.shown_z, z20)
    got = []
    ticks = []
    for k in range(20, 40):
        ticks.append(sim.shown_tick)
        got.append(sim.step(moving(k)).u_h.copy())
    # frames 21.. arrive 5 ticks late: frame 20 is held until tick 26 shows frame 21
    assert ticks == [20] * 6 + list(range(21, 35))
    # commands 20.. arrive 3 ticks late; until then the robots keep the last they got
    np.testing.assert_array_equal(got[:3], [moving(19)] * 3)
    np.testing.assert_array_equal(got[3:], [moving(k) for k in range(20, 37)])


def test_a_live_change_keeps_the_messages_in_flight_and_switching_off_shows_z() -> None:
    sim = Simulation(scenario(delay=0.1))
    for k in range(30):
        sim.step(moving(k))
    assert sim.shown_tick == 20
    sim.set_human_links(scenario(delay=0.02))  # frames 21..30 still arrive 10 ticks late
    seen = []
    for k in range(30, 45):
        seen.append(sim.shown_tick)
        sim.step(moving(k))
    # frame 31 (sent after the change) arrives at 33, before frames 23..30: those are skipped
    assert seen[:3] == [20, 21, 22] and seen[3] == 31 and seen[4:] == list(range(32, 43))
    sim.set_human_links(scenario())
    assert sim.human is None and sim.shown_tick == sim.k
    np.testing.assert_array_equal(sim.shown_z, sim.z)


def test_a_live_change_of_the_command_link_keeps_the_commands_in_flight() -> None:
    sim = Simulation(scenario(command_delay=0.1))
    for k in range(30):
        sim.step(moving(k))
    sim.set_human_links(scenario(command_delay=0.03))  # commands 20..29 still 10 ticks late
    got = [tuple(sim.step(moving(k)).u_h) for k in range(30, 45)]
    # command 30 arrives at 33, before 23..29: the robots skip those
    assert got[:3] == [moving(20), moving(21), moving(22)]
    assert got[3:] == [moving(k) for k in range(30, 42)]
    sim.set_human_links(scenario())
    assert sim.human is None
    assert tuple(sim.step(moving(45)).u_h) == moving(45)  # at once again


def test_the_human_links_of_a_scenario_without_them_are_none() -> None:
    assert HumanLinks.of(scenario(), 0, np.zeros(2), np.zeros(2)) is None
    links_ = HumanLinks.of(scenario(command_loss=0.1), 0, np.zeros(2), np.zeros(2))
    assert links_ is not None and links_.display is None and links_.commands is not None


def test_a_link_counts_what_is_in_flight() -> None:
    s = scenario(delay=0.05)
    link = Link(Schedule(LinkSpec.for_display(s), DT, links.seed(s, "display")), 0, np.zeros(2))
    for k in range(1, 4):
        link.send(k, float(k), -float(k))
        link.receive(k)
    assert link.in_flight == 3 and link.tick == 0
    link.receive(7)
    assert link.in_flight == 1 and link.tick == 2
    np.testing.assert_array_equal(link.value, [2.0, -2.0])


def test_a_headless_run_shows_the_operator_the_delayed_z_and_records_it(tmp_path: Path) -> None:
    s = Scenario.parse({**FAST, "display": {"delay": 0.2}, "sim": {**FAST["sim"], "duration": 1}})
    result = headless.run_to(s, tmp_path)  # samples.csv written by the second process
    header, rows = export.read_samples(tmp_path / "samples.csv")
    rl = RowLayout.of_columns(header)
    assert rl == RowLayout(6, ("zshown",)) and rl.zshown is not None
    d = 20
    np.testing.assert_allclose(rows[d:, rl.zshown], rows[:-d, rl.z], rtol=0, atol=1e-11)
    np.testing.assert_allclose(rows[:d, rl.zshown], np.tile(rows[0, rl.z], (d, 1)), atol=1e-11)
    # the operator model acted on what it was shown, not on z
    op = make_operator(s)
    q_r = np.array(s.reference.position)
    want = [op.command(k * DT, result.rows[k, rl.zshown], q_r) for k in range(len(result.rows))]
    np.testing.assert_array_equal(result.rows[:, rl.u_h], want)


def test_a_live_simulation_carries_the_link_extras_and_its_sample_writes_them() -> None:
    sim = Simulation(scenario(), live=True)
    rl = sim.layout
    assert rl == RowLayout(6, ("D", "zshown", "uhsent"))
    assert rl.D is not None and rl.zshown is not None and rl.uhsent is not None
    assert sim.human is None  # the columns, not the links: none is set
    for k in range(10):
        row = sim.step(moving(k)).row
        assert row[rl.D] == 0.0  # no link layer on the channel: nothing removed
        np.testing.assert_array_equal(row[rl.zshown], row[rl.z])
        assert tuple(row[rl.uhsent]) == tuple(row[rl.u_h]) == moving(k)  # no command link
    peek = sim.sample((0.25, -0.5)).row
    assert peek[rl.D] == 0.0
    np.testing.assert_array_equal(peek[rl.zshown], sim.z)
    assert tuple(peek[rl.uhsent]) == (0.25, -0.5)


def test_the_second_link_switched_on_starts_from_what_was_shown_and_got() -> None:
    sim = Simulation(scenario(command_delay=0.02))
    for k in range(10):
        sim.step(moving(k))
    z10 = sim.z
    sim.set_human_links(scenario(command_delay=0.02, delay=0.05))
    assert sim.shown_tick == 10
    np.testing.assert_array_equal(sim.shown_z, z10)
    other = Simulation(scenario(delay=0.05))
    for k in range(10):
        other.step(moving(k))
    other.set_human_links(scenario(delay=0.05, command_delay=0.02))
    got = [tuple(other.step(moving(k)).u_h) for k in range(10, 14)]
    assert got == [moving(9), moving(9), moving(10), moving(11)]
    assert other.human is not None and other.human.commands is not None
    assert other.human.commands.value.shape == (2,)


def test_the_command_link_holds_a_pair() -> None:
    sim = Simulation(scenario(command_delay=0.02))
    assert sim.human is not None and sim.human.commands is not None
    assert sim.human.commands.value.shape == (2,)
    sim.step(moving(0))
    assert sim.human.commands.value.shape == (2,)
