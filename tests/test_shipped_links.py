"""What the shipped link scenarios (lossy-link, varying-delay) say they show, checked at
short kinematic durations (docs/links.md has the full 300 s measurements; the margins here
are a factor of 5 or more below what was measured at these durations)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import headless, scenario
from server.headless import RunResult

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

#: S[k] - S[0] <= W[k] + TOL for the passive policies (the issue's tolerance).
TOL = 1e-3
#: What the observer and controller must keep every edge's observed energy above.
OBSERVED = -1e-9
#: lossy-link: the excess under hold first passes 1e-3 at 33.4 s (measured), 0.048 at 40 s.
LOSSY_S = 40.0
#: varying-delay: the first step up is at 10 s; the silence it makes ends at 11.5 s.
VARYING_S = 12.0


def _run(name: str, duration: float, *sets: str) -> RunResult:
    s = scenario.load(SCENARIOS / f"{name}.toml", ["sim.plant=kinematic", *sets])
    return headless.run(s, duration=duration)


def _excess(result: RunResult) -> np.ndarray:
    """S[k] - S[0] - W[k] per tick, from the rows' last three columns."""
    rows = result.rows
    s = rows[:, -3] + rows[:, -2]
    excess: np.ndarray = s - s[0] - rows[:, -1]
    return excess


def _observer_minima(result: RunResult) -> list[float]:
    links: dict[str, Any] = result.summary["links"]
    return [w for e in links["edges"] for w in e["observer_min"]]


def _actions(result: RunResult) -> int:
    return sum(sum(e["actions"]) for e in result.summary["links"]["edges"])


def test_the_shipped_link_scenarios_set_what_their_names_say() -> None:
    lossy = scenario.load(SCENARIOS / "lossy-link.toml")
    assert (lossy.graph.a, lossy.graph.b) == (2.0, 1.0)
    assert (lossy.channel.kind, lossy.channel.delay) == ("scattering", 0.5)
    assert (lossy.channel.loss, lossy.channel.policy) == (0.2, "hold")
    assert lossy.channel.loss_burst == 10.0  # the issue's 3 does not break S - S0 <= W
    varying = scenario.load(SCENARIOS / "varying-delay.toml")
    assert varying.channel.delay_model == "steps"
    assert varying.channel.delay_steps is not None
    delays = {row[1] for row in varying.channel.delay_steps}
    assert delays == {0.1, 1.5}
    assert (varying.channel.policy, varying.channel.scaling) == ("hold", False)


def test_lossy_link_under_hold_breaks_the_balance_and_every_observer() -> None:
    r = _run("lossy-link", LOSSY_S)
    assert r.summary["links"]["dissipated"] < 0  # measured -0.093: the links created energy
    assert _excess(r).max() > 0.01  # measured 0.048
    assert r.summary["metrics"]["passivity_excess"] == pytest.approx(_excess(r).max())
    assert max(_observer_minima(r)) < -0.02  # every edge, both ways: measured <= -0.128


@pytest.mark.parametrize("policy", ["zero", "passive-hold"])
def test_lossy_link_under_a_passive_policy_keeps_the_balance_and_arrives(policy: str) -> None:
    r = _run("lossy-link", LOSSY_S, f"channel.policy={policy}")
    assert _excess(r).max() <= TOL
    assert min(_observer_minima(r)) >= OBSERVED
    assert r.summary["links"]["dissipated"] > 0  # the lost waves' energy, measured 5.87
    arrival = r.summary["metrics"]["arrival_time"]
    assert arrival is not None and arrival < LOSSY_S  # measured 18.0 s


def test_lossy_link_hold_under_tdpa_keeps_every_observer_and_the_balance() -> None:
    r = _run("lossy-link", LOSSY_S, "channel.tdpa=true")
    assert min(_observer_minima(r)) >= OBSERVED
    assert _actions(r) > 0  # measured 336: the controller damps what hold would create
    assert _excess(r).max() <= TOL


def test_the_issues_bursts_of_3_drive_hold_observers_negative() -> None:
    r = _run("lossy-link", LOSSY_S, "channel.loss_burst=3")
    assert min(_observer_minima(r)) < -0.02  # measured -0.121 over 300 s


def test_varying_delay_without_scaling_under_hold_is_not_passive() -> None:
    r = _run("varying-delay", VARYING_S)
    assert _excess(r).max() > 1.0  # measured 5.88 at 11.5 s, the end of the first silence
    assert r.summary["links"]["dissipated"] < 0
    assert max(_observer_minima(r)) < -0.05  # measured <= -0.41 on every lane


@pytest.mark.parametrize(
    "sets",
    [
        ("channel.scaling=true",),
        ("channel.policy=zero",),
        ("channel.policy=passive-hold",),
        ("channel.policy=passive-hold", "channel.scaling=true"),
        ("channel.tdpa=true",),
    ],
    ids=lambda sets: ",".join(sets),
)
def test_varying_delay_stays_passive_with_scaling_a_passive_policy_or_tdpa(
    sets: tuple[str, ...],
) -> None:
    r = _run("varying-delay", VARYING_S, *sets)
    assert _excess(r).max() <= TOL
    assert min(_observer_minima(r)) >= OBSERVED


def test_varying_delay_tdpa_acts_through_each_silence() -> None:
    r = _run("varying-delay", VARYING_S, "channel.tdpa=true")
    # The first silence is 1.4 s = 140 ticks on each of the 12 lanes: measured 140 each.
    lanes = [a for e in r.summary["links"]["edges"] for a in e["actions"]]
    assert len(lanes) == 12 and min(lanes) > 0
