"""The batched operator models against K single models (server/batchoperator.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.batchoperator import DRAW_BLOCK, BatchOperator, Delay, Draws, Proportionals, cap
from server.operator import make_operator
from server.scenario import Scenario
from server.speed import cap as cap_one

#: More ticks than a block of draws and than any delay drawn below.
TICKS = DRAW_BLOCK + 150

try:
    import numba  # noqa: F401

    HAVE_NUMBA = True
except ImportError:
    HAVE_NUMBA = False

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason="the numba extra is not installed")


def _scenario(seed: int = 0, dt: float = 0.01, **operator: Any) -> Scenario:
    return Scenario.parse(
        {"sim": {"plant": "kinematic", "seed": seed, "dt": dt}, "operator": operator}
    )


def _drive(
    scenarios: list[Scenario], ticks: int, seed: int = 7, kernel: str = "numpy"
) -> tuple[Any, Any]:
    """(batch, singles): u_h (ticks, K, 2) of the batch and of K single models, on the same
    random z and q_r (open loop: what the models compute does not depend on who feeds them)."""
    rng = np.random.default_rng(seed)
    K = len(scenarios)
    batch = BatchOperator.of(scenarios, kernel)
    singles = [make_operator(s) for s in scenarios]
    got, want = np.zeros((ticks, K, 2)), np.zeros((ticks, K, 2))
    z = rng.normal(0.0, 1.0, (K, 2))
    q_r = rng.normal(0.0, 1.0, (K, 2))
    for k in range(ticks):
        z += rng.normal(0.0, 0.02, (K, 2))
        if k % 97 == 0:
            q_r = rng.normal(0.0, 1.0, (K, 2))
        t = k * scenarios[0].sim.dt
        want[k] = [m.command(t, z[i], q_r[i]) for i, m in enumerate(singles)]
        got[k] = batch.command(t, z, q_r)
    return got, want


def test_block_draws_are_the_per_tick_draws_exactly() -> None:
    seeds, scales = [3, 4, 3], [0.5, 1e-3, 2.0]
    draws = Draws([np.random.default_rng(s) for s in seeds], scales)
    singles = [np.random.default_rng(s) for s in seeds]
    for _ in range(2 * DRAW_BLOCK + 3):
        row = draws.next()
        for i, rng in enumerate(singles):
            assert row[i].tolist() == rng.normal(0.0, scales[i], 2).tolist()


def test_draws_need_a_scale_per_generator() -> None:
    with pytest.raises(ValueError, match="zip"):
        Draws([np.random.default_rng(0)], [1.0, 2.0])


def test_the_cap_is_the_single_rule_per_row() -> None:
    v = np.array([[0.3, 0.4], [3.0, 4.0], [0.0, 0.0], [-0.6, 0.8], [0.12, -0.16]])
    vmax = np.array([0.5, 0.2, 0.1, 1.0, 0.1])
    got = cap(v, vmax)
    for row, want_row, m in zip(got, v, vmax, strict=True):
        assert row.tolist() == pytest.approx(cap_one(*want_row, m), rel=1e-15, abs=0)
    assert got[0].tolist() == [0.3, 0.4]  # exactly at the limit: not scaled
    assert got[2].tolist() == [0.0, 0.0]  # at rest: no division, no warning
    assert math.hypot(*got[1]) == pytest.approx(0.2) and got[1][0] / got[1][1] == 0.75


def test_each_variant_perceives_at_its_own_delay() -> None:
    delay = Delay([0, 2, 5])
    seen = [delay.push(np.full((3, 2), float(k))).copy() for k in range(9)]
    # Variant i sees sample max(k - d_i, 0): the first one stands in before the delay fills.
    for k, s in enumerate(seen):
        assert s[:, 0].tolist() == [float(k), float(max(k - 2, 0)), float(max(k - 5, 0))]
    same = Delay([3, 3])
    got = [same.push(np.full((2, 2), float(k)))[0, 0] for k in range(6)]
    assert got == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0]


def test_a_proportional_batch_equals_its_single_models() -> None:
    scenarios = [
        _scenario(),
        _scenario(seed=1, gain=2.0, vmax=0.3, reaction_delay=0.05, lag=0.2, noise=0.01),
        _scenario(seed=2, gain=0.7, vmax=1.5, reaction_delay=0.2, noise=0.02),
        _scenario(seed=1, gain=1.0, vmax=0.1, lag=0.5),
    ]
    got, want = _drive(scenarios, TICKS)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_a_precision_batch_equals_its_single_models() -> None:
    p = "precision"
    scenarios = [
        _scenario(model=p, gain=2.0, reaction_delay=0.2, lead=0.5, neuromuscular=0.1),
        _scenario(model=p, seed=3, gain=1.0, lag=0.3, neuromuscular=0.1, remnant=0.01),
        _scenario(model=p, seed=4, gain=3.0, vmax=0.5, lead=0.4, remnant=0.02),
        _scenario(model=p, seed=5, gain=0.5, lead=0.2, lag=0.1, neuromuscular=0.05),
        _scenario(model=p, gain=1.5),
    ]
    got, want = _drive(scenarios, TICKS)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def _replay_file(folder: Path) -> Path:
    path = folder / "samples.csv"
    rows = ["t,uh_x,uh_y"] + [
        f"{k * 0.05:.2f},{0.1 * math.sin(k)},{0.05 * k % 0.3}" for k in range(40)
    ]
    path.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_a_mixed_batch_runs_every_model_in_place(tmp_path: Path) -> None:
    replay = str(_replay_file(tmp_path))
    scenarios = [
        _scenario(model="waypoints", points=[[0.5, 0.5], [1.0, 0.2]], reach=0.3, noise=0.01),
        _scenario(model="precision", gain=2.0, lead=0.3, remnant=0.01, seed=9),
        _scenario(model="none"),
        _scenario(gain=1.2, noise=0.03, seed=9, reaction_delay=0.03),
        _scenario(model="replay", file=replay, vmax=0.08),
        _scenario(model="precision", gain=1.0, neuromuscular=0.2),
        _scenario(gain=0.4, lag=0.1),
    ]
    got, want = _drive(scenarios, TICKS)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert (got[:, 2] == 0.0).all() and (got[:, 4] != 0.0).any()


_models = st.sampled_from(["proportional", "precision", "proportional", "precision", "none"])
_times = st.sampled_from([0.0, 0.0, 0.01, 0.03, 0.1, 0.25, 0.5])


@st.composite
def _variant(draw: st.DrawFn) -> Scenario:
    model = draw(_models)
    op: dict[str, Any] = {
        "model": model,
        "gain": draw(st.floats(0.05, 5.0)),
        "vmax": draw(st.floats(0.05, 2.0)),
        "reaction_delay": draw(_times),
        "lag": draw(_times),
    }
    if model == "proportional":
        op["noise"] = draw(st.sampled_from([0.0, 0.0, 0.01, 0.1]))
    elif model == "precision":
        op["lead"] = draw(_times)
        op["neuromuscular"] = draw(_times)
        op["remnant"] = draw(st.sampled_from([0.0, 0.0, 0.005, 0.05]))
    return _scenario(seed=draw(st.integers(0, 5)), **op)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_variant(), min_size=1, max_size=6), st.integers(0, 2**31))
def test_random_batches_equal_their_single_models(scenarios: list[Scenario], seed: int) -> None:
    got, want = _drive(scenarios, TICKS, seed)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


# -- the compiled kernel's proportional operators -----------------------------------------

PROPORTIONALS = [
    _scenario(),
    _scenario(gain=2.0, vmax=0.3, reaction_delay=0.05, lag=0.2),
    _scenario(gain=0.7, vmax=1.5, reaction_delay=0.2),
    _scenario(gain=1.0, vmax=0.1, lag=0.5),
    _scenario(gain=5.0, vmax=0.05, reaction_delay=0.03, lag=0.01),
]


@needs_numba
def test_compiled_proportionals_equal_their_single_models_and_numpys() -> None:
    got, want = _drive(PROPORTIONALS, TICKS, kernel="numba")
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    numpy, _ = _drive(PROPORTIONALS, TICKS)
    np.testing.assert_allclose(got, numpy, rtol=1e-12, atol=1e-12)
    # every variant capped at some tick and not at others: both branches of the cap ran
    speeds = np.hypot(got[..., 0], got[..., 1])
    op = BatchOperator.of(PROPORTIONALS, "numba")
    group = op._groups[0][1]
    assert isinstance(group, Proportionals) and group._loop is not None
    vmax = group.vmax
    lagless = [i for i, s in enumerate(PROPORTIONALS) if s.operator.lag == 0]
    assert all((speeds[:, i] >= vmax[i] * (1 - 1e-12)).any() for i in lagless)
    assert all((speeds[:, i] < vmax[i] * (1 - 1e-9)).any() for i in lagless)


@needs_numba
def test_a_noisy_proportional_keeps_the_numpy_path_under_the_kernel() -> None:
    scenarios = [_scenario(), _scenario(seed=3, gain=1.2, noise=0.03, reaction_delay=0.03)]
    op = BatchOperator.of(scenarios, "numba")
    group = op._groups[0][1]
    assert isinstance(group, Proportionals) and group._loop is None
    got, want = _drive(scenarios, TICKS, kernel="numba")
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@needs_numba
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_variant(), min_size=1, max_size=6), st.integers(0, 2**31))
def test_random_compiled_batches_equal_their_single_models(
    scenarios: list[Scenario], seed: int
) -> None:
    got, want = _drive(scenarios, TICKS, seed, kernel="numba")
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_an_unknown_kernel_is_named() -> None:
    with pytest.raises(ValueError, match=r"kernel: expected one of numpy, numba, got 'cuda'"):
        BatchOperator.of([_scenario()], "cuda")


def test_what_the_batch_returns_is_its_own() -> None:
    op = BatchOperator.of([_scenario(lag=0.5), _scenario(lag=0.5)])
    z, q_r = np.zeros((2, 2)), np.ones((2, 2))
    first = op.command(0.0, z, q_r)
    kept = first.copy()
    op.command(0.01, z, q_r)
    assert first.tolist() == kept.tolist()
    assert op.K == 2 and op.models == ("proportional", "proportional")


def test_bad_batches_and_shapes_are_named() -> None:
    with pytest.raises(
        ValueError, match=r"^BatchOperator: expected at least one scenario, got none$"
    ):
        BatchOperator.of([])
    with pytest.raises(
        ValueError,
        match=r"^BatchOperator: every variant needs the same sim\.dt \(t is one number for "
        r"all\), got sim\.dt = \[0\.005, 0\.01\]$",
    ):
        BatchOperator.of([_scenario(), _scenario(dt=0.005)])
    op = BatchOperator.of([_scenario(), _scenario()])
    with pytest.raises(ValueError, match=r"shape \(2, 2\), got z \(3, 2\) and q_r \(2, 2\)"):
        op.command(0.0, np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"got z \(2, 2\) and q_r \(2,\)"):
        op.command(0.0, np.zeros((2, 2)), np.zeros(2))


def test_the_numpy_operators_need_no_numba_and_are_the_default(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without numba, the numpy kernel (also when none is named) builds and commands the
    proportional operators itself, with no compiled loop."""
    from server import batchkernel

    def missing(name: str) -> Any:
        raise ImportError(f"No module named {name!r}")

    batchkernel.loops.cache_clear()
    monkeypatch.setattr(batchkernel.importlib, "import_module", missing)
    try:
        scenarios = [_scenario(gain=0.5), _scenario(gain=2.0, lag=0.1)]
        want = [make_operator(s).command(0.0, np.zeros(2), np.ones(2)) for s in scenarios]
        for op in (BatchOperator(scenarios), BatchOperator.of(scenarios, "numpy")):
            group = op._groups[0][1]
            assert isinstance(group, Proportionals) and group._loop is None
            got = op.command(0.0, np.zeros((2, 2)), np.ones((2, 2)))
            np.testing.assert_array_equal(got, want)
        with pytest.raises(batchkernel.KernelUnavailable):
            BatchOperator(scenarios, "numba")
    finally:
        batchkernel.loops.cache_clear()
