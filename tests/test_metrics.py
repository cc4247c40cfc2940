"""Trial measures on rows whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from server.metrics import Metrics, from_rows


def rows_for(q: np.ndarray, u: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Rows for n robots with positions q (k, n, 2) and commands u (k, 2); z = robot 1."""
    k, n, _ = q.shape
    rows = np.zeros((k, 8 + 4 * n))
    rows[:, 0] = np.arange(k) * dt
    rows[:, 1:3] = q[:, 0]
    rows[:, 3:5] = u
    rows[:, 5 : 5 + 2 * n] = q.reshape(k, -1)
    return rows


def test_arrival_is_the_time_after_which_all_stay_inside() -> None:
    x = np.array([1.0, 0.5, 0.04, 0.2, 0.03, 0.02, 0.01, 0.0])  # leaves once, then stays
    q = np.stack([np.stack([x, np.zeros(8)], axis=1)] * 2, axis=1)
    m = from_rows(rows_for(q, np.zeros((8, 2))), 2, np.zeros(2), 0.05, 0.1)
    assert m["arrival_time"] == pytest.approx(0.4)
    assert m["final_max_error"] == 0.0


def test_no_arrival_when_the_end_is_outside() -> None:
    x = np.array([0.0, 0.0, 0.1])
    q = np.stack([x, np.zeros(3)], axis=1)[:, None, :]
    m = from_rows(rows_for(q, np.zeros((3, 2))), 1, np.zeros(2), 0.05, 0.1)
    assert m["arrival_time"] is None


def test_inside_from_the_start() -> None:
    q = np.zeros((4, 1, 2))
    assert (
        from_rows(rows_for(q, np.zeros((4, 2))), 1, np.zeros(2), 0.05, 0.1)["arrival_time"] == 0.0
    )


def test_input_measures_and_path_length() -> None:
    u = np.array([[0.1, 0], [0.1, 0], [-0.1, 0], [0.0, 0.0], [0.1, 0.0], [0.0005, 0.0]])
    x = np.cumsum(np.r_[0, 0.3, 0.4, 0, 0, 0])
    q = np.stack([x, np.zeros(6)], axis=1)[:, None, :]
    m = from_rows(rows_for(q, u), 1, np.zeros(2), 0.05, 0.1)
    assert m["input_integral"] == pytest.approx((0.1 * 4 + 0.0005) * 0.1)
    assert m["input_variation"] == pytest.approx(0.0 + 0.2 + 0.1 + 0.1 + 0.0995)
    assert m["input_reversals"] == 2  # +x to -x, -x to +x (the pause and the crawl ignored)
    assert m["path_length"] == pytest.approx([0.7])


def test_chunks_give_the_same_answers_as_one_pass() -> None:
    rng = np.random.default_rng(0)
    q = np.cumsum(rng.standard_normal((300, 3, 2)) * 0.01, axis=0)
    u = rng.standard_normal((300, 2)) * 0.1
    rows = rows_for(q, u)
    rows[:, -3] = rng.random(300)
    rows[:, -1] = rng.random(300)
    whole = from_rows(rows, 3, np.zeros(2), 0.05, 0.1)
    m = Metrics(3, np.zeros(2), 0.05, 0.1)
    for i in range(0, 300, 37):
        m.update(rows[i : i + 37])
    got = m.result()
    assert got.pop("path_length") == pytest.approx(whole.pop("path_length"))
    assert got == pytest.approx(whole)


def test_wrong_row_width_is_refused() -> None:
    with pytest.raises(ValueError, match=r"expected shape \(k, 20\)"):
        Metrics(3, np.zeros(2), 0.05, 0.1).update(np.zeros((4, 19)))
