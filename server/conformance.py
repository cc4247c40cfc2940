"""The plant conformance check: ``check_plant``, one contract for every ``Plant``.

Modelled on Gymnasium's ``check_env``: :func:`check_plant` drives any plant (the kinematic
and pymunk plants, a driver on real robots, a lab's own driver) through the rules of
:data:`RULES` in order, raises :class:`PlantCheckError` naming the first rule that breaks,
with what was expected and what arrived, and warns (:class:`PlantCheckWarning`) about soft
issues that do not break the contract. ``tests/test_plant_conformance.py`` runs it on every
plant of the testbed; ``hrn check-driver SCENARIO`` runs it on a scenario's robots
(docs/robots.md, "Checking a driver: hrn check-driver").

The motions are small and slow: per tick, a random velocity of at most ``speed`` (m/s) per
robot, changing by at most ``accel * dt`` between ticks when ``accel`` is given (so that a
driver's safety filter never has to alter them), about 2 s of commands in all. A failure
halts the plant before the error propagates; only the last rule (``close``) closes it.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from server.errors import Invalid

if TYPE_CHECKING:  # server.plant re-exports check_plant: import it only where it runs
    from server.plant import FloatArray, Plant

#: The rules, in the order they are checked, each with what it asks of a plant.
RULES: dict[str, str] = {
    "protocol": "has count, poses, step, contacts, halt and close (the Plant protocol)",
    "count": "count is the number of robots, an int >= 1",
    "poses": "poses() is a fresh (n, 2) float64 C-contiguous array of finite positions (m)",
    "contacts": "contacts() is a Contacts with (n,) robot and (n_obstacles,) obstacle arrays",
    "zero-step": "step(zero, dt) returns (n, 2) float64 positions and moves nothing",
    "wrong-shape": "a velocity of the wrong shape is refused with a ValueError naming both "
    "shapes, and nothing moves",
    "non-finite": "a NaN or infinite velocity is refused with a ValueError saying 'finite', "
    "nothing moves, and the plant still steps",
    "command-untouched": "step leaves the caller's velocity array as it was",
    "free-motion": "free of contact, every body moves by dt * velocity (within the tolerance), "
    "also when dt changes",
    "halt": "halt() stops every body where it is, and zero commands keep it there",
    "no-contact": "the small motions of the check touched nothing",
    "close": "close() releases the plant and may be called twice",
}

#: Ticks of the free-motion rule: this many at dt, then as many again minus these at dt / 2.
FREE_TICKS, FREE_TICKS_AT_DT = 100, 60
#: Ticks of zero velocity that must keep a plant still (the zero-step and halt rules).
STILL_TICKS = 20
#: Ticks of motion before the halt.
HALT_TICKS = 30
#: Tolerances (m) up to this count as a simulated plant's: exact to rounding, so the plant
#: must start at ``initial`` and a refused command must leave its poses bit for bit.
EXACT = 1e-6

Status = Literal["pass", "fail", "skip"]


class PlantCheckError(Invalid):
    """A plant broke a rule of :data:`RULES`: ``rule`` names it, the message says what was
    expected and what arrived; ``outcomes`` lists the rules checked before it."""

    def __init__(self, rule: str, message: str, outcomes: list[Outcome]) -> None:
        super().__init__(f"plant check: rule {rule!r} broken: {message}")
        self.rule = rule
        self.reason = message
        self.outcomes = outcomes


class PlantCheckWarning(UserWarning):
    """A soft issue: the plant keeps the contract, but the check could not say much, or a
    trial on it may surprise (e.g. robots far from where the scenario starts them)."""


@dataclass(frozen=True)
class Outcome:
    """One rule's result: ``status`` pass, fail or skip; ``detail`` what was seen or why."""

    rule: str
    status: Status
    detail: str


class _Broken(Exception):
    """Raised inside a rule: the message says what was expected and what arrived."""


@dataclass
class _Checker:
    plant: Plant
    dt: float
    tolerance: float
    want_count: int | None
    initial: FloatArray | None
    want_obstacles: int | None
    speed: float
    accel: float | None
    rng: np.random.Generator
    n: int = 0
    _last: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def exact(self) -> bool:
        return self.tolerance <= EXACT

    # -- helpers ---------------------------------------------------------------------------

    def _velocity(self, dt: float) -> FloatArray:
        """The next command of the check's motion: uniform in [-s, s] per axis with
        s = speed / sqrt(2), so no longer than ``speed``; with ``accel``, each axis changes
        by at most accel * dt / sqrt(2) from the last command, so the vector by at most
        accel * dt."""
        s = self.speed / math.sqrt(2.0)
        target = self.rng.uniform(-s, s, (self.n, 2))
        if self.accel is not None:
            a = self.accel * dt / math.sqrt(2.0)
            target = self._last + np.clip(target - self._last, -a, a)
        self._last = target
        return target.copy()

    def _step(self, velocity: FloatArray, dt: float) -> FloatArray:
        try:
            eta = self.plant.step(velocity, dt)
        except Exception as exc:
            raise _Broken(f"step(velocity, {dt:g}) raised {exc!r}") from exc
        self._positions(eta, f"step(velocity, {dt:g}) returned")
        return eta

    def _zero(self, dt: float) -> FloatArray:
        self._last = np.zeros((self.n, 2))
        return self._step(np.zeros((self.n, 2)), dt)

    def _poses(self) -> FloatArray:
        try:
            eta = self.plant.poses()
        except Exception as exc:
            raise _Broken(f"poses() raised {exc!r}") from exc
        self._positions(eta, "poses() returned")
        return eta

    def _positions(self, eta: object, what: str) -> None:
        shape = (self.n, 2)
        if not isinstance(eta, np.ndarray):
            raise _Broken(f"{what} a {type(eta).__name__}, expected a numpy array {shape} (m)")
        if eta.shape != shape:
            raise _Broken(
                f"{what} shape {eta.shape}, expected {shape} (one (x, y) row per robot, m)"
            )
        if eta.dtype != np.float64:
            raise _Broken(f"{what} dtype {eta.dtype}, expected float64")
        if not np.isfinite(eta).all():
            raise _Broken(f"{what} non-finite positions: {eta.tolist()}")

    def _still(self, eta: FloatArray, before: FloatArray, what: str, exact: bool) -> None:
        """``eta`` must equal ``before`` (bit for bit when ``exact``, else within the
        tolerance)."""
        diff = float(np.abs(eta - before).max())
        limit = 0.0 if exact else self.tolerance
        if diff > limit:
            robot = int(np.argmax(np.abs(eta - before).max(axis=1))) + 1
            raise _Broken(
                f"{what}: robot {robot} moved {diff:.3g} m, expected "
                + ("no change at all" if exact else f"at most {self.tolerance:g} m")
            )

    # -- the rules, in the order of RULES --------------------------------------------------

    def protocol(self) -> str:
        from server.plant import Plant

        members = ("count", "poses", "step", "contacts", "halt", "close")
        missing = [m for m in members if not hasattr(self.plant, m)]
        missing += [
            m for m in members[1:] if m not in missing and not callable(getattr(self.plant, m))
        ]
        if missing or not isinstance(self.plant, Plant):
            raise _Broken(
                f"{type(self.plant).__name__} lacks {', '.join(missing)}: a Plant has count, "
                "poses(), step(velocity, dt), contacts(), halt() and close()"
            )
        inner = getattr(self.plant, "plant", None)  # a wrapper such as Paced: name both
        name = type(self.plant).__name__ + (f"({type(inner).__name__})" if inner else "")
        return f"{name} has every member of Plant"

    def count(self) -> str:
        n = self.plant.count
        if isinstance(n, bool) or not isinstance(n, int):
            raise _Broken(f"count is a {type(n).__name__} ({n!r}), expected an int")
        if n < 1:
            raise _Broken(f"count is {n}, expected at least 1 robot")
        if self.want_count is not None and n != self.want_count:
            raise _Broken(f"count is {n}, expected {self.want_count} (the scenario's robots)")
        self.n = n
        self._last = np.zeros((n, 2))
        return f"{n} robots"

    def poses(self) -> str:
        eta = self._poses()
        if not eta.flags.c_contiguous:
            raise _Broken("poses() returned an array that is not C-contiguous")
        if self.initial is not None:
            start = np.asarray(self.initial, dtype=np.float64).reshape(self.n, 2)
            off = float(np.abs(eta - start).max())
            if self.exact and off > self.tolerance:
                raise _Broken(
                    f"poses() is {off:.3g} m from the initial positions it was given "
                    f"(tolerance {self.tolerance:g} m): a simulated plant starts there"
                )
            if not self.exact and off > self.tolerance:
                warnings.warn(
                    PlantCheckWarning(
                        f"the robots stand up to {off:.3g} m from the scenario's initial "
                        f"positions (tolerance {self.tolerance:g} m)"
                    ),
                    stacklevel=3,
                )
        keep = eta.copy()
        eta[:] = -99.0  # the caller's copy: the plant must not care
        again = self._poses()
        if np.any(again == -99.0):
            raise _Broken(
                "poses() returned the plant's own array: writing into it changed the "
                "plant; expected a fresh array the caller may keep"
            )
        if self._poses() is self._poses():
            raise _Broken("poses() returned the same array twice, expected a fresh one")
        self._still(again, keep, "poses() read twice", exact=self.exact)
        return f"{self.n} x 2 float64 positions, fresh on every call"

    def contacts(self) -> str:
        from server.plant import Contacts

        c = self.plant.contacts()
        if not isinstance(c, Contacts):
            raise _Broken(f"contacts() returned a {type(c).__name__}, expected Contacts")
        lengths = {"robot_events": self.n, "robot_time": self.n}
        if self.want_obstacles is not None:
            k = self.want_obstacles
            lengths |= {"obstacle_events": k, "obstacle_time": k}
        for name, kind in (
            ("robot_events", np.integer),
            ("robot_time", np.floating),
            ("obstacle_events", np.integer),
            ("obstacle_time", np.floating),
        ):
            a = getattr(c, name)
            if not isinstance(a, np.ndarray) or a.ndim != 1:
                raise _Broken(f"contacts().{name} is {a!r}, expected a 1-D numpy array")
            if name in lengths and a.shape != (lengths[name],):
                raise _Broken(f"contacts().{name} has shape {a.shape}, expected ({lengths[name]},)")
            if not np.issubdtype(a.dtype, kind):
                raise _Broken(f"contacts().{name} has dtype {a.dtype}, expected {kind.__name__}")
        if c.obstacle_events.shape != c.obstacle_time.shape:
            raise _Broken(
                f"contacts().obstacle_events has shape {c.obstacle_events.shape} but "
                f"obstacle_time {c.obstacle_time.shape}: one entry per obstacle in both"
            )
        return f"{self.n} robots, {len(c.obstacle_events)} obstacles"

    def zero_step(self) -> str:
        before = self._poses()
        for _ in range(STILL_TICKS):
            eta = self._zero(self.dt)
        self._still(eta, before, f"{STILL_TICKS} steps of zero velocity", exact=False)
        self._still(self._poses(), before, "poses() after zero steps", exact=False)
        return f"{STILL_TICKS} ticks of zero velocity at dt = {self.dt:g} s moved nothing"

    def _refused(self, velocity: FloatArray, what: str, needle: str | None) -> str:
        before = self._poses()
        try:
            self.plant.step(velocity, self.dt)
        except ValueError as exc:
            message = str(exc)
        except Exception as exc:
            raise _Broken(f"step with {what} raised {exc!r}, expected a ValueError") from exc
        else:
            raise _Broken(f"step with {what} was accepted, expected a ValueError")
        if needle is not None and needle not in message:
            raise _Broken(
                f"step with {what} raised ValueError({message!r}), expected it to say {needle!r}"
            )
        self._still(self._poses(), before, f"after refusing {what}", exact=self.exact)
        return message

    def wrong_shape(self) -> str:
        n, right = self.n, (self.n, 2)
        candidates = [(n, 3), (n - 1, 2), (n + 1, 2), (2 * n,), (2, n), ()]
        shapes = [s for s in candidates if s != right]
        for shape in shapes:
            message = self._refused(np.zeros(shape), f"a velocity of shape {shape}", None)
            for named in (right, shape):
                if str(named) not in message:
                    raise _Broken(
                        f"a velocity of shape {shape} was refused with ValueError({message!r}),"
                        f" expected a message naming the shape expected {right} and the "
                        f"shape that arrived {shape}"
                    )
        self._last = np.zeros((n, 2))
        return f"{len(shapes)} wrong shapes refused, each message naming {right} and the shape sent"

    def non_finite(self) -> str:
        for bad in (math.nan, math.inf, -math.inf):
            v = np.zeros((self.n, 2))
            v[self.n // 2, 1] = bad
            self._refused(v, f"a velocity holding {bad}", "finite")
            before = self._poses()
            self._still(self._zero(self.dt), before, "a zero step after the refusal", False)
        return "NaN, inf and -inf refused; the plant stepped on"

    def command_untouched(self) -> str:
        v = self._velocity(self.dt)
        sent = v.copy()
        self._step(v, self.dt)
        if not np.array_equal(v, sent, equal_nan=True):
            raise _Broken(
                f"step changed the velocity it was given: sent {sent.tolist()}, "
                f"afterwards {v.tolist()}; a plant must copy what it alters"
            )
        self._zero(self.dt)
        return "the velocity array was left as it was"

    def free_motion(self) -> str:
        expected = self._poses()
        worst, travel = 0.0, 0.0
        eta = expected
        for k in range(FREE_TICKS):
            dt = self.dt if k < FREE_TICKS_AT_DT else self.dt / 2  # a change of tick length
            v = self._velocity(dt)
            eta = self._step(v, dt)
            expected = expected + dt * v
            travel += dt * float(np.sqrt((v * v).sum(axis=1)).max())
            err = np.sqrt(((eta - expected) ** 2).sum(axis=1))
            worst = max(worst, float(err.max()))
            if err.max() > self.tolerance:
                robot = int(np.argmax(err)) + 1
                raise _Broken(
                    f"tick {k} (dt = {dt:g} s): robot {robot} is at {_xy(eta[robot - 1])}, "
                    f"{err.max():.3g} m from eta + dt v = {_xy(expected[robot - 1])} "
                    f"(tolerance {self.tolerance:g} m)"
                )
        self._still(self._poses(), eta, "poses() after the last step", exact=self.exact)
        if travel <= self.tolerance:
            warnings.warn(
                PlantCheckWarning(
                    f"the free motion took the bodies at most {travel:.3g} m, no more than "
                    f"the tolerance {self.tolerance:g} m: a plant that never moves would pass "
                    "too (raise speed or lower the tolerance)"
                ),
                stacklevel=3,
            )
        return (
            f"{FREE_TICKS} ticks (dt = {self.dt:g} s, then {self.dt / 2:g} s) followed "
            f"eta + dt v within {worst:.2g} m (tolerance {self.tolerance:g} m)"
        )

    def halt(self) -> str:
        for _ in range(HALT_TICKS):
            self._step(self._velocity(self.dt), self.dt)
        moving = self._poses()
        try:
            self.plant.halt()
        except Exception as exc:
            raise _Broken(f"halt() raised {exc!r}") from exc
        self._last = np.zeros((self.n, 2))
        halted = self._poses()
        self._still(halted, moving, "halt()", exact=False)
        for _ in range(STILL_TICKS):
            self._zero(self.dt)
        self._still(self._poses(), halted, f"{STILL_TICKS} zero steps after halt()", False)
        return f"stopped after {HALT_TICKS} ticks of motion, and stayed still"

    def no_contact(self) -> str:
        c = self.plant.contacts()
        touched = {
            "robot_events": int(c.robot_events.sum()),
            "wall_events": int(c.wall_events),
            "robot_robot_events": int(c.robot_robot_events),
        }
        if any(touched.values()) or c.wall_time != 0.0 or c.robot_time.any():
            raise _Broken(
                f"contacts() counted {touched} (wall_time {c.wall_time:g} s) after motions of "
                "a few mm in free space, expected none"
            )
        d = c.as_dict()
        per_robot = d["robot_events"]
        if d["total_events"] != 0 or not isinstance(per_robot, list) or len(per_robot) != self.n:
            raise _Broken(f"contacts().as_dict() is {d}, expected no events, {self.n} robots")
        return "no contact counted"

    def close(self) -> str:
        for attempt in ("close()", "a second close()"):
            try:
                self.plant.close()
            except Exception as exc:
                raise _Broken(f"{attempt} raised {exc!r}; close must be idempotent") from exc
        return "closed twice without error"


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
    checker = _Checker(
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
                message = str(exc) if isinstance(exc, _Broken) else f"raised {exc!r}"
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


def _xy(p: FloatArray) -> str:
    return f"({p[0]:.4f}, {p[1]:.4f}) m"


__all__ = ["RULES", "Outcome", "PlantCheckError", "PlantCheckWarning", "check_plant"]
