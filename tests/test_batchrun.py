"""run_many against headless.run, one scenario at a time (server/batchrun.py)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from server import batchrun, headless
from server.batch import BatchSimulation, refusal
from server.batchrun import Outcome, run_many, ticks_of
from server.scenario import Scenario
from tests.servers import FAST


def _scenario(**tables: Any) -> Scenario:
    data: dict[str, Any] = {k: dict(v) if isinstance(v, dict) else v for k, v in FAST.items()}
    data["sim"] = {**data["sim"], "duration": 2.0}
    for k, v in tables.items():
        data[k] = {**data.get(k, {}), **v}
    return Scenario.parse(data)


def assert_same(got: Any, want: Any, where: str = "summary") -> None:
    """Floats to 1e-9, everything else (ints, None, strings, keys, lengths) exactly."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and list(got) == list(want), where
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_same(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        assert type(got) is float, f"{where}: {got!r} is not a float"
        assert math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-9), f"{where}: {got} != {want}"
    else:
        assert type(got) is type(want) and got == want, f"{where}: {got!r} != {want!r}"


def _variants() -> list[Scenario]:
    """Gains, delays, kinds, histories, operators and seeds varied; a pymunk plant (refused),
    a second robot count and a second duration (other groups) in between."""
    return [
        _scenario(),
        _scenario(graph={"a": 0.5}, channel={"delay": 0.3}, operator={"noise": 0.02}),
        _scenario(sim={"plant": "pymunk", "duration": 1.0}),
        _scenario(channel={"kind": "delayed", "delay": 0.05}, sim={"seed": 4}),
        _scenario(robots={"count": 4}, graph={"edges": [[1, 2], [2, 3], [3, 4]]}),
        _scenario(
            operator={"model": "precision", "gain": 2.0, "lead": 0.3, "remnant": 0.01},
            channel={"history": "zero", "delay": 0.2},
        ),
        _scenario(operator={"reaction_delay": 0.1, "lag": 0.2, "gain": 1.0}, sim={"seed": 2}),
        _scenario(sim={"duration": 1.5}, graph={"b": 0.3}),
        _scenario(operator={"model": "waypoints", "points": [[2.4, 1.5]], "reach": 0.1}),
        _scenario(operator={"model": "none"}, channel={"kind": "direct", "delay": 0.0}),
        _scenario(
            operator={"model": "waypoints", "points": [[2.5, 1.6], [2.4, 1.5]], "times": [0.0, 0.7]}
        ),
        _scenario(channel={"loss": 0.2, "jitter": 0.03}, sim={"seed": 3}),
        _scenario(channel={"loss": 0.1, "delay": 0.2}, graph={"a": 1.0}),
        _scenario(reference={"motion": "steps", "interval": 0.6, "jump": [0.1, 0.2], "moves": 2}),
        _scenario(
            reference={
                "motion": "steps",
                "interval": 0.4,
                "jump": [0.05, 0.1],
                "moves": 3,
                "tolerance": 0.3,
            }
        ),
    ]


def test_summaries_and_rows_equal_single_runs_in_a_mixed_batch() -> None:
    scenarios = _variants()
    got = run_many(scenarios, keep_rows=True, max_batch=3)
    assert len(got) == len(scenarios)
    for i, (s, o) in enumerate(zip(scenarios, got, strict=True)):
        want = headless.run(s)
        assert_same(o.summary, want.summary, f"run {i}")
        assert o.rows is not None and o.rows.shape == want.rows.shape == (
            ticks_of(s),
            o.layout.width,
        )
        np.testing.assert_allclose(o.rows, want.rows, rtol=1e-12, atol=1e-12)
        assert o.layout == want.layout
    assert [o.path for o in got] == ["batch"] * 2 + ["single"] + ["batch"] * 12
    assert "links" in got[11].summary and "links" not in got[0].summary
    assert [o.reason is None for o in got] == [o.path == "batch" for o in got]


def test_a_refused_scenario_runs_alone_and_says_why() -> None:
    s = _scenario(sim={"plant": "pymunk", "duration": 0.5})
    (o,) = run_many([s])
    assert o.path == "single" and o.reason == refusal(s) and "sim.plant = 'pymunk'" in o.reason
    assert o.rows is None and o.summary["ticks"] == 50 and o.summary["metrics"]["samples"] == 50


def test_the_batch_size_and_the_chunks_do_not_change_a_number(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scenarios = [
        _scenario(graph={"a": a}, channel={"delay": d}, operator={"noise": 0.01}, sim={"seed": j})
        for j, (a, d) in enumerate([(0.5, 0.1), (2.0, 0.3), (1.0, 0.0), (3.0, 0.25), (0.2, 0.5)])
    ]
    whole = run_many(scenarios)
    # Chunks of 7 ticks (n = 6): the metrics take many short chunks.
    monkeypatch.setattr(batchrun, "CHUNK_BYTES_PER_VARIANT", 8 * 6 * 7)
    pieces = run_many(scenarios, max_batch=2)
    for a, b in zip(whole, pieces, strict=True):
        assert_same(a.summary, b.summary)
        assert a.rows is None and a.path == "batch"
    assert_same(whole[3].summary, headless.run(scenarios[3]).summary)


def test_a_set_the_batch_core_refuses_runs_one_by_one(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(scenarios: Any) -> Any:
        raise batchrun.BatchRefused("graph.edges: not this time")

    monkeypatch.setattr(batchrun, "BatchSimulation", refuse)
    scenarios = [_scenario(), _scenario(graph={"a": 1.0})]
    got = run_many(scenarios, keep_rows=True)
    for s, o in zip(scenarios, got, strict=True):
        assert o.path == "single" and o.reason == "the batch refused it: graph.edges: not this time"
        assert_same(o.summary, headless.run(s).summary)
        assert o.rows is not None and len(o.rows) == 200


def test_nothing_to_run_is_nothing_and_a_bad_batch_size_is_named() -> None:
    assert run_many([]) == []
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match=rf"max_batch must be an int >= 1, got {bad!r}"):
            run_many([_scenario()], max_batch=bad)  # type: ignore[arg-type]


def test_an_outcome_is_frozen() -> None:
    (o,) = run_many([_scenario(sim={"duration": 0.1})])
    assert isinstance(o, Outcome) and o.summary["ticks"] == 10
    with pytest.raises(AttributeError):
        o.path = "single"  # type: ignore[misc]


def test_the_checker_tells_floats_from_ints() -> None:
    assert_same({"a": [1, 2.0, None]}, {"a": [1, 2.0 + 1e-12, None]})
    for got, want in (
        (1.0, 1),
        (1, 1.0),
        (None, 0.0),
        (2.0, 2.1),
        ([1], [1, 2]),
        ({"b": 1}, {"a": 1}),
    ):
        with pytest.raises(AssertionError):
            assert_same(got, want)


def test_batches_hold_at_most_max_batch_variants_of_one_key(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sizes: list[int] = []

    def counted(scenarios: Any) -> BatchSimulation:
        # distinct variants: a lone one runs beside a copy of itself (run_many's _batch)
        sizes.append(len({id(s) for s in scenarios}))
        assert len(scenarios) >= 2
        return BatchSimulation(scenarios)

    monkeypatch.setattr(batchrun, "BatchSimulation", counted)
    short = {"duration": 0.2}
    five = [_scenario(graph={"a": 0.5 + j}, sim=short) for j in range(5)]
    other = [
        _scenario(sim={"duration": 0.3}),
        _scenario(robots={"count": 4}, graph={"edges": [[1, 2], [2, 3], [3, 4]]}, sim=short),
    ]
    got = run_many([five[0], other[0], *five[1:], other[1]], max_batch=2)
    assert sizes == [2, 2, 1, 1, 1]
    assert [o.summary["ticks"] for o in got] == [20, 30, 20, 20, 20, 20, 20]
    sizes.clear()
    alone = run_many(five[:2], max_batch=1)
    assert sizes == [1, 1]
    for a, b in zip(alone, got[::2], strict=False):
        assert_same(a.summary, b.summary)


def test_a_runs_numbers_are_its_own_bit_for_bit_whatever_its_batch_mates() -> None:
    # A sweep caches a run by its scenario alone, and its engines cut batches differently
    # after a resume: alone, beside others, first or last, it must give the same bits.
    import json

    family = [
        [
            _scenario(graph={"a": a}, channel={"delay": d}, operator={"noise": 0.01})
            for a, d in [(0.5, 0.1), (2.0, 0.3), (1.0, 0.0), (3.0, 0.25), (0.2, 0.5)]
        ],
        [
            _scenario(channel={"loss": p, "delay": d}, sim={"seed": j})
            for j, (p, d) in enumerate([(0.1, 0.2), (0.3, 0.05), (0.0, 0.1)])
        ],
        [
            _scenario(
                reference={"motion": "steps", "interval": 0.5, "jump": [0.1, 0.2], "moves": 2},
                channel={"delay": d},
                sim={"seed": j},
            )
            for j, d in enumerate([0.2, 0.05, 0.4])
        ],
    ]
    for mates in family:
        alone = run_many(mates[:1], keep_rows=True)[0]
        among = run_many(mates, keep_rows=True)[0]
        last = run_many(mates[::-1], keep_rows=True)[-1]
        want = json.dumps(alone.summary)
        assert json.dumps(among.summary) == want and json.dumps(last.summary) == want
        assert alone.rows is not None and among.rows is not None and last.rows is not None
        assert np.array_equal(among.rows, alone.rows) and np.array_equal(last.rows, alone.rows)


def test_each_kernel_builds_its_own_batch_operator_and_metrics(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """numpy: ``BatchSimulation(scenarios)`` (the one-argument call), the numpy operators
    and ``BatchMetrics``; numba: each of them told the kernel, and ``CompiledMetrics``. A lone
    run is batched beside one copy of itself."""
    from server.batchoperator import BatchOperator
    from server.kernelmetrics import CompiledMetrics
    from server.metrics import BatchMetrics

    seen: list[Any] = []
    real_sim, real_of = batchrun.BatchSimulation, BatchOperator.of

    def sim(*args: Any) -> BatchSimulation:
        seen.append(("sim", len(args[0]), args[1:]))
        return real_sim(*args)

    def of(scenarios: list[Scenario], kernel: str = "default") -> BatchOperator:
        seen.append(("op", len(scenarios), kernel))
        return real_of(scenarios, kernel)

    class Numpy(BatchMetrics):
        def __init__(self, *args: Any) -> None:
            seen.append("BatchMetrics")
            super().__init__(*args)

    class Compiled(CompiledMetrics):
        def __init__(self, *args: Any) -> None:
            seen.append("CompiledMetrics")
            super().__init__(*args)

    monkeypatch.setattr(batchrun, "BatchSimulation", sim)
    monkeypatch.setattr(batchrun.BatchOperator, "of", staticmethod(of))
    monkeypatch.setattr(batchrun, "BatchMetrics", Numpy)
    monkeypatch.setattr(batchrun, "CompiledMetrics", Compiled)
    pair = [_scenario(sim={"duration": 0.3}), _scenario(sim={"duration": 0.3}, graph={"a": 2.0})]
    run_many(pair, kernel="numpy")
    assert seen == [("sim", 2, ()), ("op", 2, "numpy"), "BatchMetrics"]
    seen.clear()
    run_many(pair[:1], kernel="numba")
    assert seen == [("sim", 2, ("numba",)), ("op", 2, "numba"), "CompiledMetrics"]


def test_a_kernel_the_environment_names_wrongly_is_named_with_the_valid_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv(batchrun.KERNEL_ENV, "cuda")
    want = "HRN_BATCH_KERNEL: expected one of numpy, numba, got 'cuda'"
    with pytest.raises(ValueError) as exc:
        run_many([_scenario()])
    assert str(exc.value) == want
    assert run_many([], kernel="numpy") == []  # an argument is not the environment's
