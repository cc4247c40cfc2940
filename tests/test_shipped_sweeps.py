"""The shipped sweeps (``sweeps/``): each loads, every run's scenario is valid, and each
sweeps what its comment says it does."""

from __future__ import annotations

from pathlib import Path

import pytest

from server import headless
from server.sweep import load_sweep

SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"
RING = [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 1)]


@pytest.mark.parametrize("path", sorted(SWEEPS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_sweep_loads_and_every_run_is_valid(path: Path) -> None:
    sweep = load_sweep(path)
    runs = sweep.runs()
    assert len(runs) == len(sweep) > 1
    assert [r.index for r in runs] == list(range(len(runs)))
    assert len({r.hash for r in runs}) == len(runs)  # no two runs the same
    for run in runs:
        dump = run.scenario.model_dump(mode="json")
        for key, value in run.values.items():
            table, name = key.split(".")
            assert dump[table][name] == value, (path.name, run.index, key)
        assert run.scenario.sim.plant == "kinematic"  # the batch core's plant


def test_both_named_sweeps_are_shipped() -> None:
    assert {p.name for p in SWEEPS.glob("*.toml")} >= {"prop1.toml", "operator-delay.toml"}


def test_prop1_sweeps_delay_by_gain_scattering_against_delayed_on_the_ring() -> None:
    sweep = load_sweep(SWEEPS / "prop1.toml")
    assert sweep.keys == ["channel.kind", "graph.a", "channel.delay"]
    grid = sweep.document["grid"]
    assert grid["channel.kind"] == ["scattering", "delayed"]
    assert len(grid["graph.a"]) >= 5 and len(grid["channel.delay"]) >= 5
    assert min(grid["channel.delay"]) <= 0.5 <= max(grid["channel.delay"])  # the paper's T
    runs = sweep.runs()
    for run in runs:
        s = run.scenario
        assert s.graph.edges == RING and s.robots.count == 6 and s.graph.b == 0.05
        assert s.sim.duration == 1000.0
    assert len(runs) == 2 * len(grid["graph.a"]) * len(grid["channel.delay"])


def test_prop1s_corners_show_the_proposition() -> None:
    """Its slowest scattering corner (least gain, longest delay) still arrives within the
    duration; the naive scheme at the largest gain and delay never does."""
    runs = load_sweep(SWEEPS / "prop1.toml").runs()

    def at(kind: str, a: float, delay: float) -> dict[str, object]:
        (run,) = [
            r
            for r in runs
            if r.values == {"channel.kind": kind, "graph.a": a, "channel.delay": delay}
        ]
        m: dict[str, object] = headless.run(run.scenario).summary["metrics"]
        return m

    slow = at("scattering", 0.5, 4.0)
    assert slow["arrival_time"] is not None
    assert float(slow["passivity_excess"]) < 1e-3  # type: ignore[arg-type]
    naive = at("delayed", 10.0, 4.0)
    assert naive["arrival_time"] is None
    assert float(naive["passivity_excess"]) > 1.0  # type: ignore[arg-type]


def test_operator_delay_sweeps_the_reaction_delay_by_the_channel_delay() -> None:
    sweep = load_sweep(SWEEPS / "operator-delay.toml")
    assert sweep.keys == ["operator.reaction_delay", "channel.delay"]
    runs = sweep.runs()
    for run in runs:
        s = run.scenario
        assert s.operator.model == "proportional" and s.operator.gain == 1.0
        assert s.channel.kind == "scattering" and s.graph.edges == RING
    assert {r.scenario.operator.reaction_delay for r in runs} >= {0.0, 1.0, 2.0}
    assert {r.scenario.channel.delay for r in runs} >= {0.1, 4.0}


def test_operator_delays_far_corner_never_settles_and_its_near_one_arrives() -> None:
    runs = {
        (r.values["operator.reaction_delay"], r.values["channel.delay"]): r
        for r in load_sweep(SWEEPS / "operator-delay.toml").runs()
    }
    near = headless.run(runs[0.0, 0.1].scenario).summary["metrics"]
    far = headless.run(runs[2.0, 4.0].scenario).summary["metrics"]
    assert near["arrival_time"] is not None and far["arrival_time"] is None
    assert far["input_reversals"] > 10 * max(1, near["input_reversals"])
