"""The hello a joining client gets (server/hello.py), beyond test_trial's: a moving
reference, obstacles as JSON, and each role's own trail."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from server.trial import LiveTrial
from tests.test_trial import Watcher, lived

OBSTACLE = {"kind": "segment", "a": [1.0, 0.5], "b": [1.0, 1.5], "thickness": 0.05}


def test_a_moving_reference_obstacles_and_the_trails_of_each_role(tmp_path: Path) -> None:
    seen: dict[str, object] = {}

    async def body(live: LiveTrial, watcher: Watcher) -> None:
        qr = live.sim.layout.qr
        assert qr is not None  # a moving reference: the rows carry q_r
        # q_r at join is the newest row's (here a value no scenario field holds).
        live.runner.latest.row[qr] = [0.7, 0.9]
        live.broadcaster.trail.add(0.0, np.array([1.0, 2.0]))
        live.broadcaster.shown_trail.add(0.0, np.array([3.0, 4.0]))
        seen["part"] = live.hello("participant")
        seen["full"] = live.hello("observer")

    lived(
        tmp_path,
        body,
        **{
            "reference.motion": "steps",
            "reference.interval": 1.0,
            "reference.jump": [0.1, 0.2],
            "reference.moves": 2,
            "obstacles": [OBSTACLE],
        },
    )
    part, full = seen["part"], seen["full"]
    assert isinstance(part, dict) and isinstance(full, dict)
    for msg in (part, full):
        assert msg["reference_moves"] is True and msg["reference"] == [0.7, 0.9]
        # As JSON (lists, not tuples), so the message equals its own round trip.
        assert msg["obstacles"] and msg["obstacles"] == json.loads(json.dumps(msg["obstacles"]))
        assert msg["obstacles"][0]["kind"] == "segment"
        assert msg["obstacles"][0]["a"] == [1.0, 0.5]
    # The participant is shown z as it was shown (late under a display link), observers z.
    assert part["trail"] == [(3.0, 4.0)] and full["trail"] == [(1.0, 2.0)]
