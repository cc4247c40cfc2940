"""What a driver reports (server.drivers.health): ``Health.as_dict`` is the ``health`` object
of the console's robot view and of ``GET`` routes that show a trial's robots (docs/robots.md:
``ok``, ``reason``, ``link``, per-robot ``pose_age``), so its keys and values are a contract."""

from __future__ import annotations

import json
import math

from server.drivers.health import Health


def test_as_dict_has_the_documented_keys_and_values() -> None:
    h = Health(ok=False, reason="link lost: cable pulled", link=False, pose_age=(0.25, 1.5))
    assert h.as_dict() == {
        "ok": False,
        "reason": "link lost: cable pulled",
        "link": False,
        "pose_age": [0.25, 1.5],
    }


def test_a_robot_with_no_pose_yet_has_age_null_in_json() -> None:
    h = Health(ok=False, reason="no pose yet from robot 2", pose_age=(0.01, math.inf))
    data = h.as_dict()
    assert data["pose_age"] == [0.01, None]
    # Valid JSON (no Infinity), as the console reads it.
    assert json.loads(json.dumps(data, allow_nan=False))["pose_age"] == [0.01, None]


def test_a_healthy_report_defaults_to_a_live_link_and_no_reason() -> None:
    assert Health(ok=True).as_dict() == {"ok": True, "reason": "", "link": True, "pose_age": []}
