"""The degraded rule (server/degraded.py): each threshold at its value and just over it,
the sentences that name them, and timings recorded before the rule's numbers existed."""

from __future__ import annotations

import math
from typing import Any

import pytest

from server import degraded
from server.degraded import (
    DEGRADED_OBSERVER_SHARE,
    DEGRADED_OVERRUN_SHARE,
    DEGRADED_P99,
    DEGRADED_PARTICIPANT_DROPPED,
    DEGRADED_RESYNCS,
    DEGRADED_STALE_SHARE,
    of_record,
    reasons,
)

#: A trial that kept every deadline: no reasons.
CLEAN: dict[str, Any] = {
    "ticks": 1000,
    "overruns": 0,
    "resyncs": 0,
    "lateness_p50": 1e-5,
    "lateness_p99": 1e-4,
    "lateness_max": 3e-4,
    "priority": "normal",
    "stale_share": 0.0,
    "human_ticks": 1000,
    "frame_latency_p50": 1e-4,
    "frame_latency_p99": 5e-4,
    "frame_latency_max": 1e-3,
    "frames_sent": 600,
    "frames_dropped": 0,
    "observer_frame_share": 1.0,
    "frames_by_role": {
        "participant": {"offered": 100, "sent": 100, "dropped": 0},
        "observer": {"offered": 500, "sent": 500, "dropped": 0},
        "experimenter": {"offered": 0, "sent": 0, "dropped": 0},
    },
}


def with_(**changes: Any) -> dict[str, Any]:
    return {**CLEAN, **changes}


def test_the_thresholds_are_those_of_the_issue() -> None:
    assert DEGRADED_P99 == 2e-3 and DEGRADED_OBSERVER_SHARE == 0.97
    assert (DEGRADED_OVERRUN_SHARE, DEGRADED_STALE_SHARE) == (0.01, 0.01)
    assert (DEGRADED_RESYNCS, DEGRADED_PARTICIPANT_DROPPED) == (0, 0)


def test_a_clean_trial_has_no_reason() -> None:
    assert reasons(CLEAN) == []
    assert reasons({}) == []  # nothing to judge by


def test_lateness_p99_at_the_threshold_is_fine_and_just_over_is_degraded() -> None:
    assert reasons(with_(lateness_p99=DEGRADED_P99)) == []
    over = math.nextafter(DEGRADED_P99, 1.0)
    assert reasons(with_(lateness_p99=over)) == ["lateness p99 2 ms is over DEGRADED_P99 = 2 ms"]
    assert reasons(with_(lateness_p99=4.3e-3)) == [
        "lateness p99 4.3 ms is over DEGRADED_P99 = 2 ms"
    ]
    assert reasons(with_(lateness_p99=9.99e-3)) == [
        "lateness p99 9.99 ms is over DEGRADED_P99 = 2 ms"
    ]


def test_the_overrun_share_at_the_threshold_is_fine_and_one_more_is_degraded() -> None:
    assert reasons(with_(overruns=10, ticks=1000)) == []  # exactly 1%
    assert reasons(with_(overruns=11, ticks=1000)) == [
        "11 overruns in 1000 ticks (1.100%) is over DEGRADED_OVERRUN_SHARE = 1%"
    ]
    # No ticks: no share to judge (a trial stopped at once).
    assert reasons(with_(overruns=3, ticks=0)) == []


def test_any_resync_is_degraded() -> None:
    assert reasons(with_(resyncs=DEGRADED_RESYNCS)) == []
    assert reasons(with_(resyncs=1)) == ["1 resyncs is over DEGRADED_RESYNCS = 0"]


def test_the_stale_share_at_the_threshold_is_fine_and_just_over_is_degraded() -> None:
    assert reasons(with_(stale_share=DEGRADED_STALE_SHARE)) == []
    assert reasons(with_(stale_share=0.0101, human_ticks=2900)) == [
        "a stale command on 1.010% of 2900 human ticks is over DEGRADED_STALE_SHARE = 1%"
    ]
    over = math.nextafter(DEGRADED_STALE_SHARE, 1.0)
    (reason,) = reasons({"stale_share": over})  # without the count of human ticks
    assert reason == "a stale command on 1.000% is over DEGRADED_STALE_SHARE = 1%"


def test_the_worst_observer_at_the_threshold_is_fine_and_just_under_is_degraded() -> None:
    assert reasons(with_(observer_frame_share=DEGRADED_OBSERVER_SHARE)) == []
    under = math.nextafter(DEGRADED_OBSERVER_SHARE, 0.0)
    assert reasons(with_(observer_frame_share=under)) == [
        "the worst observer got 97.000% of its frames, under DEGRADED_OBSERVER_SHARE = 97%"
    ]
    assert reasons(with_(observer_frame_share=0.92)) == [
        "the worst observer got 92.000% of its frames, under DEGRADED_OBSERVER_SHARE = 97%"
    ]


def test_a_frame_dropped_for_the_participant_is_degraded() -> None:
    roles = CLEAN["frames_by_role"]

    def dropping(n: int) -> dict[str, Any]:
        part = {"offered": 100, "sent": 100 - n, "dropped": n}
        return with_(frames_by_role={**roles, "participant": part})

    assert reasons(dropping(DEGRADED_PARTICIPANT_DROPPED)) == []
    assert reasons(dropping(1)) == [
        "1 frames dropped for the participant is over DEGRADED_PARTICIPANT_DROPPED = 0"
    ]
    assert reasons(with_(frames_by_role={"observer": roles["observer"]})) == []
    assert reasons(with_(frames_by_role="no table")) == []
    assert reasons(with_(frames_by_role={**roles, "participant": 3})) == []


def test_every_reason_comes_in_the_rules_order() -> None:
    bad = with_(
        lateness_p99=5e-3,
        overruns=50,
        resyncs=2,
        stale_share=0.5,
        observer_frame_share=0.5,
        frames_by_role={"participant": {"offered": 9, "sent": 6, "dropped": 3}},
    )
    got = reasons(bad)
    names = [
        "DEGRADED_P99",
        "DEGRADED_OVERRUN_SHARE",
        "DEGRADED_RESYNCS",
        "DEGRADED_STALE_SHARE",
        "DEGRADED_OBSERVER_SHARE",
        "DEGRADED_PARTICIPANT_DROPPED",
    ]
    assert len(got) == len(names) and all(n in r for n, r in zip(names, got, strict=True))


@pytest.mark.parametrize("value", [None, "3 ms", True, [1.0]])
def test_a_value_that_is_no_number_is_not_judged(value: Any) -> None:
    keys = ("lateness_p99", "overruns", "resyncs", "stale_share", "observer_frame_share")
    assert reasons({**dict.fromkeys(keys, value), "ticks": 10}) == []
    assert reasons(with_(ticks=value, overruns=5)) == []


def test_a_stored_timing_keeps_its_reasons_and_an_old_one_is_judged_by_what_it_has() -> None:
    assert of_record(None) is None  # never started: unknown
    assert of_record({**CLEAN, "degraded": ["as recorded"]}) == ["as recorded"]
    assert of_record({**CLEAN, "degraded": []}) == []
    # An old database's timing: lateness, overruns, resyncs only.
    old = {"ticks": 100, "overruns": 5, "resyncs": 0, "lateness_p99": 3e-3}
    assert of_record(old) == reasons(old)
    assert len(reasons(old)) == 2
    assert of_record({"ticks": 100, "overruns": 0, "degraded": None}) == []


def test_the_module_documents_each_threshold() -> None:
    doc = degraded.__doc__ or ""
    for name in (n for n in dir(degraded) if n.startswith("DEGRADED_")):
        assert f"``{name}``" in doc, name
