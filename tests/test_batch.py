"""BatchSimulation against K single Simulations (docs/model.md, "A batch of variants").

Randomized batches (hypothesis): each variant its own kind, delays per edge, history,
gains, sigma, initial state, offsets, speed cap, accessible set and seed, and one family
per batch (the batch key fixes the row layout): a fixed reference, a moving one of each
motion, the channel's link layer, the human links. Every row, state, z, shown z and q_r of
every tick is compared with the single simulation's to 1e-12 (rtol and atol), over more
ticks than the longest delay.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from server.batch import BatchRefused, BatchSimulation, batch_key, refusal
from server.problems import ScenarioError
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation

SOME = settings(max_examples=15, deadline=None, derandomize=True, database=None)
FAMILIES = ("fixed", "steps", "multisine", "path", "links", "display", "commands")
DT = 0.01


def close(got: Any, want: Any, msg: str = "") -> None:
    """Equal to 1e-12, relative and absolute (the batch's contract)."""
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=msg)


def scenario(**over: Any) -> Scenario:
    data: dict[str, Any] = {"sim": {"plant": "kinematic"}}
    data.update(over)
    return Scenario.parse(data)


def compare(scenarios: list[Scenario], ticks: int, seed: int = 0, scale: float = 0.05) -> None:
    """Step the batch and the single simulations side by side; every number to 1e-12."""
    batch = BatchSimulation(scenarios)
    sims = [Simulation(s) for s in scenarios]
    assert batch.layout == sims[0].layout
    close(batch.s0, [s.s0 for s in sims])
    rng = np.random.default_rng(seed)
    out = batch.layout.empty(batch.K)
    for k in range(ticks):
        for i, sim in enumerate(sims):
            close(batch.shown[i], sim.shown_view)
            close(batch.qr[i], sim.qr_view)
        u = rng.normal(0.0, scale, (batch.K, 2))
        rows = batch.step(u, out)
        assert rows is out and batch.k == k + 1
        for i, sim in enumerate(sims):
            close(rows[i], sim.step(u[i]).row, f"tick {k}")
            close(batch.state[i], sim.state)
            close(batch.z[i], sim.z_view)
    summaries = batch.link_summaries()
    for got, sim in zip(summaries, sims, strict=True):
        want = sim.link_summary()
        assert (got is None) == (want is None)
        if got is not None and want is not None:
            assert got["dissipated"] == pytest.approx(want["dissipated"], rel=1e-12, abs=1e-12)
            for a, b in zip(got["edges"], want["edges"], strict=True):
                assert {k: v for k, v in a.items() if k != "observer_min"} == {
                    k: v for k, v in b.items() if k != "observer_min"
                }
                close(a["observer_min"], b["observer_min"])
    assert batch.contacts() == [s.contacts().as_dict() for s in sims]


# -- the variants ----------------------------------------------------------------------------


@st.composite
def variant(draw: st.DrawFn, n: int, family: str) -> dict[str, Any]:
    """One variant's scenario document: n robots on the ring, of one family."""
    e = n if n > 2 else n - 1
    linked = family == "links"
    kind = draw(st.sampled_from(["delayed", "scattering"] if linked else KINDS))
    per_edge = draw(st.booleans())
    ticks = [draw(st.integers(0, 6)) for _ in range(e)] if per_edge else draw(st.integers(0, 6))
    delay: Any = 0 if kind == "direct" else _seconds(ticks)
    gain = st.floats(0.05, 3.0)
    ch: dict[str, Any] = {
        "kind": kind,
        "delay": delay,
        "sigma": draw(st.floats(0.2, 3.0)),
        "history": draw(st.sampled_from(["steady", "zero"])),
    }
    cap = draw(st.one_of(st.none(), st.floats(0.005, 0.3)))
    acc = draw(st.lists(st.integers(1, n), min_size=1, max_size=n, unique=True))
    doc: dict[str, Any] = {
        "robots": {
            "count": n,
            "initial": [[draw(st.floats(0.3, 3.2)), draw(st.floats(0.3, 2.2))] for _ in range(n)],
            "accessible": acc,
            "max_speed": cap,
        },
        "graph": {
            "a": [draw(gain) for _ in range(e)] if draw(st.booleans()) else draw(gain),
            "b": draw(gain),
        },
        "channel": ch,
        "sim": {"plant": "kinematic", "seed": draw(st.integers(0, 10_000)), "dt": DT},
    }
    if draw(st.booleans()):
        doc["robots"]["offsets"] = [
            [draw(st.floats(-0.2, 0.2)), draw(st.floats(-0.2, 0.2))] for _ in range(n)
        ]
    if linked:
        ch |= _link_keys(draw, kind)
    elif family in ("steps", "multisine", "path"):
        doc["reference"] = _motion(draw, family)
    elif family == "display":
        doc["display"] = {
            "delay": _seconds(draw(st.integers(1, 5))),
            "jitter": draw(st.sampled_from([0.0, 0.01])),
            "loss": draw(st.sampled_from([0.0, 0.3])),
        }
    elif family == "commands":
        doc["display"] = {
            "delay": draw(st.sampled_from([0.0, 0.03])),
            "command_delay": _seconds(draw(st.integers(1, 5))),
            "command_jitter": draw(st.sampled_from([0.0, 0.01])),
            "command_loss": draw(st.sampled_from([0.0, 0.3])),
        }
    if cap is None:
        del doc["robots"]["max_speed"]
    return doc


KINDS = ["direct", "delayed", "scattering"]


def _seconds(ticks: Any) -> Any:
    return [t * DT for t in ticks] if isinstance(ticks, list) else ticks * DT


def _link_keys(draw: st.DrawFn, kind: str) -> dict[str, Any]:
    """Link keys that switch the layer on (each variant its own), refused ones left out
    for ``delayed`` (no energy: no passive-hold, scaling, tdpa)."""
    keys: dict[str, Any] = {
        "jitter": draw(st.sampled_from([0.0, 0.01, 0.02])),
        "loss": draw(st.sampled_from([0.0, 0.1, 0.3])),
        "send_every": draw(st.sampled_from([1, 2])),
    }
    if draw(st.booleans()):
        keys |= {"delay_model": "uniform", "delay_min": 0.0, "delay_max": 0.05, "delay": 0.02}
    if kind == "scattering":
        keys |= {
            "policy": draw(st.sampled_from(["zero", "hold", "passive-hold"])),
            "scaling": draw(st.booleans()),
            "tdpa": draw(st.booleans()),
        }
    else:
        keys["policy"] = draw(st.sampled_from(["zero", "hold"]))
    if not (keys["jitter"] or keys["loss"] or keys["send_every"] > 1 or "delay_model" in keys):
        keys["jitter"] = 0.01  # the layer on
    return keys


def _motion(draw: st.DrawFn, motion: str) -> dict[str, Any]:
    """A reference that moves within the ticks a test runs."""
    ref: dict[str, Any] = {"motion": motion, "position": [1.7, 1.2]}
    if motion == "steps":
        ref |= {"interval": draw(st.sampled_from([0.05, 0.13, 0.2])), "moves": 4}
    elif motion == "multisine":
        ref |= {"frequencies": [0.7, draw(st.floats(1.0, 9.0))], "amplitude": 0.1}
    else:
        ref |= {
            "points": [[1.0, 1.0], [2.0, 1.8], [2.5, 0.6]],
            "times": [0.1, draw(st.floats(0.2, 0.4)), 0.5],
        }
    return ref


@st.composite
def batch_of(draw: st.DrawFn, families: tuple[str, ...]) -> list[Scenario]:
    """1 to 4 variants that share a batch key: n, dt, the ring, one family."""
    n = draw(st.sampled_from([2, 3, 4, 6]))
    family = draw(st.sampled_from(families))
    docs = [draw(variant(n, family)) for _ in range(draw(st.integers(1, 4)))]
    try:
        return [Scenario.parse(d) for d in docs]
    except ScenarioError:
        assume(False)
        raise


@SOME
@given(batch_of(("fixed",)), st.integers(0, 1000))
def test_variants_with_a_fixed_reference_equal_single_runs(
    scenarios: list[Scenario], seed: int
) -> None:
    compare(scenarios, ticks=20, seed=seed)


@SOME
@given(batch_of(("steps", "multisine", "path")), st.integers(0, 1000))
def test_moving_references_equal_single_runs(scenarios: list[Scenario], seed: int) -> None:
    compare(scenarios, ticks=60, seed=seed)


@SOME
@given(batch_of(("links",)), st.integers(0, 1000))
def test_the_link_layer_equals_single_runs(scenarios: list[Scenario], seed: int) -> None:
    compare(scenarios, ticks=40, seed=seed)


@SOME
@given(batch_of(("display", "commands")), st.integers(0, 1000))
def test_the_human_links_equal_single_runs(scenarios: list[Scenario], seed: int) -> None:
    compare(scenarios, ticks=30, seed=seed)


def test_paper_delay_variants_over_many_ticks() -> None:
    """The benchmark's family (gain a and delay per variant, 0.5 s and longer lines) over
    more ticks than the longest line, twice round the ring."""
    scenarios = [
        scenario(graph={"a": a}, channel={"delay": d}) for a, d in [(0.2, 0.5), (2.0, 0.2)]
    ] + [scenario(channel={"delay": 0.5})]
    assert BatchSimulation(scenarios)._perm is not None  # the channel sees them sorted
    compare(scenarios, ticks=130, scale=0.02)


def test_robots_without_edges_and_a_single_edge() -> None:
    one = {"count": 1, "accessible": [1]}
    compare(
        [
            scenario(robots=one, channel={"delay": 0}),
            scenario(robots={**one, "max_speed": 0.01}, channel={"delay": 0}),
        ],
        ticks=10,
    )
    two = {"count": 2, "accessible": [2]}
    compare(
        [
            scenario(robots=two, channel={"delay": 0.03}),
            scenario(robots={**two, "accessible": [1, 2]}, channel={"delay": 0.01}),
        ],
        ticks=10,
    )


def test_one_delay_for_all_reads_the_ring_in_place() -> None:
    scenarios = [scenario(graph={"a": a}, channel={"delay": 0.05}) for a in (0.2, 1.0, 2.5)]
    batch = BatchSimulation(scenarios)
    assert batch.channel._in_place and batch._perm is None
    compare(scenarios, ticks=25)


# -- what it refuses -------------------------------------------------------------------------


def test_the_pymunk_plant_is_refused_naming_the_key() -> None:
    s = Scenario.parse({})
    why = refusal(s)
    assert why == (
        "sim.plant = 'pymunk': the contact plant steps one variant at a time "
        "(the batch core is kinematic only)"
    )
    assert refusal(scenario()) is None
    with pytest.raises(BatchRefused, match=r"variant 1: sim\.plant = 'pymunk'"):
        BatchSimulation([scenario(), s])


@pytest.mark.parametrize(
    ("other", "key"),
    [
        ({"robots": {"count": 4, "accessible": [1]}}, "robots.count"),
        ({"sim": {"plant": "kinematic", "dt": 0.02}}, "sim.dt"),
        ({"graph": {"edges": [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6]]}}, "graph.edges"),
        ({"reference": {"motion": "steps"}}, "the row layout's extras"),
        ({"channel": {"jitter": 0.01}}, "the row layout's extras"),
        ({"display": {"delay": 0.1}}, "the row layout's extras"),
    ],
)
def test_variants_that_differ_in_the_key_are_refused_naming_it(
    other: dict[str, Any], key: str
) -> None:
    a, b = scenario(), scenario(**other)
    assert batch_key(a) != batch_key(b)
    with pytest.raises(BatchRefused) as err:
        BatchSimulation([a, b])
    value: Callable[[Scenario], object] = {
        "robots.count": lambda s: s.robots.count,
        "sim.dt": lambda s: s.sim.dt,
        "graph.edges": lambda s: tuple(s.edge_list()),
        "the row layout's extras": lambda s: RowLayout.for_scenario(s).extras,
    }[key]
    want, got = value(a), value(b)
    assert str(err.value) == (
        f"variant 1: {key} = {got!r}, variant 0 has {want!r}: one batch shares the robot "
        "count, sim.dt, the edges and the row layout"
    )


def test_equal_keys_for_variants_that_differ_elsewhere() -> None:
    a = scenario()
    b = scenario(
        graph={"a": 1.0}, channel={"kind": "delayed", "delay": 0.1}, robots={"accessible": [1]}
    )
    assert batch_key(a) == batch_key(b)
    assert batch_key(scenario(robots={"count": 4, "accessible": [1]})) != batch_key(a)


def test_no_scenarios_is_refused() -> None:
    with pytest.raises(BatchRefused) as err:
        BatchSimulation([])
    assert str(err.value) == "scenarios: expected at least one scenario, got none"


def test_a_non_finite_command_names_the_variant_and_moves_nothing() -> None:
    scenarios = [scenario(), scenario(graph={"a": 1.0}), scenario(channel={"delay": 0.1})]
    batch = BatchSimulation(scenarios)
    batch.step(np.full((3, 2), 0.01))
    before, w_before = batch.state.copy(), batch._w.copy()
    for bad in (np.nan, np.inf):
        u = np.full((3, 2), 0.01)
        u[2, 1] = bad
        with pytest.raises(ValueError) as err:
            batch.step(u)
        assert str(err.value) == (
            f"u_h of variant 2 must be two finite numbers (m/s), got [0.01, {bad}]"
        )
        assert batch.k == 1
        np.testing.assert_array_equal(batch.state, before)
        np.testing.assert_array_equal(batch._w, w_before)
    with pytest.raises(ValueError) as err:
        batch.step(np.zeros((2, 2)))
    assert str(err.value) == "u_h: expected shape (3, 2) (m/s), got (2, 2)"
    # and it goes on as the single runs do
    sims = [Simulation(s) for s in scenarios]
    for sim in sims:
        sim.step((0.01, 0.01))
    rows = batch.step(np.full((3, 2), 0.02))
    for i, sim in enumerate(sims):
        close(rows[i], sim.step((0.02, 0.02)).row)


def test_the_views_follow_the_steps() -> None:
    batch = BatchSimulation([scenario(), scenario(graph={"a": 1.0})])
    state, z, qr = batch.state, batch.z, batch.qr
    assert state.shape == (2, 12, 2) and z.shape == (2, 2) and qr.shape == (2, 2)
    assert batch.shown.shape == (2, 2)
    batch.step(np.full((2, 2), 0.1))
    np.testing.assert_array_equal(state, batch.state)
    np.testing.assert_array_equal(z, batch.z)
    assert batch.K == 2 and batch.n == 6 and batch.dt == 0.01
    assert batch.scenarios[1].graph.a == 1.0
    assert batch.step(np.zeros((2, 2))).shape == (2, batch.layout.width)


def test_contacts_are_zero_counts_of_each_variants_size() -> None:
    box = {"kind": "box", "min": [0.1, 0.1], "max": [0.2, 0.2]}
    batch = BatchSimulation([scenario(), scenario(obstacles=[box])])
    got = batch.contacts()
    assert got[0]["obstacle_events"] == [] and got[1]["obstacle_events"] == [0]
    assert got[0]["robot_events"] == [0] * 6 and got[1]["total_events"] == 0
