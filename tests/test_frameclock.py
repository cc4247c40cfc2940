"""The display clock (server/frameclock.py): the frames' grid, the skip after a long
stall, and the looks again for a tick that lands late; on made-up times, no loop."""

from __future__ import annotations

import asyncio

import pytest

from server.frameclock import FrameClock, _wake, sleep_until


def test_frames_are_due_on_a_grid_of_the_period_whenever_the_clock_starts() -> None:
    for start in (10.0001, 10.013, 10.0199):
        clock = FrameClock(0.02, 0.005)
        at = clock.next(start)
        assert at == pytest.approx(10.02) and clock.i == 501
        assert clock.looked(True, at) is None
        assert clock.next(at) == pytest.approx(10.04)


def test_a_frame_late_by_less_than_a_period_goes_at_once_and_more_skips_ahead() -> None:
    clock = FrameClock(0.02, 0.005)
    clock.next(1.0)  # frame 51 due at 1.02
    assert clock.next(1.05) is None  # frame 52 (1.04) is 10 ms late: at once
    assert clock.i == 52 and clock.late == 0
    assert clock.next(1.125) is None  # frame 53 (1.06) is 65 ms late: 3 periods missed
    assert clock.i == 56 and clock.late == 3
    assert clock.next(1.125) == pytest.approx(1.14)  # back on the grid


def test_a_frame_without_a_new_tick_looks_again_only_while_the_trial_ticks() -> None:
    clock = FrameClock(0.02, 0.006)
    at = clock.next(1.0)  # frame 51, due at 1.02
    assert at is not None
    assert clock.looked(True, at) is None  # ticking
    at = clock.next(at)  # frame 52, due at 1.04
    assert at == pytest.approx(1.04)
    again = clock.looked(False, at)  # no new tick: again 6 ms later
    assert again == pytest.approx(1.046) and clock.idle == 0
    assert clock.looked(True, again) is None  # it landed: no frame lost
    assert clock.idle == 0
    at = clock.next(again)  # frame 53, due at 1.06
    assert at is not None
    looks = [at]
    while (nxt := clock.looked(False, looks[-1])) is not None:
        looks.append(nxt)
    # Every 6 ms while more than 6 ms are left before frame 54 (1.08).
    assert looks == pytest.approx([1.06, 1.066, 1.072, 1.078]) and clock.idle == 1
    at = clock.next(looks[-1])  # paused, say: one look a period, counted no more
    assert at is not None
    assert clock.looked(False, at) is None and clock.idle == 1


def test_no_look_again_when_the_next_frame_is_due_first() -> None:
    clock = FrameClock(0.02, 0.005)
    at = clock.next(1.0)
    assert at is not None
    clock.looked(True, at)
    at = clock.next(at)  # due at 1.04, the next at 1.06
    assert at is not None
    assert clock.looked(False, 1.0551) is None  # 4.9 ms left: less than a retry
    assert clock.idle == 1
    assert clock.next(1.059) == pytest.approx(1.06)
    clock.looked(True, 1.06)  # ticking again
    assert clock.next(1.06) == pytest.approx(1.08)  # the next after it at 1.10
    assert clock.looked(False, 1.0949) == pytest.approx(1.0999)  # 5.1 ms left


def test_sleep_until_wakes_at_that_time_and_a_cancelled_sleep_leaves_no_timer() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        when = loop.time() + 0.02
        await sleep_until(loop, when)
        assert loop.time() >= when
        before = len(loop._scheduled)  # type: ignore[attr-defined]
        sleeping = asyncio.ensure_future(sleep_until(loop, loop.time() + 60))
        await asyncio.sleep(0)
        assert len(loop._scheduled) == before + 1  # type: ignore[attr-defined]
        sleeping.cancel()
        with pytest.raises(asyncio.CancelledError):
            await sleeping
        assert all(h.cancelled() for h in loop._scheduled[before:])  # type: ignore[attr-defined]

    asyncio.run(run())


def test_a_wake_after_a_cancel_is_no_error() -> None:
    async def run() -> None:
        loop = asyncio.get_running_loop()
        gone: asyncio.Future[None] = loop.create_future()
        gone.cancel()
        _wake(gone)  # the timer fired as the sleeper was cancelled
        woken: asyncio.Future[None] = loop.create_future()
        _wake(woken)
        assert woken.done() and woken.result() is None

    asyncio.run(run())


# Binary fractions below: the boundaries are exact.


def test_a_frame_exactly_on_time_goes_at_once_and_exactly_a_period_late_is_not_skipped() -> None:
    clock = FrameClock(0.25, 0.125)
    assert clock.next(1.0) == 1.25  # frame 5
    assert clock.next(1.5) is None  # frame 6, due at 1.5: at once, no sleep
    assert clock.next(2.0) is None  # frame 7 (1.75) exactly a period late: not skipped
    assert clock.i == 7 and clock.late == 0
    assert clock.next(2.75) is None  # frame 8 (2.0) is 0.75 late: 8-10 skipped, 11 is due
    assert clock.i == 11 and clock.late == 3
    assert clock.next(3.5) is None  # frame 12 (3.0) is 0.5 late: 12 and 13 skipped
    assert clock.i == 14 and clock.late == 5


def test_a_look_again_needs_more_than_a_retry_left() -> None:
    clock = FrameClock(0.25, 0.125)
    clock.next(1.0)  # frame 5 due 1.25, frame 6 at 1.5
    assert clock.looked(True, 1.25) is None
    assert clock.looked(False, 1.375) is None  # exactly a retry left: no look
    assert clock.idle == 1


def test_a_clock_that_never_saw_a_tick_looks_once_and_counts_nothing() -> None:
    clock = FrameClock(0.25, 0.125)  # a trial not started yet
    for now in (1.0, 1.25, 1.5):
        clock.next(now)
        assert clock.looked(False, now) is None
    assert clock.idle == 0


def test_a_look_before_the_first_frame_is_a_mistake_that_says_so() -> None:
    with pytest.raises(AssertionError, match=r"^next\(\) before looked\(\)$"):
        FrameClock(0.25, 0.125).looked(False, 1.0)


def test_a_clock_with_slack_sends_a_frame_up_to_that_many_periods_late_and_skips_beyond() -> None:
    clock = FrameClock(0.02, 0.005, slack=2)  # the participant's
    clock.next(1.0)  # frame 51 due at 1.02
    assert clock.next(1.075) is None  # frame 52 (1.04) is 35 ms late: it still goes
    assert clock.i == 52 and clock.late == 0
    assert clock.next(1.075) is None  # frame 53 (1.06) 15 ms late: at once too
    assert clock.i == 53 and clock.late == 0
    assert clock.next(1.185) is None  # frame 54 (1.08) 105 ms late: to frame 58 (45 ms)
    assert clock.i == 58 and clock.late == 4
    assert clock.next(1.185) is None and clock.i == 59  # (1.18) 5 ms late
    assert clock.next(1.185) == pytest.approx(1.20)  # back on the grid
    exact = FrameClock(0.02, 0.005, slack=2)
    exact.next(1.0)
    assert exact.next(1.0799) is None and exact.i == 52 and exact.late == 0  # just under 2


def test_a_clock_with_slack_looks_again_for_its_tick_past_the_next_deadline() -> None:
    clock = FrameClock(0.02, 0.005, slack=2)
    clock.next(1.0)
    clock.looked(True, 1.02)  # frame 51 had its tick: the trial ticks
    clock.next(1.02)  # frame 52 due at 1.04
    assert clock.looked(False, 1.04) == pytest.approx(1.045)
    assert clock.looked(False, 1.06) == pytest.approx(1.065)  # past frame 53's deadline
    assert clock.looked(False, 1.0751) is None  # less than a retry before 1.08: given up
    assert clock.idle == 1
    with pytest.raises(ValueError, match="slack: expected at least 1 period, got 0"):
        FrameClock(0.02, 0.005, slack=0)


def test_after_a_look_the_next_look_is_the_retry_or_the_next_deadline() -> None:
    clock = FrameClock(0.02, 0.005)
    assert clock.after(None, 1.0) == pytest.approx(1.02)  # the first: no look yet
    assert clock.after(True, 1.02) == pytest.approx(1.04)
    assert clock.after(False, 1.04) == pytest.approx(1.045)  # no tick: again
    assert clock.after(False, 1.0551) == pytest.approx(1.06)  # given up: the next frame
    assert clock.after(True, 1.085) == pytest.approx(1.085)  # frame 54 (1.08) late: at once


def test_each_ticking_period_without_a_frame_counts_once_more() -> None:
    clock = FrameClock(0.02, 0.005)
    clock.next(1.0)
    clock.looked(True, 1.02)  # the trial ticks
    for start in (1.04, 1.08):  # twice: a period without a tick, then one with
        clock.next(start - 0.02)
        assert clock.looked(False, start + 0.016) is None  # given up: counted
        clock.next(start + 0.016)
        clock.looked(True, start + 0.02)
    assert clock.idle == 2
