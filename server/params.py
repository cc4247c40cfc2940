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

from server import links
from server.recorder import FloatArray
from server.scenario import Problem, Scenario, ScenarioError, apply_overrides

#: The link keys of ``[channel]`` (docs/links.md), each one value or one per edge.
CHANNEL_LINKS = {
    "channel.delay": "T (s): the constant delay, the nominal one of the other models",
    "channel.delay_model": "constant | uniform | steps | random-walk | trace",
    "channel.delay_min": "lower bound of uniform and random-walk (s)",
    "channel.delay_max": "upper bound of uniform and random-walk (s)",
    "channel.delay_walk": "random-walk: std of the change per knot (s)",
    "channel.delay_period": "random-walk: time between knots (s)",
    "channel.delay_steps": "steps: [[t, T], ...]",
    "channel.trace": 'trace: the rows inline, [[t, delay], ...] or [[t, "i-j", delay], ...]',
    "channel.jitter": "std of a message's own extra delay (s)",
    "channel.loss": "probability that a message is lost, 0 <= loss < 1",
    "channel.loss_burst": "mean burst length of losses (1: independent)",
    "channel.send_every": "a message every k ticks",
    "channel.policy": "hold | zero | passive-hold: what a receiver gives without a fresh wave",
    "channel.scaling": "the time-varying delay correction (bool)",
    "channel.tdpa": "the passivity controller on each half-edge (bool)",
}
#: The participant's own links (``[display]``): frames shown, commands sent.
DISPLAY_LINKS = {
    "display.delay": "delay of the frames the participant sees (s)",
    "display.jitter": "std of a frame's own extra delay (s)",
    "display.loss": "probability that a frame is lost",
    "display.command_delay": "delay of the participant's commands to the robots (s)",
    "display.command_jitter": "std of a command's own extra delay (s)",
    "display.command_loss": "probability that a command is lost",
}
#: Live parameters a trial accepts (dotted keys of the scenario), and what each is.
PARAMS = {
    **CHANNEL_LINKS,
    **DISPLAY_LINKS,
    "operator.gain": "K of the operator model (1/s)",
    "operator.vmax": "the speed limit of commands and models (m/s)",
}
#: The keys a change applies through ``Simulation.apply_links``.
LINKS = frozenset(CHANNEL_LINKS) | frozenset(DISPLAY_LINKS)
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

    @property
    def links(self) -> bool:
        """Whether a link key changes (the trial then applies ``Simulation.apply_links``)."""
        return any(c.field in LINKS for c in self.changes)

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

    The changed scenario is validated as a file with those values would be. When it is
    refused, each change is also checked on its own, so that every bad field is named at
    once (a file's second pass, the cross-field checks, runs only once its fields are
    right): a change refused alone adds the problems that name its own key (what it needs
    from another key, such as ``delay_model = "uniform"`` its bounds, is said by the whole
    scenario's check, only if the other key did not come with it). Raises ScenarioError
    (source ``params``) naming every bad field, with the messages a scenario file gets for
    the same values; nothing applies then.
    """
    # Every field as it is, None included: a field left out would come back as its default.
    base = current.model_dump()
    problems: list[Problem] = []
    known = {k: v for k, v in changes.items() if k in PARAMS}
    changed: Scenario | None = None
    whole: list[Problem] = []
    try:
        changed = _build(base, known)
    except ScenarioError as exc:
        whole = list(exc.problems)
    for key, value in changes.items():
        if key not in PARAMS:
            problems.append(
                Problem(key, value, f"not a live parameter; allowed: {', '.join(PARAMS)}")
            )
            continue
        try:
            alone = _build(base, {key: value})
        except ScenarioError as exc:
            if changed is None:  # the whole's problems of this key first, in the file's order
                own = [p for p in whole if _names(p, key)]
                own += [p for p in exc.problems if _names(p, key)]
                problems.extend(p for p in own if p not in problems)
            continue
        if key in CHANNEL_LINKS:
            problem = _live_delay_budget(alone, key, value)
            if problem is not None:
                problems.append(problem)
    problems.extend(p for p in whole if p not in problems)
    if problems or changed is None:
        raise ScenarioError(SOURCE, problems)
    # Keys that each fit the budget may not together (a longer delay and more jitter).
    for key, value in changes.items():
        if key in CHANNEL_LINKS:
            problem = _live_delay_budget(changed, key, value)
            if problem is not None:
                raise ScenarioError(SOURCE, [problem])
            break
    return Plan(
        current,
        changed,
        tuple(
            Change(key, value, _plain(base[key.split(".")[0]][key.split(".")[1]]))
            for key, value in changes.items()
        ),
    )


def _names(problem: Problem, key: str) -> bool:
    """Whether a problem is about ``key`` (itself, an item ``key[2]``, a branch ``key.bool``)."""
    f = problem.field
    return f == key or f.startswith((key + "[", key + "."))


def link_values(s: Scenario) -> dict[str, Any]:
    """Every link key's value in ``s`` as shown to clients (None: not set)."""
    data = s.model_dump()  # python mode: JSON mode leaves defaulted link keys out
    out = {}
    for key in (*CHANNEL_LINKS, *DISPLAY_LINKS):
        table, name = key.split(".")
        out[key] = _plain(data[table].get(name))
    return out


def _build(base: dict[str, Any], changes: Mapping[str, Any]) -> Scenario:
    return Scenario.parse(apply_overrides(base, changes, SOURCE), source=SOURCE)


def _live_delay_budget(s: Scenario, key: str, value: Any) -> Problem | None:
    """The live rule: the rebuilt delay lines stay within MAX_LIVE_DELAY_SLOTS. Under the
    link layer a line is as deep as the longest delay any message can get
    (``LinkSpec.max_ticks``); otherwise as the longest constant delay. (A direct channel has
    no delay lines: the file's rule has already held its delay at 0.)"""
    edges = len(s.edge_list())
    if links.active(s.channel):
        depth = links.LinkSpec.for_channel(s).max_ticks
        what = f"a live link whose longest delay is {depth:,} ticks"
    else:
        delays = s.per_edge(s.channel.delay)
        depth = max((round(d / s.sim.dt) for d in delays), default=0)
        what = f"a live delay of {max(delays, default=0.0):g} s"
    slots = depth * 2 * edges
    if slots <= MAX_LIVE_DELAY_SLOTS:
        return None
    return Problem(
        key,
        value,
        f"{what} at sim.dt = {s.sim.dt:g} s needs {slots:,} "
        f"delay-line slots ({depth:,} ticks x {2 * edges} half-edges), rebuilt between "
        f"two ticks; the limit is MAX_LIVE_DELAY_SLOTS = {MAX_LIVE_DELAY_SLOTS:,}: set a "
        "longer delay in the scenario before the trial starts",
    )


def _plain(value: Any) -> Any:
    """Per-edge values as shown to clients: one number if all are equal, else the list."""
    if isinstance(value, list) and value and all(v == value[0] for v in value):
        return value[0]
    return value
