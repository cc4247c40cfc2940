"""Link schedules (server/links.py): each model's statistics over long runs, exact replay of
steps and traces, reproducibility and independence of the draws, and the human links."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from server import links
from server.links import CHUNK, JITTER_SPAN, LOST, UNSENT, LinkSpec, Schedule
from server.scenario import Scenario

DT = 0.01


def scenario(channel: dict[str, Any] | None = None, **tables: Any) -> Scenario:
    data: dict[str, Any] = {"sim": {"plant": "kinematic", "dt": DT, "seed": 7}}
    if channel is not None:
        data["channel"] = channel
    data.update(tables)
    return Scenario.parse(data)


def schedule(s: Scenario, start: int = 0, stream: links.Stream = "channel") -> Schedule:
    spec = {
        "channel": LinkSpec.for_channel,
        "display": LinkSpec.for_display,
        "commands": LinkSpec.for_commands,
    }[stream](s)
    return Schedule(spec, s.sim.dt, links.seed(s, stream), start=start)


def run(s: Scenario, ticks: int, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and within-tick times of ticks start .. start + ticks - 1, shape (ticks, L)."""
    sch = schedule(s, start)
    d, w = zip(*(sch.emit(k) for k in range(start, start + ticks)), strict=True)
    return np.array(d), np.array(w)


# -- what switches the layer on ----------------------------------------------------------


@pytest.mark.parametrize(
    "channel",
    [
        {"delay_model": "uniform", "delay_min": 0.1, "delay_max": 0.2},
        {"jitter": 0.01},
        {"loss": 0.1},
        {"send_every": 2},
        {"scaling": True},
        {"tdpa": True},
        {"loss": [0.0, 0.0, 0.0, 0.0, 0.0, 0.1]},
    ],
)
def test_each_key_that_activates_the_link_layer(channel: dict[str, Any]) -> None:
    assert links.active(scenario(channel).channel)


@pytest.mark.parametrize(
    "channel",
    [
        {},
        {"policy": "hold"},
        {"loss_burst": 3.0},
        {"delay_min": 0.1, "delay_max": 0.2, "delay_period": 2.0},
        {"delay_steps": [[0.0, 0.1]]},
    ],
)
def test_todays_scenarios_and_policy_alone_leave_it_off(channel: dict[str, Any]) -> None:
    assert not links.active(scenario(channel).channel)


def test_human_links_are_active_when_any_key_is_not_zero() -> None:
    assert not links.human_active(scenario().display)
    for key in ("delay", "jitter", "loss", "command_delay", "command_jitter", "command_loss"):
        assert links.human_active(scenario(display={key: 0.1}).display), key


def test_seeds_are_one_stream_each_of_the_scenarios_seed() -> None:
    s = scenario()
    got = {name: links.seed(s, name).entropy for name in ("channel", "display", "commands")}
    assert got == {name: [7, links.STREAMS[name]] for name in got}
    assert len(set(links.STREAMS.values())) == 3


# -- the spec ------------------------------------------------------------------------------


def test_a_channel_has_one_lane_per_half_edge_in_the_order_of_the_half_edges() -> None:
    s = scenario({"delay": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], "loss": 0.1})
    spec = LinkSpec.for_channel(s)
    assert spec.lanes == 12
    assert spec.delay.tolist() == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6] * 2
    assert spec.max_ticks == 60


def test_max_ticks_counts_the_largest_delay_and_the_jitters_span() -> None:
    s = scenario(
        {
            "delay_model": ["uniform", "constant", "steps", "constant", "constant", "trace"],
            "delay": 0.2,
            "delay_min": 0.1,
            "delay_max": 0.7,
            "delay_steps": [[1.0, 0.9]],
            "trace": [[0.0, 0.3], [2.0, 0.4]],
            "jitter": [0.0, 0.0, 0.0, 0.0, 0.0, 0.2],
        }
    )
    spec = LinkSpec.for_channel(s)
    assert spec.longest.tolist() == [0.7, 0.2, 0.9, 0.2, 0.2, 0.4] * 2
    assert spec.max_ticks == round((0.4 + JITTER_SPAN * 0.2) / DT) == 120
    offsets, _ = run(s, 3 * CHUNK)
    assert offsets.max() <= spec.max_ticks
    assert LinkSpec.for_channel(scenario({"delay": 0.0, "loss": 0.1})).max_ticks == 1


def test_human_links_have_one_lane_each() -> None:
    s = scenario(display={"delay": 0.2, "command_delay": 0.05, "command_loss": 0.5})
    frames, commands = LinkSpec.for_display(s), LinkSpec.for_commands(s)
    assert (frames.lanes, commands.lanes) == (1, 1)
    assert (frames.max_ticks, commands.max_ticks) == (20, 5)
    d = np.array([schedule(s, stream="display").emit(k)[0][0] for k in range(1000)])
    assert (d == 20).all()
    c = np.array([schedule(s, stream="commands").emit(k)[0][0] for k in range(20_000)])
    assert set(np.unique(c)) == {LOST, 5}
    assert abs((c == LOST).mean() - 0.5) < 0.02


def test_a_schedule_refuses_another_tick_period_and_negative_ticks() -> None:
    spec = LinkSpec.for_channel(scenario({"loss": 0.1}))
    seed = np.random.SeedSequence(1)
    with pytest.raises(
        ValueError, match=re.escape("dt: expected the spec's tick period 0.01, got 0.02")
    ):
        Schedule(spec, 0.02, seed)
    with pytest.raises(ValueError, match="start: expected a tick >= 0, got -1"):
        Schedule(spec, DT, seed, start=-1)
    with pytest.raises(ValueError, match="k: expected a tick >= 0, got -3"):
        Schedule(spec, DT, seed).emit(-3)


# -- reproducibility -----------------------------------------------------------------------

BUSY = {
    "delay_model": ["uniform", "random-walk", "steps", "trace", "constant", "uniform"],
    "delay": 0.3,
    "delay_min": 0.1,
    "delay_max": 0.6,
    "delay_period": 0.37,
    "delay_steps": [[0.0, 0.2], [5.0, 0.5], [20.0, 0.1]],
    "trace": [[1.0, 0.25], [13.3, 0.45]],
    "jitter": 0.03,
    "loss": 0.2,
    "loss_burst": [1.0, 3.0, 1.0, 7.5, 3.0, 1.5],
    "send_every": [1, 1, 3, 1, 2, 1],
}


def test_the_same_seed_gives_the_same_schedule_and_another_seed_another() -> None:
    s = scenario(BUSY)
    a, wa = run(s, 2 * CHUNK + 5)
    b, wb = run(s, 2 * CHUNK + 5)
    assert np.array_equal(a, b) and np.array_equal(wa, wb)
    other = Scenario.parse({**s.model_dump(), "sim": {**s.sim.model_dump(), "seed": 8}})
    c, _ = run(other, 2 * CHUNK + 5)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("start", [1, CHUNK - 1, CHUNK, 3 * CHUNK + 17, 40 * CHUNK + 3])
def test_a_schedule_from_any_tick_gives_what_one_from_zero_gives(start: int) -> None:
    s = scenario(BUSY)
    ticks = 2 * CHUNK
    whole, within = run(s, start + ticks)
    late, late_within = run(s, ticks, start=start)
    assert np.array_equal(whole[start:], late)
    assert np.array_equal(within[start:], late_within)


def test_any_call_pattern_gives_the_same_answers() -> None:
    s = scenario(BUSY)
    whole, _ = run(s, 6 * CHUNK)
    sch = schedule(s)
    rng = np.random.default_rng(3)
    for k in rng.integers(0, 6 * CHUNK, 300):
        assert np.array_equal(sch.emit(int(k))[0], whole[k]), k


def test_emit_gives_read_only_views() -> None:
    d, w = schedule(scenario(BUSY)).emit(0)
    with pytest.raises(ValueError):
        d[0] = 3
    with pytest.raises(ValueError):
        w[0] = 0.0


# -- send_every ----------------------------------------------------------------------------


def test_send_every_sends_exactly_on_its_ticks_and_unsent_beats_lost() -> None:
    s = scenario({"send_every": [1, 2, 3, 7, 1000, 1], "loss": 0.5, "delay": 0.2})
    offsets, _ = run(s, 3 * CHUNK)
    ks = np.arange(3 * CHUNK)[:, None]
    every = np.array([1, 2, 3, 7, 1000, 1] * 2)
    assert np.array_equal(offsets == UNSENT, ks % every != 0)
    assert set(np.unique(offsets[ks % every == 0])) == {LOST, 20}
