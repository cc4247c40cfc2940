"""Live parameters: the plan of a change to a trial's parameters, checked whole before any of
it applies.

``POST /api/trials/{id}/params`` sends dotted keys, as overrides do (``{"channel.delay":
1.0}``). :func:`plan` builds the scenario the trial would run with them and validates it
with the rules and messages of a scenario file (:meth:`server.scenario.Scenario.parse`), and
then with the one rule of a live change: the delay lines it rebuilds between two ticks stay
within ``MAX_LIVE_DELAY_SLOTS``, so that ticking does not stall. Pure: nothing here touches
a running trial; :meth:`server.trial.LiveTrial.set_params` applies a :class:`Plan`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.recorder import FloatArray
from server.scenario import Problem, Scenario, ScenarioError, apply_overrides

#: Live parameters a trial accepts (dotted keys of the scenario), and what each is.
PARAMS = {
    "channel.delay": "T (s): one number, or one per edge",
    "operator.gain": "K of the operator model (1/s)",
    "operator.vmax": "the speed limit of commands and models (m/s)",
}
#: Most delay-line slots (ticks of the longest delay x half-edges) that a live change may
#: build: the lines are rebuilt between two ticks, on the tick's thread, so a long rebuild
#: makes ticks late (its cost: docs/server.md, live parameters). 12,000 slots hold a 10 s
#: delay on the paper's ring at dt = 0.01 s. A longer delay is set in the scenario, before
#: the trial starts.
MAX_LIVE_DELAY_SLOTS = 12_000
#: The source named in the errors of a live change.
SOURCE = "params"


@dataclass(frozen=True)
class Change:
    """One live parameter: its value as sent, and the value it had."""

    field: str
    value: Any
    previous: Any


@dataclass(frozen=True)
class Plan:
    """A validated change: the scenario it was planned on, the scenario the trial runs with
    it, and what changes."""

    base: Scenario
    scenario: Scenario
    changes: tuple[Change, ...]

    def values(self) -> dict[str, Any]:
        """The changes as sent (dotted keys -> values)."""
        return {c.field: c.value for c in self.changes}

    @property
    def delays(self) -> FloatArray | None:
        """T of each edge (s) if ``channel.delay`` changes, else None."""
        if not any(c.field == "channel.delay" for c in self.changes):
            return None
        s = self.scenario
        return np.array(s.per_edge(s.channel.delay), dtype=np.float64)


def plan(current: Scenario, changes: Mapping[str, Any]) -> Plan:
    """The plan of ``changes`` (dotted keys -> values) to a trial that runs ``current``.

    Each change is checked on its own first, so that every bad field is named at once (a
    file's second pass, the cross-field checks, runs only once its fields are right), then
    all of them together. Raises ScenarioError (source ``params``) naming every bad field,
    with the messages a scenario file gets for the same values; nothing applies then.
    """
    # Every field as it is, None included: a field left out would come back as its default.
    base = current.model_dump()
    problems: list[Problem] = []
    for key, value in changes.items():
        if key not in PARAMS:
            problems.append(
                Problem(key, value, f"not a live parameter; allowed: {', '.join(PARAMS)}")
            )
            continue
        try:
            alone = _build(base, {key: value})
        except ScenarioError as exc:
            problems.extend(p for p in exc.problems if p not in problems)
            continue
        if key == "channel.delay":
            problem = _live_delay_budget(alone, value)
            if problem is not None:
                problems.append(problem)
    if problems:
        raise ScenarioError(SOURCE, problems)
    changed = _build(base, changes)
    return Plan(
        current,
        changed,
        tuple(
            Change(key, value, _plain(base[key.split(".")[0]][key.split(".")[1]]))
            for key, value in changes.items()
        ),
    )


def _build(base: dict[str, Any], changes: Mapping[str, Any]) -> Scenario:
    return Scenario.parse(apply_overrides(base, changes, SOURCE), source=SOURCE)


def _live_delay_budget(s: Scenario, value: Any) -> Problem | None:
    """The live rule: the rebuilt delay lines stay within MAX_LIVE_DELAY_SLOTS. (A direct
    channel has no delay lines: the file's rule has already held its delay at 0.)"""
    delays = s.per_edge(s.channel.delay)
    depth = max((round(d / s.sim.dt) for d in delays), default=0)
    slots = depth * 2 * len(delays)
    if slots <= MAX_LIVE_DELAY_SLOTS:
        return None
    return Problem(
        "channel.delay",
        value,
        f"a live delay of {max(delays):g} s at sim.dt = {s.sim.dt:g} s needs {slots:,} "
        f"delay-line slots ({depth:,} ticks x {2 * len(delays)} half-edges), rebuilt between "
        f"two ticks; the limit is MAX_LIVE_DELAY_SLOTS = {MAX_LIVE_DELAY_SLOTS:,}: set a "
        "longer delay in the scenario before the trial starts",
    )


def _plain(value: Any) -> Any:
    """Per-edge values as shown to clients: one number if all are equal, else the list."""
    if isinstance(value, list) and value and all(v == value[0] for v in value):
        return value[0]
    return value
