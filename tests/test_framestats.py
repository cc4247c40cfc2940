"""What a trial's fan-out delivered (server/framestats.py): frame latency, the frames of
each role, the worst observer's share, over the clients there and those that left."""

from __future__ import annotations

from dataclasses import dataclass

from server.framestats import FRAME_LATENCY_BIN, FRAME_LATENCY_BINS, FrameStats, share
from server.protocol import Role


@dataclass
class Counts:
    role: Role
    frames_offered: int = 0
    frames_sent: int = 0
    frames_dropped: int = 0


def test_the_latency_histogram_spans_a_second_in_fifty_microsecond_bins() -> None:
    assert FRAME_LATENCY_BIN == 50e-6 and FRAME_LATENCY_BINS * FRAME_LATENCY_BIN == 1.0
    stats = FrameStats()
    assert stats.latency.width == FRAME_LATENCY_BIN
    assert len(stats.latency.counts) == FRAME_LATENCY_BINS


def test_nothing_sent_has_no_latency_and_a_full_share() -> None:
    got = FrameStats().result([])
    assert got == {
        "frame_latency_p50": None,
        "frame_latency_p99": None,
        "frame_latency_max": None,
        "frames_sent": 0,
        "frames_dropped": 0,
        "observer_frame_share": 1.0,
        "frames_by_role": {
            "participant": {"offered": 0, "sent": 0, "dropped": 0},
            "observer": {"offered": 0, "sent": 0, "dropped": 0},
            "experimenter": {"offered": 0, "sent": 0, "dropped": 0},
        },
    }


def test_latency_quantiles_over_every_frame_sent() -> None:
    stats = FrameStats()
    for _ in range(98):
        stats.sent(120e-6)  # bin 2: its upper edge is 150 us
    stats.sent(3e-3)
    stats.sent(0.25)
    got = stats.result([])
    assert got["frame_latency_p50"] == 3 * FRAME_LATENCY_BIN
    assert got["frame_latency_p99"] == 61 * FRAME_LATENCY_BIN  # 3 ms is in bin 60
    assert got["frame_latency_max"] == 0.25


def test_a_share_is_sent_of_sent_or_dropped() -> None:
    assert share(Counts("observer", 10, 9, 1)) == 0.9
    assert share(Counts("observer", 1, 0, 0)) is None  # one still in its slot: none due
    assert share(Counts("observer", 5, 0, 4)) == 0.0


def test_the_worst_observer_counts_those_that_left_and_the_roles_sum() -> None:
    stats = FrameStats()
    here = [
        Counts("participant", 100, 100, 0),
        Counts("observer", 100, 95, 4),
        Counts("observer", 100, 99, 0),
        Counts("experimenter", 100, 10, 90),  # not an observer: not in the share
    ]
    assert stats.result(here)["observer_frame_share"] == 95 / 99
    stats.left(Counts("observer", 50, 40, 10))  # 80%, gone
    stats.left(Counts("observer", 50, 45, 5))  # 90%: not the worst
    stats.left(Counts("observer", 1, 0, 0))  # none due: not judged
    stats.left(Counts("participant", 20, 18, 2))
    got = stats.result(here)
    assert got["observer_frame_share"] == 0.8
    assert got["frames_by_role"] == {
        "participant": {"offered": 120, "sent": 118, "dropped": 2},
        "observer": {"offered": 301, "sent": 279, "dropped": 19},
        "experimenter": {"offered": 100, "sent": 10, "dropped": 90},
    }
    assert (got["frames_sent"], got["frames_dropped"]) == (118 + 279 + 10, 2 + 19 + 90)
    # The result is read, not folded: asking again gives the same.
    assert stats.result(here) == got
    assert stats.result([])["observer_frame_share"] == 0.8


def test_a_reading_first_brings_in_what_was_counted_elsewhere() -> None:
    # The fan-out process's counts (server.fanout.Fanout.settle) land before the reading.
    stats, c = FrameStats(), Counts("observer", 5, 5, 0)
    assert stats.settle is None

    def settle() -> None:
        c.frames_offered += 2
        c.frames_sent += 1
        c.frames_dropped += 1

    stats.settle = settle
    got = stats.result([c])
    assert got["frames_by_role"]["observer"] == {"offered": 7, "sent": 6, "dropped": 1}
    assert got["observer_frame_share"] == 6 / 7
