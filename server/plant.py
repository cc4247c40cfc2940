"""The plant: whatever moves the robots' bodies. One interface for simulation and hardware.

The simulation hands a plant one world-frame velocity command per robot per tick and reads the
bodies' positions back; it never knows whether the bodies are numbers (``KinematicPlant``),
rigid bodies with contact (``server.physics.PymunkPlant``) or real robots (``server.drivers``).
:func:`check_plant` (``server.conformance``) checks any implementation against the same
contract, as Gymnasium's ``check_env`` checks any environment: the tests run it on every plant
of the testbed, and ``hrn check-driver`` on a lab's robots.

Conventions: positions are body positions eta_i = q_i + d_i (m), arrays of shape (n, 2),
float64, C-contiguous, row i-1 for robot i; velocities (m/s) likewise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from server.conformance import check_plant as check_plant

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class Contacts:
    """Contact counts so far. An *event* is the start of a contact; *time* is seconds spent
    touching. Robot arrays have shape (n,); obstacle arrays shape (n_obstacles,), in the
    scenario's order; the field's four walls are counted together as ``wall_*``."""

    robot_events: IntArray
    robot_time: FloatArray
    obstacle_events: IntArray
    obstacle_time: FloatArray
    wall_events: int = 0
    wall_time: float = 0.0
    robot_robot_events: int = 0

    @classmethod
    def zeros(cls, n_robots: int, n_obstacles: int) -> Contacts:
        return cls(
            robot_events=np.zeros(n_robots, dtype=np.int64),
            robot_time=np.zeros(n_robots),
            obstacle_events=np.zeros(n_obstacles, dtype=np.int64),
            obstacle_time=np.zeros(n_obstacles),
        )

    def as_dict(self) -> dict[str, object]:
        return {
            "robot_events": self.robot_events.tolist(),
            "robot_time": self.robot_time.tolist(),
            "obstacle_events": self.obstacle_events.tolist(),
            "obstacle_time": self.obstacle_time.tolist(),
            "wall_events": int(self.wall_events),
            "wall_time": float(self.wall_time),
            "robot_robot_events": int(self.robot_robot_events),
            "total_events": int(self.robot_events.sum()),
        }


def check_velocity(velocity: FloatArray, shape: tuple[int, ...]) -> float:
    """Check a velocity command; return its sum of squares sum_i |v_i|^2 ((m/s)^2).

    Raises TypeError unless ``velocity`` is a numpy array, ValueError unless it has ``shape``
    (n, 2) and finite entries. Cheap enough for every tick (docs/speed.md): a shape
    comparison and one dot product, which is NaN or infinite exactly when an entry is (or when
    a speed exceeds ~1e154 m/s, which is refused too).
    """
    if not isinstance(velocity, np.ndarray):
        raise TypeError(
            f"velocity must be a numpy array with shape {shape} (m/s), "
            f"got {type(velocity).__name__}"
        )
    if velocity.shape != shape:
        raise ValueError(
            f"velocity must have shape {shape} (one (vx, vy) row per robot, m/s), "
            f"got {velocity.shape}"
        )
    sumsq = float(np.vdot(velocity, velocity))
    if not math.isfinite(sumsq):
        if np.isfinite(velocity).all():
            raise ValueError("velocity is too large to be a speed (|v| > 1e150 m/s)")
        raise ValueError("velocity must be finite (m/s): got NaN or infinity")
    return sumsq


@runtime_checkable
class Plant(Protocol):
    """What moves the bodies."""

    @property
    def count(self) -> int:
        """Number of robots n."""
        ...

    def poses(self) -> FloatArray:
        """Body positions eta, shape (n, 2), m. A fresh array the caller may keep."""
        ...

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        """Drive every body with ``velocity`` (shape (n, 2), m/s, world frame) for ``dt``
        seconds and return the new body positions, shape (n, 2), m. Free of contact a body
        moves by exactly ``dt * velocity``; with contact it moves by what the contact allows.
        The returned array may be reused by the plant: copy it to keep it."""
        ...

    def contacts(self) -> Contacts:
        """Contact counts so far."""
        ...

    def halt(self) -> None:
        """Stop every body at once (an emergency stop): zero velocity, now."""
        ...

    def close(self) -> None:
        """Release whatever the plant holds (sockets, ports); halts first. Idempotent."""
        ...


@dataclass
class KinematicPlant:
    """The paper's plant (eq. integrator): eta_i[k+1] = eta_i[k] + h v_i, exactly, no contact.

    Parameters
    ----------
    initial : array with shape (n, 2)
        Initial body positions eta_i(0) (m).
    n_obstacles : int
        Only so that ``contacts()`` has the same shape as the physics plant's.
    """

    initial: FloatArray
    n_obstacles: int = 0
    _eta: FloatArray = field(init=False, repr=False)
    _contacts: Contacts = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._eta = np.array(self.initial, dtype=np.float64, order="C").reshape(-1, 2)
        self._contacts = Contacts.zeros(len(self._eta), self.n_obstacles)

    @property
    def count(self) -> int:
        return len(self._eta)

    def poses(self) -> FloatArray:
        return self._eta.copy()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        """eta += dt * velocity (shape (n, 2), m/s); returns eta, reused by the next call.
        Raises as ``check_velocity`` does, before changing anything."""
        check_velocity(velocity, self._eta.shape)
        self._eta += dt * velocity
        return self._eta

    def contacts(self) -> Contacts:
        return self._contacts

    def halt(self) -> None:
        """Nothing moves between steps in a kinematic plant."""

    def close(self) -> None:
        """Nothing to release."""
