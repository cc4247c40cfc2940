"""The rules of the plant conformance check (server/conformance.py), one method each.

:data:`RULES` names them in the order they are checked, with what each asks of a plant;
:class:`Checker` drives one plant through them, each method returning what it saw or
raising :class:`Broken` with what was expected and what arrived, and warning
(:class:`PlantCheckWarning`) about soft issues. Running them in order, reporting outcomes
and halting the plant on a failure is :func:`server.conformance.check_plant`.

The motions are small and slow: per tick, a random velocity of at most ``speed`` (m/s) per
robot, changing by at most ``accel * dt`` between ticks when ``accel`` is given (so that a
driver's safety filter never has to alter them), about 2 s of commands in all.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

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


class PlantCheckWarning(UserWarning):
    """A soft issue: the plant keeps the contract, but the check could not say much, or a
    trial on it may surprise (e.g. robots far from where the scenario starts them)."""


class Broken(Exception):
    """Raised inside a rule: the message says what was expected and what arrived."""


@dataclass
class Checker:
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
            raise Broken(f"step(velocity, {dt:g}) raised {exc!r}") from exc
        self._positions(eta, f"step(velocity, {dt:g}) returned")
        return eta

    def _zero(self, dt: float) -> FloatArray:
        self._last = np.zeros((self.n, 2))
        return self._step(np.zeros((self.n, 2)), dt)

    def _poses(self) -> FloatArray:
        try:
            eta = self.plant.poses()
        except Exception as exc:
            raise Broken(f"poses() raised {exc!r}") from exc
        self._positions(eta, "poses() returned")
        return eta

    def _positions(self, eta: object, what: str) -> None:
        shape = (self.n, 2)
        if not isinstance(eta, np.ndarray):
            raise Broken(f"{what} a {type(eta).__name__}, expected a numpy array {shape} (m)")
        if eta.shape != shape:
            raise Broken(
                f"{what} shape {eta.shape}, expected {shape} (one (x, y) row per robot, m)"
            )
        if eta.dtype != np.float64:
            raise Broken(f"{what} dtype {eta.dtype}, expected float64")
        if not np.isfinite(eta).all():
            raise Broken(f"{what} non-finite positions: {eta.tolist()}")

    def _still(self, eta: FloatArray, before: FloatArray, what: str, exact: bool) -> None:
        """``eta`` must equal ``before`` (bit for bit when ``exact``, else within the
        tolerance)."""
        diff = float(np.abs(eta - before).max())
        limit = 0.0 if exact else self.tolerance
        if diff > limit:
            robot = int(np.argmax(np.abs(eta - before).max(axis=1))) + 1
            raise Broken(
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
            raise Broken(
                f"{type(self.plant).__name__} lacks {', '.join(missing)}: a Plant has count, "
                "poses(), step(velocity, dt), contacts(), halt() and close()"
            )
        inner = getattr(self.plant, "plant", None)  # a wrapper such as Paced: name both
        name = type(self.plant).__name__ + (f"({type(inner).__name__})" if inner else "")
        return f"{name} has every member of Plant"

    def count(self) -> str:
        n = self.plant.count
        if isinstance(n, bool) or not isinstance(n, int):
            raise Broken(f"count is a {type(n).__name__} ({n!r}), expected an int")
        if n < 1:
            raise Broken(f"count is {n}, expected at least 1 robot")
        if self.want_count is not None and n != self.want_count:
            raise Broken(f"count is {n}, expected {self.want_count} (the scenario's robots)")
        self.n = n
        self._last = np.zeros((n, 2))
        return f"{n} robots"

    def poses(self) -> str:
        eta = self._poses()
        if not eta.flags.c_contiguous:
            raise Broken("poses() returned an array that is not C-contiguous")
        if self.initial is not None:
            start = np.asarray(self.initial, dtype=np.float64).reshape(self.n, 2)
            off = float(np.abs(eta - start).max())
            if self.exact and off > self.tolerance:
                raise Broken(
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
            raise Broken(
                "poses() returned the plant's own array: writing into it changed the "
                "plant; expected a fresh array the caller may keep"
            )
        if self._poses() is self._poses():
            raise Broken("poses() returned the same array twice, expected a fresh one")
        self._still(again, keep, "poses() read twice", exact=self.exact)
        return f"{self.n} x 2 float64 positions, fresh on every call"

    def contacts(self) -> str:
        from server.plant import Contacts

        c = self.plant.contacts()
        if not isinstance(c, Contacts):
            raise Broken(f"contacts() returned a {type(c).__name__}, expected Contacts")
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
                raise Broken(f"contacts().{name} is {a!r}, expected a 1-D numpy array")
            if name in lengths and a.shape != (lengths[name],):
                raise Broken(f"contacts().{name} has shape {a.shape}, expected ({lengths[name]},)")
            if not np.issubdtype(a.dtype, kind):
                raise Broken(f"contacts().{name} has dtype {a.dtype}, expected {kind.__name__}")
        if c.obstacle_events.shape != c.obstacle_time.shape:
            raise Broken(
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
            raise Broken(f"step with {what} raised {exc!r}, expected a ValueError") from exc
        else:
            raise Broken(f"step with {what} was accepted, expected a ValueError")
        if needle is not None and needle not in message:
            raise Broken(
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
                    raise Broken(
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
            raise Broken(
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
                raise Broken(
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
            raise Broken(f"halt() raised {exc!r}") from exc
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
            raise Broken(
                f"contacts() counted {touched} (wall_time {c.wall_time:g} s) after motions of "
                "a few mm in free space, expected none"
            )
        d = c.as_dict()
        per_robot = d["robot_events"]
        if d["total_events"] != 0 or not isinstance(per_robot, list) or len(per_robot) != self.n:
            raise Broken(f"contacts().as_dict() is {d}, expected no events, {self.n} robots")
        return "no contact counted"

    def close(self) -> str:
        for attempt in ("close()", "a second close()"):
            try:
                self.plant.close()
            except Exception as exc:
                raise Broken(f"{attempt} raised {exc!r}; close must be idempotent") from exc
        return "closed twice without error"


def _xy(p: FloatArray) -> str:
    return f"({p[0]:.4f}, {p[1]:.4f}) m"
