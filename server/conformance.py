"""The plant conformance check: ``check_plant``, one contract for every ``Plant``.

Modelled on Gymnasium's ``check_env``: :func:`check_plant` drives any plant (the kinematic
and pymunk plants, a driver on real robots, a lab's own driver) through the rules of
:data:`RULES` in order, raises :class:`PlantCheckError` naming the first rule that breaks,
with what was expected and what arrived, and warns (:class:`PlantCheckWarning`) about soft
issues that do not break the contract. ``tests/test_plant_conformance.py`` runs it on every
plant of the testbed; ``hrn check-driver SCENARIO`` runs it on a scenario's robots
(docs/robots.md, "Checking a driver: hrn check-driver").

The rules themselves, one method each, and the check's small, slow motions are
server/plantrules.py. A failure halts the plant before the error propagates; only the last
rule (``close``) closes it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from server.errors import Invalid
from server.plantrules import RULES, Broken, Checker, PlantCheckWarning

if TYPE_CHECKING:  # server.plant re-exports check_plant: import it only where it runs
    from server.plant import FloatArray, Plant

Status = Literal["pass", "fail", "skip"]


class PlantCheckError(Invalid):
    """A plant broke a rule of :data:`RULES`: ``rule`` names it, the message says what was
    expected and what arrived; ``outcomes`` lists the rules checked before it."""

    def __init__(self, rule: str, message: str, outcomes: list[Outcome]) -> None:
        super().__init__(f"plant check: rule {rule!r} broken: {message}")
        self.rule = rule
        self.reason = message
        self.outcomes = outcomes


@dataclass(frozen=True)
class Outcome:
    """One rule's result: ``status`` pass, fail or skip; ``detail`` what was seen or why."""

    rule: str
    status: Status
    detail: str


def check_plant(
    plant: Plant,
    *,
    dt: float = 0.01,
    tolerance: float = 1e-9,
    count: int | None = None,
    initial: FloatArray | None = None,
    n_obstacles: int | None = None,
    speed: float = 0.05,
    accel: float | None = None,
    seed: int = 0,
    skip: Collection[str] = (),
    on_outcome: Callable[[Outcome], None] | None = None,
) -> list[Outcome]:
    """Check that ``plant`` keeps the ``Plant`` contract; raise on the first broken rule.

    Returns one :class:`Outcome` per rule of :data:`RULES`, in order, each ``pass`` or
    ``skip``. Raises :class:`PlantCheckError` naming the first broken rule, after halting the
    plant (zero velocity); ValueError for a parameter out of range or an unknown rule in
    ``skip``. Warns :class:`PlantCheckWarning` for soft issues (a real plant's robots far from
    ``initial``; a free motion shorter than the tolerance, which a plant that never moves
    would pass).

    Parameters
    ----------
    plant : Plant
        Any plant, at rest in free space (the check moves each body a few mm at most). A
        real-robot plant must move in real time as ``step`` asks: wrap a driver in
        ``server.drivers.paced.Paced``.
    dt : float
        Tick length (s) of the check's steps.
    tolerance : float
        How closely free motion must follow eta + dt v (m). At most ``EXACT`` (1e-6) for a
        simulated plant, which must then also start at ``initial`` and leave its poses
        bit for bit when it refuses a command; a real robot's tracking error otherwise.
    count, n_obstacles : int, optional
        The robot and obstacle counts the plant must report (unchecked when None).
    initial : array with shape (n, 2), optional
        Where the bodies start (m): required of a simulated plant, a warning otherwise.
    speed, accel : float
        Largest commanded speed of a robot (m/s) and, unless None, largest change of its
        command per second (m/s^2): below a driver's ``max_accel``, so that its safety
        filter leaves the commands alone.
    seed : int
        Seed of the random commands.
    skip : collection of str
        Rules not to check (names of :data:`RULES`), reported as skipped.
    on_outcome : callable, optional
        Called with each rule's :class:`Outcome` as soon as it is known (a report).
    """
    unknown = sorted(set(skip) - set(RULES))
    if unknown:
        raise ValueError(f"skip: unknown rules {unknown}; the rules are {list(RULES)}")
    for name, value in (("dt", dt), ("tolerance", tolerance), ("speed", speed)):
        if not 0.0 < value < math.inf:
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    if accel is not None and not 0.0 < accel < math.inf:
        raise ValueError(f"accel must be a positive finite number (m/s^2), got {accel!r}")
    checker = Checker(
        plant=plant,
        dt=dt,
        tolerance=tolerance,
        want_count=count,
        initial=initial,
        want_obstacles=n_obstacles,
        speed=speed,
        accel=accel,
        rng=np.random.default_rng(seed),
    )
    outcomes: list[Outcome] = []
    for rule in RULES:
        if rule in skip:
            outcome = Outcome(rule, "skip", "skipped by the caller")
        else:
            try:
                outcome = Outcome(rule, "pass", getattr(checker, rule.replace("-", "_"))())
            except Warning:  # a soft issue that the caller's filters made an error
                _halt_quietly(plant)
                raise
            except Exception as exc:
                message = str(exc) if isinstance(exc, Broken) else f"raised {exc!r}"
                if rule != "protocol":
                    _halt_quietly(plant)
                if on_outcome is not None:
                    on_outcome(Outcome(rule, "fail", message))
                raise PlantCheckError(rule, message, outcomes) from exc
        outcomes.append(outcome)
        if on_outcome is not None:
            on_outcome(outcome)
    return outcomes


def _halt_quietly(plant: Plant) -> None:
    """Zero the plant after a failure; the failure, not a second error, is what to report."""
    with contextlib.suppress(Exception):  # the rule's error propagates, not this one
        plant.halt()


__all__ = ["RULES", "Outcome", "PlantCheckError", "PlantCheckWarning", "check_plant"]
