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

from server.metrics import REVERSAL_SPEED, BatchMetrics
from server.reference import STEP_SLACK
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


# -- the boundaries, where > and >= differ (the random rows never land on them) ------------


def still(ticks: int, kk: int, n: int = 2) -> tuple[RowLayout, np.ndarray]:
    """Rows of trials at rest on q_r = (1, 1), commands zero, a tick of 0.01 s."""
    rl = RowLayout(n)
    rows = np.zeros((ticks, rl.width, kk))
    rows[:, rl.t] = (np.arange(ticks) * 0.01)[:, None]
    rows[:, rl.q] = 1.0
    rows[:, rl.z] = 1.0
    return rl, rows


def both(
    rl: RowLayout, rows: np.ndarray, chunks: list[int], tol: float, rest: float = 0.0
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    kk = rows.shape[2]
    args = (rl, np.ones((kk, 2)), np.full(kk, tol), 0.01, np.full(kk, rest))
    want, got = BatchMetrics(*args), CompiledMetrics(*args)
    start = 0
    for c in chunks:
        want.update(rows[start : start + c])
        got.update(rows[start : start + c].copy())
        start += c
    assert start == len(rows)
    for i in range(kk):
        same(got.result(i), want.result(i))
    return got.results(), want.results()


def test_exactly_at_the_tolerance_is_arrived() -> None:
    """An error of exactly the tolerance is not over it (0.25 and its square are exact)."""
    rl, rows = still(30, 2)
    rows[:, rl.q.start :: 2] = 1.25  # every robot 0.25 m from q_r in x
    rows[:, rl.z.start] = 1.25
    rows[:10, rl.q.start, 1] = 1.5  # trial 1: one robot out until tick 10
    rows[:10, rl.z.start, 1] = 1.5
    _, want = both(rl, rows, [7, 23], tol=0.25)
    assert want[0]["final_max_error"] == 0.25 and want[0]["final_z_error"] == 0.25
    assert want[0]["arrival_time"] == 0.0 and want[0]["z_arrival_time"] == 0.0
    assert want[1]["arrival_time"] == pytest.approx(0.10)
    assert want[1]["z_arrival_time"] == pytest.approx(0.10)


def test_a_command_at_the_reversal_speed_or_at_right_angles_is_no_reversal() -> None:
    """Reversals count only faster than REVERSAL_SPEED and against the last direction."""
    rl, rows = still(12, 2)
    slow = REVERSAL_SPEED
    assert math.sqrt(slow * slow) == slow  # the speed computed is exactly the limit
    rows[0::2, rl.u_h.start, 0] = slow  # trial 0: back and forth at exactly the limit
    rows[1::2, rl.u_h.start, 0] = -slow
    rows[0::2, rl.u_h.start, 1] = 1.0  # trial 1: fast, turning by right angles
    rows[1::2, rl.u_h.start + 1, 1] = 1.0
    _, want = both(rl, rows, [5, 7], tol=0.1)
    assert [w["input_reversals"] for w in want] == [0, 0]
    rows[1::2, rl.u_h.start, 1] = -0.5  # now against the last direction: reversals
    _, want = both(rl, rows, [5, 7], tol=0.1)
    assert want[1]["input_reversals"] == 11  # every turn after the first command


def test_a_row_exactly_at_the_references_rest_is_its_first_at_rest() -> None:
    """The first row at or after ``rest - STEP_SLACK``, here the last row of a chunk."""
    rl, rows = still(30, 1)
    rest = 0.1
    at = rest - STEP_SLACK  # as the measures compute it
    rows[10, rl.t] = at
    _, want = both(rl, rows, [11, 19], tol=0.1, rest=rest)
    assert want[0]["arrival_time"] == at
    _, want = both(rl, rows, [30], tol=0.1, rest=rest)
    assert want[0]["arrival_time"] == at
