"""BatchSimulation against K single Simulations (docs/model.md, "A batch of variants")."""

from __future__ import annotations

import numpy as np
import pytest

from server.batch import BatchRefused, BatchSimulation, batch_key, refusal
from server.scenario import Scenario
from server.simulation import Simulation


def _scenario(**over: object) -> Scenario:
    data: dict[str, object] = {"sim": {"plant": "kinematic"}}
    data.update(over)
    return Scenario.parse(data)


def test_rows_equal_single_simulations() -> None:
    scenarios = [
        _scenario(),
        _scenario(channel={"kind": "delayed", "delay": 0.1}),
        _scenario(graph={"a": 1.0}, channel={"delay": [0.02, 0.0, 0.05, 0.1, 0.03, 0.01]}),
    ]
    batch = BatchSimulation(scenarios)
    sims = [Simulation(s) for s in scenarios]
    rng = np.random.default_rng(1)
    for _ in range(60):
        u = rng.normal(0.0, 0.05, (3, 2))
        rows = batch.step(u)
        for i, sim in enumerate(sims):
            np.testing.assert_allclose(rows[i], sim.step(u[i]).row, rtol=1e-12, atol=1e-12)


def test_pymunk_is_refused() -> None:
    s = Scenario.parse({})
    assert refusal(s) is not None and "sim.plant" in str(refusal(s))
    with pytest.raises(BatchRefused, match=r"sim\.plant"):
        BatchSimulation([s])


def test_mismatched_n_is_refused_naming_the_key() -> None:
    a, b = _scenario(), _scenario(robots={"count": 4, "accessible": [1]})
    assert batch_key(a) != batch_key(b)
    with pytest.raises(BatchRefused, match=r"robots\.count"):
        BatchSimulation([a, b])
