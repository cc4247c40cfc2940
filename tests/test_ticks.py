"""What a runner tells of its ticks (server/ticks.py): the lateness quantiles at the upper
edge of their bin, the timing as the API shows it, the links between two ticks, and the same
names where they were before (server.runner)."""

from __future__ import annotations

import dataclasses

import pytest

import server.runner as runner_module
from server import ticks
from server.scenario import Scenario
from server.simulation import Simulation
from tests.servers import FAST


def test_the_runner_module_gives_the_same_names() -> None:
    for name in ("LATENESS_BIN", "LATENESS_BINS", "Latest", "LinkSnapshot", "Timing"):
        assert getattr(runner_module, name) is getattr(ticks, name)
    assert runner_module.raise_priority is ticks.raise_priority
    assert runner_module._percentile is ticks.lateness_quantile
    assert (ticks.LATENESS_BIN, ticks.LATENESS_BINS) == (10e-6, 10_000)


def test_lateness_quantiles_are_the_upper_edges_of_their_bins() -> None:
    bin_ = ticks.LATENESS_BIN
    hist = [0] * ticks.LATENESS_BINS
    assert ticks.lateness_quantile(hist, 0, 0.99) == 0.0
    hist[2], hist[9] = 99, 1  # 100 ticks
    assert ticks.lateness_quantile(hist, 100, 0.50) == pytest.approx(3 * bin_)
    assert ticks.lateness_quantile(hist, 100, 0.99) == pytest.approx(3 * bin_)
    assert ticks.lateness_quantile(hist, 100, 1.0) == pytest.approx(10 * bin_)


def test_the_timing_as_the_api_shows_it() -> None:
    timing = ticks.Timing(10, 1, 2, 0.001, 0.002, 0.003, "nice", 0.25, 8)
    assert timing.as_dict() == {
        "ticks": 10,
        "overruns": 1,
        "resyncs": 2,
        "lateness_p50": 0.001,
        "lateness_p99": 0.002,
        "lateness_max": 0.003,
        "priority": "nice",
        "stale_share": 0.25,
        "human_ticks": 8,
    }
    bare = ticks.Timing(0, 0, 0, 0.0, 0.0, 0.0, "normal")
    assert (bare.stale_share, bare.human_ticks) == (0.0, 0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        bare.ticks = 1  # type: ignore[misc]


def test_a_link_snapshot_is_the_channels_between_two_ticks() -> None:
    s = Scenario.parse(FAST)
    sim = Simulation(s, live=True)
    snap = ticks.LinkSnapshot.of(sim)
    assert snap.active == sim.channel.links_active
    assert snap.dissipated == sim.channel.dissipated and snap.m == float(sim.network.m)
    latest = ticks.Latest(3, sim.sample().row.copy(), 7)
    assert (latest.k, latest.seq, latest.shown) == (3, 7, None)
