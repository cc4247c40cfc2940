"""Live parameters: what a running trial lets the experimenter change, and the plan of a
change (checked whole before anything is applied)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.recorder import FloatArray
from server.scenario import Problem, Scenario, ScenarioError

#: Live parameters a trial accepts, and what each must be.
PARAMS = {
    "channel.delay": "a number >= 0 (s), or one per edge",
    "operator.gain": "a number > 0 (1/s)",
    "operator.vmax": "a number > 0 (m/s)",
}


def plan(scenario: Scenario, edges: int, changes: Mapping[str, Any]) -> list[tuple[str, Any]]:
    """The changes to apply, in order: ``channel.delay`` as one delay per edge (s), the
    others as floats. Raises ScenarioError naming every bad field (nothing applies then)."""
    problems: list[Problem] = []
    planned: list[tuple[str, Any]] = []
    for key, value in changes.items():
        if key not in PARAMS:
            problems.append(
                Problem(key, value, f"not a live parameter; allowed: {', '.join(PARAMS)}")
            )
            continue
        if key == "channel.delay":
            delays = _delays(value, edges)
            if delays is None:
                problems.append(Problem(key, value, f"must be {PARAMS[key]} ({edges} edges)"))
            elif scenario.channel.kind == "direct" and bool((delays > 0).any()):
                problems.append(
                    Problem(key, value, "kind 'direct' has no delay: only 0 is allowed")
                )
            else:
                planned.append((key, delays))
        elif not _positive(value):
            problems.append(Problem(key, value, f"must be {PARAMS[key]}"))
        else:
            planned.append((key, float(value)))
    if problems:
        raise ScenarioError("params", problems)
    return planned


def _delays(value: Any, edges: int) -> FloatArray | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        arr = np.full(edges, float(value))
    elif (
        isinstance(value, list)
        and len(value) == edges
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        arr = np.array(value, dtype=np.float64)
    else:
        return None
    if not bool(np.isfinite(arr).all()) or bool((arr < 0).any()):
        return None
    return arr


def _positive(value: Any) -> bool:
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )


def plain(arr: NDArray[np.floating[Any]]) -> float | list[float]:
    """Per-edge values as shown to clients: one number if all are equal, else the list."""
    vals = [float(v) for v in arr]
    return vals[0] if vals and all(v == vals[0] for v in vals) else vals
