"""CompiledMetrics (server/kernelmetrics.py) against BatchMetrics, the numpy definitions.

Random rows in random chunks (one row among them), with and without a moving reference's
q_r columns, arrival inside and outside the tolerance, commands fast and slow (reversals),
a reference coming to rest mid-run, and a trial that blows up (NaN): every measure of every
trial to 1e-12, the counts and the Nones exactly. The loop needs numba (the ``numba``
extra); without it these tests skip.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.metrics import BatchMetrics
from server.rows import RowLayout

try:
    importlib.import_module("numba")
except ImportError:
    pytest.skip("the numba extra is not installed", allow_module_level=True)

from server.kernelmetrics import CompiledMetrics


def same(got: dict[str, Any], want: dict[str, Any]) -> None:
    assert list(got) == list(want)
    for key, w in want.items():
        g = got[key]
        if isinstance(w, float):
            assert isinstance(g, float), key
            assert math.isclose(g, w, rel_tol=1e-12, abs_tol=1e-12), (key, g, w)
        elif isinstance(w, list):
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, err_msg=key)
        else:
            assert g == w, (key, g, w)


def rows_of(rng: np.random.Generator, rl: RowLayout, ticks: int, kk: int) -> np.ndarray:
    """Rows that wander near q_r = (1, 1): some trials arrive, some do not; commands of
    both signs, some below the reversal speed."""
    rows = np.empty((ticks, rl.width, kk))
    rows[:, rl.t] = (np.arange(ticks) * 0.01)[:, None]
    spread = rng.uniform(0.0, 0.2, kk)
    decay = np.exp(-np.arange(ticks) / rng.uniform(2, 40))[:, None, None]
    q = 1.0 + spread * decay * rng.normal(size=(ticks, 2 * rl.n, kk))
    rows[:, rl.q] = q
    rows[:, rl.xi] = rng.normal(size=(ticks, 2 * rl.n, kk))
    rows[:, rl.z] = q[:, :2]
    u = rng.normal(0.0, 0.01, (ticks, 2, kk)) * rng.choice([0.0, 0.05, 1.0], (ticks, 1, kk))
    rows[:, rl.u_h] = u
    if rl.qr is not None:
        rows[:, rl.qr] = 1.0 + 0.01 * np.cumsum(rng.normal(size=(ticks, 2, kk)), axis=0)
    for col in (rl.S_rob, rl.S_ch, rl.W):
        rows[:, col] = np.cumsum(rng.normal(size=(ticks, kk)), axis=0)
    return rows


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(
    st.sampled_from([(), ("qr",)]),
    st.integers(1, 6),
    st.integers(1, 5),
    st.lists(st.integers(1, 23), min_size=1, max_size=6),
    st.integers(0, 10_000),
    st.booleans(),
)
def test_every_measure_equals_batch_metrics(
    extras: tuple[str, ...], n: int, kk: int, chunks: list[int], seed: int, blow_up: bool
) -> None:
    rng = np.random.default_rng(seed)
    rl = RowLayout(n, extras)
    rows = rows_of(rng, rl, sum(chunks), kk)
    if blow_up:
        at = int(rng.integers(0, len(rows)))
        rows[at:, rl.S_ch, 0] = math.nan
        rows[at:, rl.q.start, 0] = math.nan
    q_r = np.ones((kk, 2))
    tol = rng.uniform(0.01, 0.1, kk)
    rest = rng.choice([0.0, 0.05, 1e3], kk)
    want = BatchMetrics(rl, q_r, tol, 0.01, rest)
    got = CompiledMetrics(rl, q_r, tol, 0.01, rest)
    start = 0
    for c in chunks:
        block = rows[start : start + c]
        want.update(block)
        got.update(block.copy())
        start += c
    for i in range(kk):
        same(got.result(i), want.result(i))
    assert (got._bad_last_row == want._bad_last_row).all()


def test_a_chunk_of_the_wrong_shape_is_refused_naming_both() -> None:
    m = CompiledMetrics(RowLayout(2), np.zeros((3, 2)), 0.05, 0.01)
    with pytest.raises(ValueError, match=r"expected shape \(k, 16, 3\) .* got \(4, 16, 2\)"):
        m.update(np.zeros((4, 16, 2)))
    m.update(np.zeros((0, 16, 3)))  # nothing: nothing changes
    assert m.samples == 0 and m.result(0)["tracking_rms"] is None
