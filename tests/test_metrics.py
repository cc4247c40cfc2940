"""Trial measures on rows whose answers are known."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from server.metrics import BatchMetrics, Metrics, from_rows
from server.rows import RowLayout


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


# -- z, boundaries, chunk edges, the empty trial, the energy balance --------------------------

Q_R = np.array([1.0, 2.0])


def test_z_arrival_and_final_errors_away_from_the_origin() -> None:
    """z (columns 1-2) and the robots (q) arrive at different times; q_r is not 0."""
    dt = 0.25
    z_off = np.array([3.0, 0.5, 0.0, 0.0, 0.0, 0.0])  # z in from t = 0.5
    q_off = np.array([3.0, 3.0, 3.0, 0.25, 0.0, 0.125])  # robots in from t = 0.75
    rows = np.zeros((6, 16))
    rows[:, 0] = np.arange(6) * dt
    rows[:, 1:3] = Q_R + np.stack([np.zeros(6), z_off], axis=1)  # z off along y
    rows[:, 5:7] = Q_R  # robot 1 at q_r throughout
    rows[:, 7:9] = Q_R + np.stack([q_off, np.zeros(6)], axis=1)  # robot 2 off along x
    m = from_rows(rows, 2, Q_R, 0.25, dt)
    assert m["z_arrival_time"] == 0.5
    assert m["arrival_time"] == 0.75  # robot 2 exactly on the tolerance at 0.75 is inside
    assert m["final_max_error"] == 0.125 and m["final_z_error"] == 0.0
    assert m["samples"] == 6 and m["duration"] == 1.5
    # ... and the same when the trial does not start at t = 0 (a resumed recording)
    later = rows.copy()
    later[:, 0] += 10.0
    m = from_rows(later, 2, Q_R, 0.25, dt)
    assert (m["arrival_time"], m["z_arrival_time"], m["duration"]) == (10.75, 10.5, 1.5)


def test_outside_at_the_end_by_z_or_by_a_robot() -> None:
    rows = np.zeros((3, 12))
    rows[:, 0] = [0.0, 0.5, 1.0]
    rows[:, 1:3] = rows[:, 5:7] = Q_R
    rows[2, 1] += 0.5  # z leaves in the last row only
    m = from_rows(rows, 1, Q_R, 0.25, 0.5)
    assert m["z_arrival_time"] is None and m["arrival_time"] == 0.0
    assert m["final_z_error"] == 0.5 and m["final_max_error"] == 0.0
    rows[2, 1] -= 0.5
    rows[1, 5] += 0.5  # a robot out in the middle row only
    m = from_rows(rows, 1, Q_R, 0.25, 0.5)
    assert m["arrival_time"] == 1.0 and m["z_arrival_time"] == 0.0


def test_chunk_edges_keep_the_last_row_and_the_last_direction() -> None:
    """Split so the last chunk has one row: its z and its command decide."""
    rows = np.zeros((4, 12))
    rows[:, 0] = np.arange(4) * 0.5
    rows[:, 1:3] = rows[:, 5:7] = Q_R
    rows[:, 3:5] = [[0.1, 0.0], [0.1, 0.0], [0.2, 0.0], [-0.1, 0.0]]
    rows[3, 2] += 1.0  # z out in the very last row
    rows[2, 1] += 1.0  # and out in the row before it
    m = Metrics(1, Q_R, 0.25, 0.5)
    m.update(rows[:2])
    m.update(rows[2:3])
    m.update(rows[3:])
    got = m.result()
    assert got["input_reversals"] == 1  # +x ... -x across the chunk edge
    assert got["z_arrival_time"] is None and got["final_z_error"] == 1.0
    assert got["samples"] == 4 and got["duration"] == 2.0
    m.update(rows[:0])  # an empty chunk changes nothing
    assert m.result() == got


def test_reversals_count_a_right_angle_once_and_ignore_slow_commands() -> None:
    u = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.0], [0.001, 0.0], [0.0011, 0.0]])
    q = np.zeros((5, 1, 2))
    m = from_rows(rows_for(q, u), 1, np.zeros(2), 0.05, 0.1)
    # +x -> +y: 90 degrees, not more; +y -> -x: 90; -x -> (0.001: too slow) -> +0.0011: reversal
    assert m["input_reversals"] == 1


def test_path_length_is_per_robot() -> None:
    q = np.zeros((3, 2, 2))
    q[1, 0] = [0.3, 0.4]  # robot 1 moves 0.5 and back
    q[2, 1] = [0.0, 2.0]  # robot 2 moves 2 at the end
    m = from_rows(rows_for(q, np.zeros((3, 2))), 2, np.zeros(2), 0.05, 0.1)
    assert m["path_length"] == pytest.approx([1.0, 2.0])


def test_passivity_excess_is_s_minus_s0_minus_w() -> None:
    """S = S_rob + S_ch (columns -3, -2); W is column -1; S[0] is the first row's."""
    rows = np.zeros((4, 12))
    rows[:, -3] = [1.0, 0.5, 0.75, 0.25]
    rows[:, -2] = [0.5, 0.5, 0.25, 2.0]
    rows[:, -1] = [0.0, -0.25, 0.0, 0.5]
    m = Metrics(1, Q_R, 0.25, 0.1)
    m.update(rows[:2])
    m.update(rows[2:])
    # S = 1.5, 1, 1, 2.25, so S - S0 - W = 0, -0.25, -0.5, 0.25 (S0 from the first chunk)
    assert m.result()["passivity_excess"] == 0.25


def test_an_empty_trial_has_no_measures() -> None:
    got = Metrics(2, Q_R, 0.25, 0.1).result()
    assert got["samples"] == 0 and got["duration"] == 0.0
    assert got["arrival_time"] is None and got["z_arrival_time"] is None
    assert got["final_max_error"] is None and got["final_z_error"] is None
    assert got["passivity_excess"] is None
    assert got["path_length"] == [0.0, 0.0]
    assert (got["input_integral"], got["input_variation"], got["input_reversals"]) == (0, 0, 0)


def test_exactly_on_the_tolerance_is_inside_for_z_and_for_the_last_row() -> None:
    rows = np.zeros((3, 12))
    rows[:, 0] = [0.0, 0.5, 1.0]
    rows[:, 1:3] = rows[:, 5:7] = Q_R
    rows[1, 1] += 0.25  # z on the tolerance in the middle
    rows[2, 2] += 0.25  # z and the robot on it in the last row
    rows[2, 6] += 0.25
    m = from_rows(rows, 1, Q_R, 0.25, 0.5)
    assert (m["arrival_time"], m["z_arrival_time"]) == (0.0, 0.0)


def test_a_one_sample_trial_inside_has_arrived() -> None:
    rows = np.zeros((1, 12))
    rows[0, 0] = 2.0
    rows[0, 1:3] = rows[0, 5:7] = Q_R
    m = from_rows(rows, 1, Q_R, 0.25, 0.5)
    assert (m["arrival_time"], m["z_arrival_time"], m["samples"]) == (2.0, 2.0, 1)


def test_a_command_exactly_at_the_reversal_speed_does_not_count() -> None:
    u = np.array([[0.1, 0.0], [-0.001, 0.0], [0.1, 0.0]])
    m = from_rows(rows_for(np.zeros((3, 1, 2)), u), 1, np.zeros(2), 0.05, 0.1)
    assert m["input_reversals"] == 0


# -- a moving reference (issue 12): q_r(t) from the rows' qr columns -----------------------


def moving_rows(x: np.ndarray, qr_x: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Rows of one robot at (x, 0) with the reference at (qr_x, 0), laid out with qr."""
    rl = RowLayout(1, ("qr",))
    k = len(x)
    rows = np.zeros((k, rl.width))
    rows[:, rl.t] = np.arange(k) * dt
    rows[:, rl.z] = np.stack([x, np.zeros(k)], axis=1)
    rows[:, rl.q] = rows[:, rl.z]
    rows[:, rl.qr] = np.stack([qr_x, np.zeros(k)], axis=1)
    return rows


def test_errors_are_against_the_reference_of_each_row() -> None:
    x = np.array([0.0, 0.0, 0.5, 1.0, 1.0])
    qr = np.array([0.0, 1.0, 1.0, 1.0, 1.0])  # a jump at t = 0.1
    m = from_rows(moving_rows(x, qr), RowLayout(1, ("qr",)), np.zeros(2), 0.05, 0.1, rest=0.1)
    assert m["arrival_time"] == pytest.approx(0.3)
    assert m["final_max_error"] == 0.0 and m["final_z_error"] == 0.0
    assert m["tracking_rms"] == pytest.approx(np.sqrt((1.0 + 0.25) / 5))
    # against the fixed q_r = 0 the same robot never arrives
    qr_cols = RowLayout(1, ("qr",)).qr
    assert qr_cols is not None
    plain = np.delete(moving_rows(x, qr), np.r_[qr_cols], axis=1)
    fixed = from_rows(plain, 1, np.zeros(2), 0.05, 0.1)
    assert fixed["arrival_time"] is None


def test_arrival_is_measured_from_the_final_rest() -> None:
    rl = RowLayout(1, ("qr",))
    x = np.zeros(10)
    rows = moving_rows(x, np.zeros(10))  # at q_r all along
    assert from_rows(rows, rl, np.zeros(2), 0.05, 0.1, rest=0.0)["arrival_time"] == 0.0
    assert from_rows(rows, rl, np.zeros(2), 0.05, 0.1, rest=0.5)["arrival_time"] == 0.5
    # a rest time a hair past a tick is that tick (the steps' rule, STEP_SLACK)
    assert from_rows(rows, rl, np.zeros(2), 0.05, 0.1, rest=0.3 + 1e-10)["arrival_time"] == (
        pytest.approx(0.3)
    )
    # later arrivals win over the rest
    late = moving_rows(np.r_[np.ones(7), np.zeros(3)], np.zeros(10))
    assert from_rows(late, rl, np.zeros(2), 0.05, 0.1, rest=0.2)["arrival_time"] == (
        pytest.approx(0.7)
    )
    # no sample at rest: no arrival (a multisine never rests)
    for rest in (0.95, float("inf")):
        got = from_rows(rows, rl, np.zeros(2), 0.05, 0.1, rest=rest)
        assert got["arrival_time"] is None and got["z_arrival_time"] is None


def test_the_rest_is_found_across_chunks() -> None:
    rl = RowLayout(1, ("qr",))
    x = np.r_[np.ones(4), np.zeros(26)]
    rows = moving_rows(x, np.zeros(30))
    whole = from_rows(rows, rl, np.zeros(2), 0.05, 0.1, rest=1.75)
    m = Metrics(rl, np.zeros(2), 0.05, 0.1, rest=1.75)
    for a in range(0, 30, 7):
        m.update(rows[a : a + 7])
    assert m.result() == whole
    assert whole["arrival_time"] == pytest.approx(1.8)


def test_tracking_rms_of_a_fixed_reference_is_the_rms_of_z_minus_q_r() -> None:
    q = np.zeros((4, 1, 2))
    q[:, 0, 0] = [0.0, 0.3, 0.4, 0.0]
    m = from_rows(rows_for(q, np.zeros((4, 2))), 1, np.array([0.0, 0.0]), 0.05, 0.1)
    assert m["tracking_rms"] == pytest.approx(np.sqrt((0.09 + 0.16) / 4))
    assert Metrics(1, np.zeros(2), 0.05, 0.1).result()["tracking_rms"] is None


def _by_reductions(rows: np.ndarray, n: int, q_r: np.ndarray, dt: float) -> dict[str, object]:
    """The measures that sum squares, as numpy's reductions over the x, y axis give them
    (how Metrics computed them before it spelled the sums out)."""
    rl = RowLayout(n, ("qr",))
    q, qr = rl.positions(rows), rows[:, rl.qr]
    err = np.sqrt(((q - qr[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    zsq = ((rows[:, rl.z] - qr) ** 2).sum(axis=1)
    u = rows[:, rl.u_h]
    speed = np.sqrt((u * u).sum(axis=1))
    sig = u[speed > 1e-3]
    return {
        "final_max_error": float(err[-1]),
        "tracking_rms": float(np.sqrt(float(zsq.sum()) / len(rows))),
        "input_integral": float(speed.sum()) * dt,
        "input_variation": float(np.sqrt((np.diff(u, axis=0) ** 2).sum(axis=1)).sum()),
        "path_length": np.sqrt((np.diff(q, axis=0) ** 2).sum(axis=2)).sum(axis=0).tolist(),
        "input_reversals": int(((sig[1:] * sig[:-1]).sum(axis=1) < 0).sum()),
    }


@pytest.mark.parametrize("seed", range(6))
def test_sums_of_squares_are_the_reductions_to_the_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, k = int(rng.integers(1, 8)), int(rng.integers(2, 400))
    rl = RowLayout(n, ("qr",))
    rows = rng.normal(0.0, 1.0, (k, rl.width)) * 10.0 ** rng.integers(-4, 2)
    rows[:, rl.t] = np.arange(k) * 0.01
    m = Metrics(rl, np.zeros(2), 0.05, 0.01)
    m.update(rows)
    got, want = m.result(), _by_reductions(rows, n, np.zeros(2), 0.01)
    assert {key: got[key] for key in want} == want


def _batch_rows(rng: np.random.Generator, n: int, k: int, trials: int) -> np.ndarray:
    rl = RowLayout(n, ("qr",))
    rows = rng.normal(0.0, 0.5, (k, rl.width, trials))
    rows[:, rl.t] = (np.arange(k) * 0.01)[:, None]
    rows[:, rl.u_h] *= rng.random((k, 2, trials)) < 0.4  # some commands at rest
    rows[: k // 2, rl.q] = 0.3  # some trials inside the tolerance, then not
    return rows


@pytest.mark.parametrize("seed", range(4))
def test_a_batch_of_trials_measures_each_as_it_would_alone(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, k, trials = int(rng.integers(1, 7)), int(rng.integers(2, 300)), int(rng.integers(2, 6))
    rl = RowLayout(n, ("qr",))
    rows = _batch_rows(rng, n, k, trials)
    tol, rest = rng.choice([0.05, 0.5, 2.0], trials), rng.choice([0.0, 0.3, 9.0], trials)
    batch = BatchMetrics(rl, np.zeros((trials, 2)), tol, 0.01, rest)
    alone = [Metrics(rl, np.zeros(2), float(tol[i]), 0.01, float(rest[i])) for i in range(trials)]
    cuts = sorted({0, k, *rng.integers(0, k, 3).tolist()})
    for a, b in itertools.pairwise(cuts):
        batch.update(rows[a:b])
        for i, m in enumerate(alone):
            m.update(np.ascontiguousarray(rows[a:b, :, i]))
    for i, m in enumerate(alone):
        want, got = m.result(), batch.result(i)
        assert list(got) == list(want)
        for key, w in want.items():
            if isinstance(w, float):
                assert got[key] == pytest.approx(w, rel=1e-12, abs=1e-15), key
            elif isinstance(w, list):
                assert got[key] == pytest.approx(w, rel=1e-12), key
            else:
                assert got[key] == w, key
    assert batch.results() == [batch.result(i) for i in range(trials)]
    assert Metrics.trial(batch, trials - 1).result() == batch.result(trials - 1)


def test_a_batch_names_the_shape_it_expects_and_a_trial_of_it_takes_no_rows() -> None:
    batch = BatchMetrics(2, np.zeros((3, 2)), 0.05, 0.1)
    with pytest.raises(ValueError, match=r"expected shape \(k, 16, 3\) for 2 robots and 3 trials"):
        batch.update(np.zeros((4, 16, 2)))
    with pytest.raises(ValueError, match=r"expected shape \(k, 16, 3\).*got \(4, 16\)"):
        batch.update(np.zeros((4, 16)))
    view = Metrics.trial(batch, 1)
    with pytest.raises(ValueError, match="trial 1 of a batch of 3 takes its rows through"):
        view.update(np.zeros((4, 16)))
    for bad in (-1, 3):
        with pytest.raises(IndexError, match=rf"i must be in \[0, 3\), got {bad}"):
            Metrics.trial(batch, bad)
    batch.update(np.zeros((0, 16, 3)))
    assert batch.result(0)["samples"] == 0 and batch.result(2)["arrival_time"] is None


def test_a_fixed_reference_is_at_rest_from_the_first_sample() -> None:
    # The default rest is 0: inside from the start arrives at the first sample, not later.
    q = np.zeros((30, 1, 2))
    m = Metrics(1, np.zeros(2), 0.05, 0.1)
    m.update(rows_for(q, np.zeros((30, 2))))
    assert m.result()["arrival_time"] == 0.0


def test_a_sample_exactly_at_the_rest_less_the_slack_is_at_rest() -> None:
    from server.reference import STEP_SLACK
    from server.rows import RowLayout

    rl = RowLayout(1, ("qr",))
    rest = 1.0
    at = rest - STEP_SLACK  # the first time that counts as at rest
    rows = moving_rows(np.zeros(6), np.zeros(6))
    rows[:, 0] = [0.8, 0.9, at, 1.1, 1.2, 1.3]
    # ... as the last row of a chunk, and inside a chunk
    for cut in (3, 6):
        m = Metrics(rl, np.zeros(2), 0.05, 0.1, rest=rest)
        m.update(rows[:cut])
        m.update(rows[cut:])
        assert m.result()["arrival_time"] == at, cut


def test_a_chunk_that_ends_at_the_rest_finds_it() -> None:
    from server.rows import RowLayout

    rl = RowLayout(1, ("qr",))
    rows = moving_rows(np.zeros(20), np.zeros(20))  # t = 0, 0.1, ... all inside
    m = Metrics(rl, np.zeros(2), 0.05, 0.1, rest=float(rows[10, 0]))
    m.update(rows[:11])  # ends exactly at the rest
    m.update(rows[11:])
    assert m.result()["arrival_time"] == rows[10, 0]


def test_a_batch_without_a_rest_is_at_rest_from_the_first_sample() -> None:
    q = np.zeros((30, 1, 2))
    rows = rows_for(q, np.zeros((30, 2)))
    b = BatchMetrics(1, np.zeros((2, 2)), 0.05, 0.1)
    b.update(np.stack([rows, rows], axis=2))
    assert b.result(0)["arrival_time"] == 0.0 and b.result(1)["arrival_time"] == 0.0


def test_a_trial_of_a_batch_is_that_trial_and_its_index_is_checked() -> None:
    u = np.zeros((5, 2))
    inside = rows_for(np.zeros((5, 1, 2)), u)
    outside = rows_for(np.ones((5, 1, 2)), u)
    b = BatchMetrics(1, np.zeros((2, 2)), 0.05, 0.1)
    b.update(np.stack([inside, outside], axis=2))
    assert Metrics.trial(b, 0).result()["arrival_time"] == 0.0
    assert Metrics.trial(b, 1).result()["arrival_time"] is None
    for i in (-1, 2):
        with pytest.raises(IndexError) as err:
            Metrics.trial(b, i)
        assert str(err.value) == f"Metrics.trial: i must be in [0, 2), got {i}"
    with pytest.raises(ValueError) as wrong:
        Metrics.trial(b, 1).update(inside)
    assert str(wrong.value) == (
        "Metrics.update: trial 1 of a batch of 2 takes its rows through BatchMetrics.update"
    )


def test_the_last_direction_carries_over_chunks_from_their_first_row_and_past_quiet_ones() -> None:
    # Trial 0: the only fast command of chunk 1 is its first row; trial 1: fast, then a
    # chunk without any while trial 2 has one; 0 and 1 then reverse: one reversal each.
    fwd, back, rest = [1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]
    u0 = np.array([fwd, rest, rest, rest, rest, rest, back, back])
    u1 = np.array([fwd, fwd, rest, rest, rest, rest, back, back])
    u2 = np.array([rest, rest, rest, rest, fwd, rest, rest, rest])
    q = np.zeros((8, 1, 2))
    rows = np.stack([rows_for(q, u) for u in (u0, u1, u2)], axis=2)
    b = BatchMetrics(1, np.zeros((3, 2)), 0.05, 0.1)
    for a, z in ((0, 3), (3, 6), (6, 8)):
        b.update(rows[a:z])
    assert [b.result(i)["input_reversals"] for i in range(3)] == [1, 1, 0]
    whole = BatchMetrics(1, np.zeros((3, 2)), 0.05, 0.1)
    whole.update(rows)
    assert [whole.result(i)["input_reversals"] for i in range(3)] == [1, 1, 0]
