"""The passivity watch (server/linkwatch.py): events from successive observer snapshots."""

from __future__ import annotations

import numpy as np
import pytest

from server.lanes import LinkState
from server.linkwatch import BROKEN, LinkEvent, LinkWatch, edge_names
from server.runner import LinkSnapshot

EDGES = [(1, 2), (2, 3)]


def snap(*rows: tuple[float, float]) -> np.ndarray:
    return np.array(rows, dtype=np.float64)


def feed(watch: LinkWatch, w: np.ndarray, t: float, w_min: np.ndarray | None = None) -> list:
    return watch.update(w, w if w_min is None else w_min, t)


def test_edge_names_are_one_based_pairs() -> None:
    assert edge_names([(1, 2), (3, 10)]) == ["1-2", "3-10"]


def test_one_event_per_crossing_and_one_when_restored() -> None:
    watch = LinkWatch(EDGES)
    running_min = np.zeros((2, 2))
    seen: list[LinkEvent] = []
    series = [
        ((0.0, 0.1), (0.0, 0.0)),
        ((0.0, -0.5), (0.0, 0.0)),  # edge 1-2 breaks (its side j)
        ((-0.2, -0.7), (0.0, 0.0)),  # still broken: nothing
        ((0.3, 0.0), (0.0, 0.0)),  # both back >= 0: restored
        ((0.3, 0.1), (0.0, -2.0)),  # edge 2-3 breaks
        ((0.3, 0.1), (0.0, -3.0)),
    ]
    for k, (a, b) in enumerate(series):
        w = snap(a, b)
        running_min = np.minimum(running_min, w)
        seen += watch.update(w, running_min, 0.1 * k)
    assert [(e.kind, e.edge, e.observer, e.t) for e in seen] == [
        ("passivity", "1-2", -0.5, 0.1),
        ("passivity-restored", "1-2", 0.0, pytest.approx(0.3)),
        ("passivity", "2-3", -2.0, pytest.approx(0.4)),
    ]
    assert watch.broken.tolist() == [False, True]
    # Plain bools for the frames' ``broken`` (JSON true/false, not 0.0/1.0).
    assert all(type(b) is bool for b in watch.broken.tolist())


def test_rounding_near_zero_breaks_nothing_and_the_band_keeps_the_flag() -> None:
    watch = LinkWatch(EDGES)
    assert feed(watch, snap((-BROKEN, 0.0), (-1e-12, 0.0)), 0.0) == []
    assert watch.broken.tolist() == [False, False]
    (broke,) = feed(watch, snap((-2 * BROKEN, 0.0), (0.0, 0.0)), 0.1)
    assert broke.kind == "passivity" and broke.edge == "1-2"
    # Back above -BROKEN but still below 0: still broken, no event either way.
    assert feed(watch, snap((-0.5 * BROKEN, 0.0), (0.0, 0.0)), 0.2, snap((-2e-9, 0), (0, 0))) == []
    assert watch.broken.tolist() == [True, False]
    (back,) = feed(watch, snap((0.0, 0.0), (0.0, 0.0)), 0.3, snap((-2e-9, 0), (0, 0)))
    assert (back.kind, back.observer) == ("passivity-restored", 0.0)


def test_a_dip_between_two_snapshots_is_caught_through_the_minimum() -> None:
    watch = LinkWatch(EDGES)
    feed(watch, snap((0.1, 0.1), (0.1, 0.1)), 0.0, snap((0, 0), (0, 0)))
    events = watch.update(snap((0.1, 0.2), (0.1, 0.1)), snap((-0.4, 0.0), (0.0, 0.0)), 0.1)
    assert [(e.kind, e.edge, e.observer, e.t) for e in events] == [
        ("passivity", "1-2", -0.4, 0.1),
        ("passivity-restored", "1-2", 0.1, 0.1),
    ]
    # The same minimum again is no new dip.
    assert watch.update(snap((0.1, 0.2), (0.1, 0.1)), snap((-0.4, 0.0), (0, 0)), 0.2) == []
    # A dip caught by its minimum while the edge is still below zero: broken, not restored.
    events = watch.update(snap((-0.5 * BROKEN, 0.2), (0.1, 0.1)), snap((-0.6, 0), (0, 0)), 0.3)
    assert [(e.kind, e.observer) for e in events] == [("passivity", -0.6)]
    assert watch.broken.tolist() == [True, False]


def test_a_reset_minimum_is_the_new_baseline() -> None:
    watch = LinkWatch(EDGES)
    watch.update(snap((0.0, 0.0), (0.0, 0.0)), snap((-0.4, 0.0), (0.0, 0.0)), 0.0)
    assert watch.broken.tolist() == [False, False]  # found, then restored at once
    # A live change reset the accumulators: minimum 0, then a shallower dip than before.
    assert watch.update(snap((0.0, 0.0), (0.0, 0.0)), snap((0.0, 0.0), (0.0, 0.0)), 0.1) == []
    events = watch.update(snap((0.0, 0.0), (0.0, 0.0)), snap((-0.1, 0.0), (0.0, 0.0)), 0.2)
    assert [e.kind for e in events] == ["passivity", "passivity-restored"]


def test_event_data_is_the_contract() -> None:
    e = LinkEvent("passivity", "1-2", -0.25, 3.5)
    assert e.data() == {"edge": "1-2", "observer": -0.25, "t": 3.5}


def test_a_snapshot_of_the_wrong_shape_says_what_was_expected() -> None:
    watch = LinkWatch(EDGES)
    with pytest.raises(ValueError, match=r"expected shape \(2, 2\) for 2 edges, got \(3, 2\)"):
        watch.update(np.zeros((3, 2)), np.zeros((2, 2)), 0.0)
    with pytest.raises(ValueError, match=r"got \(2, 2\) and \(2,\)"):
        watch.update(np.zeros((2, 2)), np.zeros(2), 0.0)


def test_a_crossing_seen_says_the_observer_now_not_an_older_deeper_minimum() -> None:
    watch = LinkWatch(EDGES)
    # A deep dip between two snapshots, caught and restored at once ...
    watch.update(snap((0.0, 0.0), (0.0, 0.0)), snap((-0.4, 0.0), (0.0, 0.0)), 0.1)
    # ... then a shallow crossing seen as it happens: its value is the observer now.
    (e,) = watch.update(snap((-0.1, 0.0), (0.0, 0.0)), snap((-0.4, 0.0), (0.0, 0.0)), 0.2)
    assert (e.kind, e.observer) == ("passivity", -0.1)


def test_a_look_gives_the_frames_links_block_after_one_over_m_and_its_events() -> None:
    m = 4.0
    counts = np.array([[1, 2], [3, 4]], dtype=np.int64)
    state = LinkState(
        observer=snap((0.4, -2.0), (0.8, 1.2)),  # edge 1-2's side j below -BROKEN after 1/m
        observer_min=snap((0.0, -2.0), (0.0, 0.0)),
        emitted=snap((4.0, 8.0), (12.0, 16.0)),
        given=snap((2.0, 6.0), (10.0, 14.0)),
        reservoir=snap((0.0, 0.0), (0.0, 0.0)),
        sent=counts,
        lost=counts + 10,
        dropped=counts,
        held=counts,
        actions=counts + 20,
    )
    watch = LinkWatch(EDGES)
    block, events = watch.look(LinkSnapshot(state, True, 6.0, m), 0.7)
    assert events == [LinkEvent("passivity", "1-2", -0.5, 0.7)]
    np.testing.assert_array_equal(block.pop("observer"), state.observer / m)
    np.testing.assert_array_equal(block.pop("emitted"), snap((1.0, 2.0), (3.0, 4.0)))
    np.testing.assert_array_equal(block.pop("given"), snap((0.5, 1.5), (2.5, 3.5)))
    np.testing.assert_array_equal(block.pop("lost"), counts + 10)  # counts: no 1/m
    np.testing.assert_array_equal(block.pop("actions"), counts + 20)
    # The flags after this snapshot's events; D after 1/m.
    assert block == {"active": True, "broken": [True, False], "dissipated": 1.5}
    block, events = watch.look(LinkSnapshot(state, False, 0.0, m), 0.8)
    assert events == [] and block["broken"] == [True, False] and block["active"] is False


def test_a_dip_between_two_looks_is_told_at_its_lowest_after_one_over_m() -> None:
    m = 4.0
    counts = np.zeros((2, 2), dtype=np.int64)
    zeros = snap((0.0, 0.0), (0.0, 0.0))
    state = LinkState(
        observer=snap((0.4, 0.4), (0.8, 1.2)),  # back above zero by this look
        observer_min=snap((0.0, -2.0), (0.0, 0.0)),  # edge 1-2's side j dipped meanwhile
        emitted=zeros,
        given=zeros,
        reservoir=zeros,
        sent=counts,
        lost=counts,
        dropped=counts,
        held=counts,
        actions=counts,
    )
    _, events = LinkWatch(EDGES).look(LinkSnapshot(state, True, 0.0, m), 0.7)
    assert events and events[0] == LinkEvent("passivity", "1-2", -2.0 / m, 0.7)
