"""The participant's command rules without a server: rate limit (exact counts with an
injected clock), burst, clamp (diagonals by the Euclidean norm), dead-man (exact at the
boundary), drop counts and the flood detector."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from server.command import (
    BURST_MIN,
    BURST_SECONDS,
    FLOOD_SECONDS,
    REPORT_PERIOD,
    CommandGate,
    Flood,
    TokenBucket,
    applied,
    flood_limit,
)
from server.speed import cap, cap_rows


def _send(gate: CommandGate, rate_hz: float, seconds: float) -> list[int]:
    """Send at rate_hz for seconds (injected clock); accepted commands per whole second."""
    per_second = [0] * math.ceil(seconds)
    n = round(rate_hz * seconds)
    for i in range(n):
        now = i / rate_hz
        if gate.offer(i, (0.01, 0.0), now, vmax=1.0).status == "ok":
            per_second[int(now)] += 1
    return per_second


@pytest.mark.parametrize(("rate", "send_hz"), [(20.0, 100.0), (100.0, 1000.0), (30.0, 60.0)])
def test_the_rate_limit_accepts_exactly_the_rate(rate: float, send_hz: float) -> None:
    gate = CommandGate(rate, deadman=0.25)
    burst = max(BURST_MIN, rate * BURST_SECONDS)
    per_second = _send(gate, send_hz, 10.0)
    # The first second: the full bucket, then one token every 1/rate s after the burst is
    # spent; every later second: exactly the rate.
    first = int(burst) + int(rate) - 1
    assert per_second == [first] + [int(rate)] * 9, per_second
    assert gate.dropped_total == round(send_hz * 10) - sum(per_second)


def test_a_burst_is_exactly_the_allowance() -> None:
    for rate, expected in [(100.0, 10), (20.0, 2), (1000.0, 100), (1.0, 2)]:
        gate = CommandGate(rate, deadman=0.25)
        took = [gate.offer(i, (0.1, 0.0), 5.0, vmax=1.0).status for i in range(500)]
        assert took.count("ok") == expected, (rate, took.count("ok"))
        assert set(took[expected:]) == {"rate-limited"}


def test_a_slow_sender_is_never_limited() -> None:
    gate = CommandGate(20.0, deadman=0.25)
    assert _send(gate, 20.0, 5.0) == [20] * 5
    assert gate.dropped_total == 0


def test_the_bucket_refills_at_its_rate_not_faster() -> None:
    bucket = TokenBucket(rate=10.0, burst=1.0)
    assert bucket.take(0.0)
    assert not bucket.take(0.0999)
    assert bucket.take(0.1)
    assert not bucket.take(0.1)
    # A clock that steps back (never on a monotonic clock) refills nothing.
    assert not bucket.take(0.05)
    with pytest.raises(ValueError, match="rate > 0 and burst >= 1"):
        TokenBucket(0.0, 1.0)


def test_clamp_is_by_the_euclidean_norm() -> None:
    gate = CommandGate(100.0, deadman=0.25)
    v = gate.offer(1, (1.0, 1.0), 0.0, vmax=0.2)
    assert v.status == "clamped"
    assert math.hypot(*v.u_h) == pytest.approx(0.2, rel=1e-15)
    assert v.u_h[0] == v.u_h[1] == pytest.approx(0.2 / math.sqrt(2), rel=1e-15)
    # Not L1 (0.1, 0.1), not per component (0.2, 0.2).
    assert v.u_h[0] > 0.14
    ok = gate.offer(2, (0.1, 0.1), 1.0, vmax=0.2)
    assert ok.status == "ok" and ok.u_h == (0.1, 0.1)
    assert gate.offer(3, (0.12, -0.16), 2.0, vmax=0.2).status == "ok"  # exactly 0.2


def test_one_speed_cap_for_commands_and_robots() -> None:
    u = np.array([[1.0, 1.0], [0.1, 0.0], [-3.0, 4.0]])
    capped = cap_rows(u, 0.5)
    for row, out in zip(u, capped, strict=True):
        assert tuple(out) == pytest.approx(cap(float(row[0]), float(row[1]), 0.5), rel=1e-15)
    assert np.hypot(capped[0, 0], capped[0, 1]) == pytest.approx(0.5)
    slow = np.array([[0.1, 0.1]])
    assert cap_rows(slow, 0.5) is slow  # nothing over: no copy


def test_the_dead_man_is_exact_at_its_boundary() -> None:
    gate = CommandGate(100.0, deadman=0.25)
    assert gate.current(0.0) == (0.0, 0.0, -1, False)  # no command yet: not stale
    gate.offer(7, (0.1, -0.05), 1.0, vmax=1.0)
    assert gate.current(1.0) == (0.1, -0.05, 7, False)
    assert gate.current(1.25) == (0.1, -0.05, 7, False)  # exactly deadman old: still applied
    assert gate.current(math.nextafter(1.25, 2.0)) == (0.0, 0.0, 7, True)
    gate.zero()
    assert gate.current(1.0) == (0.0, 0.0, 7, False)  # an estop's zero is not stale
    gate.reset()
    assert gate.current(1.0) == (0.0, 0.0, -1, False)


def test_applied_is_the_dead_man_rule_and_says_when_it_zeroed() -> None:
    cmd = (0.1, -0.05, 7, 1.0)
    assert applied(cmd, 1.0, 0.25) == (0.1, -0.05, 7, False)
    assert applied(cmd, 1.25, 0.25) == (0.1, -0.05, 7, False)  # exactly deadman old
    assert applied(cmd, math.nextafter(1.25, 2.0), 0.25) == (0.0, 0.0, 7, True)
    assert applied(cmd, 0.5, 0.25) == (0.1, -0.05, 7, False)  # received "after" now
    assert applied((0.1, 0.0, 3, -math.inf), 1.0, 0.25) == (0.0, 0.0, 3, False)  # estop, none
    assert applied((0.1, 0.0, 3, 0.0), 1e9, math.inf) == (0.1, 0.0, 3, False)


def test_the_gate_gives_its_raw_command() -> None:
    gate = CommandGate(100.0, deadman=0.25)
    assert gate.command == (0.0, 0.0, -1, -math.inf)
    gate.offer(2, (3.0, 4.0), 1.5, vmax=1.0)
    assert gate.command == pytest.approx((0.6, 0.8, 2, 1.5))
    gate.zero()
    assert gate.command == (0.0, 0.0, 2, -math.inf)


def test_ignored_commands_change_nothing() -> None:
    gate = CommandGate(100.0, deadman=0.25)
    v = gate.offer(1, (0.1, 0.0), 0.0, vmax=1.0, human=False)
    assert v.status == "ignored" and v.u_h == (0.0, 0.0)
    assert gate.current(0.0) == (0.0, 0.0, -1, False)


def test_drops_are_counted_and_reported_once_a_period() -> None:
    gate = CommandGate(20.0, deadman=0.25)
    reports: list[tuple[float, int]] = []
    for i in range(1000):  # 100 Hz for 10 s
        now = i / 100
        gate.offer(i, (0.01, 0.0), now, vmax=1.0)
        n = gate.drops_due(now)
        if n:
            reports.append((now, n))
    last = gate.drops(10.0)
    assert sum(n for _, n in reports) + last == gate.dropped_total == 1000 - 201
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(reports)]
    assert all(g >= REPORT_PERIOD - 1e-9 for g in gaps), gaps
    assert len(reports) == 9
    assert gate.drops(10.0) == 0


def _reader(flood: Flood, send_hz: float, seconds: float) -> tuple[int, float | None]:
    """A client that would send at send_hz, read as the websocket layer reads it (waiting
    when told): messages read, and when the flood was found (None: never)."""
    now, read = 0.0, 0
    while now < seconds:
        wait = flood.arrive(now)
        if flood.flooding:
            return read, now
        read += 1
        now += max(wait, 1.0 / send_hz)
    return read, None


def test_a_flood_is_read_at_the_limit_then_closed() -> None:
    limit = flood_limit(100.0)
    assert limit == 400.0 and flood_limit(1.0) == 200.0
    read, found = _reader(Flood(limit), send_hz=1e6, seconds=10.0)
    # Exactly the limit read in each full window, then found at the start of the next.
    assert found == pytest.approx(float(FLOOD_SECONDS))
    assert read == FLOOD_SECONDS * 400
    assert "400 messages/s or more for 3 s" in Flood(limit).reason()


def test_the_read_budget_waits_until_the_window_ends() -> None:
    flood = Flood(4.0, seconds=2)
    assert [flood.arrive(0.1 * i) for i in range(3)] == [0.0, 0.0, 0.0]
    assert flood.arrive(0.3) == pytest.approx(0.7)  # the 4th of the window
    assert flood.arrive(1.0) == 0.0 and not flood.flooding  # one full window so far
    for i in range(3):
        flood.arrive(1.0 + 0.01 * i)
    assert flood.arrive(2.0) == 0.0 and flood.flooding  # two full windows in a row


def test_a_flood_that_pauses_starts_over_and_a_steady_client_is_never_closed() -> None:
    flood = Flood(100.0, seconds=2)
    for i in range(100):  # one full window
        flood.arrive(i / 100)
    for i in range(5):  # then a silent window, a few messages
        flood.arrive(2.5 + i * 0.1)
        assert not flood.flooding
    # Just under the limit for a minute: never waits, never closed.
    read, found = _reader(Flood(400.0), send_hz=399.0, seconds=60.0)
    assert found is None and read >= 399 * 60


def test_a_dropped_command_is_zero() -> None:
    gate = CommandGate(1.0, deadman=0.25)
    assert [gate.offer(i, (0.1, 0.2), 0.0, vmax=1.0).status for i in range(2)] == ["ok"] * 2
    dropped = gate.offer(2, (0.3, -0.4), 0.0, vmax=1.0)
    assert (dropped.status, dropped.u_h) == ("rate-limited", (0.0, 0.0))
    assert gate.current(0.0) == (0.1, 0.2, 1, False)  # the last accepted command still applies


def test_a_report_is_due_exactly_a_period_after_the_first_drop() -> None:
    gate = CommandGate(1.0, deadman=0.25)
    assert gate.drops(0.0) == 0  # a report with nothing dropped opens no period
    for i in range(3):  # burst of 2, then one drop at t = 5
        gate.offer(i, (0.1, 0.0), 5.0, vmax=1.0)
    assert gate.drops_due(5.0) == 0
    assert gate.drops_due(5.0 + REPORT_PERIOD / 2) == 0
    assert gate.drops_due(5.0 + REPORT_PERIOD) == 1  # exactly one period: due
    assert gate.drops_due(5.0 + 2 * REPORT_PERIOD) == 0  # nothing new


@pytest.mark.parametrize("last", ["drops_due", "drops"])
def test_the_next_report_is_a_period_after_the_last_report(last: str) -> None:
    """A sustained flood is reported once a period, counted from the last report (a
    disconnect's report too), not from the next drop after it."""
    gate = CommandGate(1.0, deadman=0.25)
    for i in range(3):
        gate.offer(i, (0.1, 0.0), 0.0, vmax=1.0)
    assert getattr(gate, last)(1.0) == 1
    gate.offer(3, (0.1, 0.0), 1.0, vmax=1.0)  # the refilled token
    gate.offer(4, (0.1, 0.0), 1.5, vmax=1.0)  # dropped half a period after the report
    assert gate.drops_due(1.5) == 0
    assert gate.drops_due(2.0) == 1


def test_an_emergency_stop_zeroes_the_command_at_once() -> None:
    gate = CommandGate(100.0, deadman=0.25)
    gate.offer(3, (0.2, -0.1), 1.0, vmax=1.0)
    gate.zero()
    assert gate.current(1.0) == (0.0, 0.0, 3, False)
    gate.offer(4, (0.05, 0.0), 1.1, vmax=1.0)  # the next command applies again
    assert gate.current(1.1) == (0.05, 0.0, 4, False)


def test_a_bucket_needs_a_finite_rate_and_burst() -> None:
    for rate, burst in [(math.inf, 2.0), (1.0, math.inf), (1.0, 0.5), (-1.0, 2.0)]:
        with pytest.raises(ValueError, match="rate > 0 and burst >= 1"):
            TokenBucket(rate, burst)


def test_a_window_after_a_silent_one_starts_at_its_first_message() -> None:
    """After a whole second without a message, the next message opens a new one-second
    window: its budget waits until that window ends."""
    for first in (2.0, 2.5):  # exactly two windows after the start, and within the third
        flood = Flood(4.0, seconds=2)
        for i in range(4):  # a full window [0, 1)
            flood.arrive(0.1 * i)
        waits = [flood.arrive(first + 0.1 * i) for i in range(4)]
        assert waits[:3] == [0.0, 0.0, 0.0]
        assert waits[3] == pytest.approx(0.7), (first, waits)


def test_a_run_of_full_windows_is_broken_by_one_that_is_not_full() -> None:
    flood = Flood(4.0, seconds=2)
    for start, count in [(0.0, 4), (1.0, 2), (2.0, 4)]:  # full, not full, full
        for i in range(count):
            flood.arrive(start + 0.1 * i)
    flood.arrive(3.0)
    assert not flood.flooding  # one full window in a row, not two
    for i in range(1, 4):
        flood.arrive(3.0 + 0.1 * i)
    flood.arrive(4.0)
    assert flood.flooding  # [2, 3) and [3, 4) full


def test_a_run_of_full_windows_is_broken_by_a_silent_one() -> None:
    flood = Flood(4.0, seconds=2)
    for start in (0.0, 2.5):  # full, silent [1, 2), full from 2.5
        for i in range(4):
            flood.arrive(start + 0.1 * i)
    flood.arrive(3.5)
    assert not flood.flooding


def test_the_close_reason_names_the_limit_and_fits_a_close_frame() -> None:
    reason = Flood(flood_limit(1e6), FLOOD_SECONDS).reason()
    assert "FLOOD_FACTOR x command_rate" in reason
    assert len(reason.encode()) <= 123
