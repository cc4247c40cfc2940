"""What a lane is told and what it reports (server/lanes.py): the rules per edge, and the
counters of a channel without a link layer."""

from __future__ import annotations

import dataclasses

import numpy as np

from server.lanes import LaneRules, LinkState

FLOATS = ("observer", "observer_min", "emitted", "given", "reservoir")
COUNTS = ("sent", "lost", "dropped", "held", "actions")


def test_no_receiver_reports_zeros_of_every_counter_per_edge_and_direction() -> None:
    st = LinkState.of(None, 3)
    assert {f.name for f in dataclasses.fields(st)} == {*FLOATS, *COUNTS}
    for name in FLOATS:
        a = getattr(st, name)
        assert (a.shape, a.dtype, a.tolist()) == ((3, 2), np.float64, [[0.0, 0.0]] * 3), name
    for name in COUNTS:
        a = getattr(st, name)
        assert (a.shape, a.dtype, a.tolist()) == ((3, 2), np.int64, [[0, 0]] * 3), name


def test_both_lanes_of_an_edge_get_its_rules() -> None:
    r = LaneRules.for_edges(["zero", "passive-hold", "hold"], [True, False, True], [False] * 3)
    assert (r.policy.tolist(), r.scaling.tolist(), r.tdpa.tolist()) == (
        [0, 2, 1, 0, 2, 1],
        [True, False, True, True, False, True],
        [False] * 6,
    )
    assert r.lanes == 6
