"""The pymunk plant: robots as rigid discs that stop at walls, obstacles and each other.

Each robot is a dynamic pymunk circle (mass 1 kg, infinite moment so it never turns, no
friction, elasticity 0) in a space without gravity or damping. The field's four walls and every
obstacle are static shapes. Contacts are counted by pymunk collision handlers.

How a tick drives the bodies
----------------------------
Chipmunk's ``cpSpaceStep(h)`` integrates **positions first**, with the velocity the previous
step left, then velocities (from the force), then the contact impulses. We drive each robot by
the force f = m (u - v) / h, so that at the end of the step its velocity is u unless a contact
changed it: the contact solver has the last word on the velocity. (Assigning
``body.velocity = u`` before every step instead overwrites the contact's correction, and a robot
pressed against a wall creeps through it.)

Because positions move with the velocity of the step before, the body position lags the command
by one step. So the pose we report is where Chipmunk's next position integration will put the
body, eta = p + h v: free of contact this reproduces the kinematic update
eta[k+1] = eta[k] + dt u[k] exactly (to rounding), from the first tick on.

A tick is split into N equal substeps so that no body travels more than ``travel`` (1 mm by
default) per substep: contacts are only found once shapes overlap, so that bounds the
penetration at impact, and makes tunnelling through a thin obstacle impossible. N = 1 whenever
every robot is slow enough, which is the usual case. The force is applied in the first substep
only (Chipmunk clears forces after each step); in the others the bodies keep the velocity the
contacts left them.

Speed: forces are set, and positions and velocities read, with ``pymunk.batch`` (one call
each way) for every n, rather than a Python loop over the bodies' ``force``, ``position`` and
``velocity`` properties: it is faster at six robots already, and by far at a thousand. What a
tick costs, with one substep and with several, is in docs/speed.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pymunk
import pymunk.autogeometry
import pymunk.batch as batch

from server.plant import Contacts, FloatArray, check_velocity
from server.scenario import Box, Circle, Polygon, Scenario, Segment
from server.speed import cap_rows

Obstacle = Box | Circle | Segment | Polygon

#: Collision types of the three kinds of shape.
_ROBOT, _WALL, _OBSTACLE = 1, 2, 3
#: Target keys of contact pairs that are not a robot (robots are 0..n-1).
_WALL_KEY = -1

_FORCE = batch.BodyFields.FORCE
_POSITION = batch.BodyFields.POSITION
_POS_VEL = batch.BodyFields.POSITION | batch.BodyFields.VELOCITY


class PymunkPlant:
    """Robots as rigid discs in a walled field with static obstacles (satisfies ``Plant``).

    Parameters
    ----------
    initial : array with shape (n, 2)
        Initial body positions eta_i(0) = q_i(0) + d_i (m).
    radius : float
        Body radius of every robot (m).
    width, height : float
        The field [0, width] x [0, height] (m), walled on all four sides.
    obstacles : sequence of Box, Circle, Segment or Polygon
        Static obstacles (m); contacts are counted per obstacle in this order.
    max_speed : float, optional
        Cap on each robot's commanded speed (m/s): a faster command is scaled down to it, its
        direction kept. None means no cap.
    travel : float
        Most distance a body may travel in one substep (m); bounds the penetration at impact.
    max_substeps : int
        Most substeps per tick, whatever the speed (a guard against absurd commands; past it
        the penetration bound no longer holds).
    grace : float
        A pair that touches again within this many seconds of parting continues the same
        contact event (s). Sliding along a curved surface, a body parts from it by a few
        micrometres and strikes it again a tick later; that is one collision, not many.
    """

    def __init__(
        self,
        initial: FloatArray,
        radius: float,
        width: float,
        height: float,
        obstacles: Sequence[Obstacle] = (),
        max_speed: float | None = None,
        *,
        travel: float = 1e-3,
        max_substeps: int = 64,
        grace: float = 0.1,
    ) -> None:
        eta = np.array(initial, dtype=np.float64, order="C")
        if eta.ndim != 2 or eta.shape[1] != 2 or len(eta) == 0:
            raise ValueError(f"initial must have shape (n, 2) with n >= 1, got {eta.shape}")
        if not np.isfinite(eta).all():
            raise ValueError("initial positions must be finite numbers (m)")
        for name, value in (("radius", radius), ("width", width), ("height", height)):
            if not 0.0 < value < math.inf:
                raise ValueError(f"{name} must be a positive finite number (m), got {value!r}")
        if max_speed is not None and not 0.0 < max_speed < math.inf:
            raise ValueError(f"max_speed must be positive and finite (m/s), got {max_speed!r}")
        if not 0.0 < travel < math.inf:
            raise ValueError(f"travel must be positive and finite (m), got {travel!r}")
        if max_substeps < 1:
            raise ValueError(f"max_substeps must be >= 1, got {max_substeps!r}")
        if not 0.0 <= grace < math.inf:
            raise ValueError(f"grace must be >= 0 and finite (s), got {grace!r}")

        n = len(eta)
        self._n = n
        self._shape = (n, 2)
        self._radius = float(radius)
        self._max_speed = None if max_speed is None else float(max_speed)
        self._travel = float(travel)
        self._max_substeps = int(max_substeps)
        self._closed = False

        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0
        space.collision_slop = 1e-4  # m; the default 0.1 is larger than a robot
        self._space = space

        self._bodies: list[pymunk.Body] = []
        self._robot_of: dict[pymunk.Shape, int] = {}
        for i, (x, y) in enumerate(eta.tolist()):
            body = pymunk.Body(1.0, math.inf)
            body.position = (x, y)
            shape = pymunk.Circle(body, self._radius)
            shape.elasticity = 0.0
            shape.friction = 0.0
            shape.collision_type = _ROBOT
            space.add(body, shape)
            self._bodies.append(body)
            self._robot_of[shape] = i

        static = space.static_body
        # Walls: thick boxes just outside the field, so nothing can tunnel through them.
        t = max(width, height)
        walls = [
            pymunk.Poly.create_box_bb(static, pymunk.BB(-t, -t, width + t, 0.0)),
            pymunk.Poly.create_box_bb(static, pymunk.BB(-t, height, width + t, height + t)),
            pymunk.Poly.create_box_bb(static, pymunk.BB(-t, 0.0, 0.0, height)),
            pymunk.Poly.create_box_bb(static, pymunk.BB(width, 0.0, width + t, height)),
        ]
        for wall in walls:
            _static_style(wall, _WALL)
            space.add(wall)

        self._obstacle_of: dict[pymunk.Shape, int] = {}
        self._n_obstacles = len(obstacles)
        for k, ob in enumerate(obstacles):
            for part in _obstacle_shapes(static, ob):
                _static_style(part, _OBSTACLE)
                space.add(part)
                self._obstacle_of[part] = k

        # Contact bookkeeping: how many shape pairs touch per (robot, target) pair, where the
        # target is another robot (its index), the walls (_WALL_KEY) or obstacle k (-2 - k).
        self._contacts = Contacts.zeros(n, self._n_obstacles)
        self._touching: dict[tuple[int, int], int] = {}
        # When each pair last stopped touching (s of plant time): a pair that touches again
        # within ``grace`` seconds continues its contact rather than starting a new one.
        self._left: dict[tuple[int, int], float] = {}
        self._clock = 0.0
        self._grace = float(grace)
        self._robot_active = np.zeros(n, dtype=np.int64)
        self._obstacle_active = np.zeros(self._n_obstacles, dtype=np.int64)
        self._wall_active = 0
        space.on_collision(_ROBOT, _ROBOT, begin=self._begin_robot, separate=self._separate_robot)
        space.on_collision(_ROBOT, _WALL, begin=self._begin_wall, separate=self._separate_wall)
        space.on_collision(
            _ROBOT, _OBSTACLE, begin=self._begin_obstacle, separate=self._separate_obstacle
        )

        # Batch buffers. Bodies come in native order: the robots as added, then the static body.
        ids = batch.Buffer()
        batch.get_space_bodies(space, batch.BodyFields.BODY_ID, ids)
        order = list(memoryview(ids.int_buf()).cast("P"))
        expected = [b.id for b in self._bodies] + [static.id]
        if order != expected:
            raise RuntimeError(
                "pymunk.batch iterates bodies in an unexpected order: expected the robots in "
                "the order added, then the static body"
            )
        self._force = np.zeros((n + 1, 2))  # the static body's row stays zero
        self._force_buf = batch.Buffer()
        self._force_buf.set_float_buf(self._force)
        self._get_buf = batch.Buffer()
        self._eta = eta
        self._rec = self._read()  # (n + 1, 4) rows [x, y, vx, vy], a view of _get_buf
        self._h_last: float | None = None  # last substep length; None while v = 0
        # eta = [x, y, vx, vy] @ _predict = p + h v, with h the last substep length.
        self._predict = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> PymunkPlant:
        """The plant of a scenario: bodies at eta_i(0) = q_i(0) + d_i, its field, radius,
        obstacles and speed cap."""
        eta0 = np.array(scenario.initial_list(), dtype=np.float64) + np.array(
            scenario.offset_list(), dtype=np.float64
        )
        return cls(
            eta0,
            radius=scenario.robots.radius,
            width=scenario.field.width,
            height=scenario.field.height,
            obstacles=scenario.obstacles,
            max_speed=scenario.robots.max_speed,
        )

    # -- Plant -------------------------------------------------------------------------------

    @property
    def count(self) -> int:
        """Number of robots n."""
        return self._n

    @property
    def space(self) -> pymunk.Space:
        """The pymunk space (for drawing and tests; do not step it yourself)."""
        return self._space

    def poses(self) -> FloatArray:
        """Body positions eta, shape (n, 2), m. A fresh array the caller may keep."""
        return self._eta.copy()

    def step(self, velocity: FloatArray, dt: float) -> FloatArray:
        """Drive every body with ``velocity`` for ``dt`` seconds.

        Parameters
        ----------
        velocity : array with shape (n, 2)
            Commanded world-frame velocity of each robot (m/s), capped at ``max_speed``.
        dt : float
            Tick length (s), positive.

        Returns
        -------
        array with shape (n, 2)
            New body positions eta (m). Reused by the next call: copy it to keep it.

        Raises
        ------
        TypeError
            If ``velocity`` is not a numpy array.
        ValueError
            If ``velocity`` has the wrong shape or a non-finite entry, or ``dt`` is not a
            positive finite number.
        RuntimeError
            If the plant is closed.
        """
        # One dot product checks finiteness and bounds every speed: |u_i|^2 <= sumsq.
        sumsq = check_velocity(velocity, self._shape)
        if not 0.0 < dt < math.inf:
            raise ValueError(f"dt must be a positive finite number (s), got {dt!r}")
        if self._closed:
            raise RuntimeError("the plant is closed")
        u = velocity
        ms = self._max_speed
        travel = self._travel
        substeps = 1
        if sumsq * dt * dt > travel * travel or (ms is not None and sumsq > ms * ms):
            top2 = _top_speed_squared(u)
            if ms is not None and top2 > ms * ms:
                u = cap_rows(u, ms)
                top2 = ms * ms
            substeps = min(self._max_substeps, max(1, math.ceil(math.sqrt(top2) * dt / travel)))
        h = dt / substeps

        n = self._n
        if h != self._h_last:
            self._retime(h)
        force = self._force[:n]
        np.subtract(u, self._rec[:n, 2:], out=force)  # mass 1 kg: f = (u - v) / h
        force *= 1.0 / h
        space = self._space
        batch.set_space_bodies(space, _FORCE, self._force_buf)
        for _ in range(substeps):
            space.step(h)
            self._clock += h
            if self._touching:
                self._add_contact_time(h)
        rec = self._rec = self._read()
        eta = self._eta
        np.dot(rec[:n], self._predict, out=eta)  # eta = p + h v, one call
        self._h_last = h
        return eta

    def contacts(self) -> Contacts:
        """Contact counts so far (the live object: it keeps counting).

        An event is a robot starting to touch something: another robot (one event for each of
        the two robots, one ``robot_robot_events``), the walls (touching two walls at once in a
        corner is still one contact) or an obstacle, unless the two parted less than ``grace``
        seconds before (then the contact continues). Times are seconds actually touching:
        ``robot_time[i]`` while robot i touches anything, ``obstacle_time[k]`` while any robot
        touches obstacle k, ``wall_time`` while any robot touches a wall.
        """
        return self._contacts

    def halt(self) -> None:
        """Stop every body at once where it is reported (``poses()``): zero velocity."""
        if self._closed:
            return
        n = self._n
        rec = np.empty((n + 1, 4))
        rec[:n, :2] = self._eta
        rec[:n, 2:] = 0.0
        rec[n] = self._rec[n]  # the static body keeps its own values
        buf = batch.Buffer()
        buf.set_float_buf(rec)
        batch.set_space_bodies(self._space, _POS_VEL, buf)
        self._rec = self._read()
        self._h_last = None

    def close(self) -> None:
        """Halt, then refuse further steps. Idempotent."""
        if not self._closed:
            self.halt()
            self._closed = True

    # -- internals ---------------------------------------------------------------------------

    def _read(self) -> FloatArray:
        """Every body's [x, y, vx, vy], shape (n + 1, 4), the static body last; a view of the
        batch buffer, valid until the next read."""
        buf = self._get_buf
        buf.clear()
        batch.get_space_bodies(self._space, _POS_VEL, buf)
        return np.ndarray((self._n + 1, 4), dtype=np.float64, buffer=buf.float_buf())

    def _retime(self, h: float) -> None:
        """Prepare for substeps of length ``h`` instead of the last one: move the bodies so
        that the next position integration, over ``h``, still lands them on the reported poses
        (p = eta - h v), and predict with ``h`` from now on."""
        n = self._n
        if self._h_last is not None:
            pos = self._rec[:, :2].copy()  # the static body keeps its own position
            pos[:n] = self._eta - h * self._rec[:n, 2:]
            buf = batch.Buffer()
            buf.set_float_buf(pos)
            batch.set_space_bodies(self._space, _POSITION, buf)
        self._predict[2, 0] = self._predict[3, 1] = h

    def _add_contact_time(self, h: float) -> None:
        c = self._contacts
        c.robot_time += h * (self._robot_active > 0)
        if self._n_obstacles:
            c.obstacle_time += h * (self._obstacle_active > 0)
        if self._wall_active:
            c.wall_time += h

    def _pair(self, arbiter: pymunk.Arbiter, table: dict[pymunk.Shape, int]) -> tuple[int, int]:
        """(robot index, index in ``table``) of an arbiter between a robot and another shape."""
        a, b = arbiter.shapes
        if a not in self._robot_of:
            a, b = b, a
        return self._robot_of[a], table[b]

    def _touch(self, i: int, key: int) -> tuple[bool, bool]:
        """One more touching shape pair for (robot i, key). Returns (the pair starts touching,
        that is a new event: the pair had not touched for longer than the grace period)."""
        pair = (i, key)
        count = self._touching.get(pair, 0)
        self._touching[pair] = count + 1
        if count:
            return False, False
        self._robot_active[i] += 1
        left = self._left.pop(pair, None)
        new = left is None or self._clock - left > self._grace
        if new:
            self._contacts.robot_events[i] += 1
        return True, new

    def _untouch(self, i: int, key: int) -> bool:
        """One touching shape pair fewer for (robot i, key); True if they no longer touch."""
        pair = (i, key)
        count = self._touching.get(pair, 0)
        if count == 0:
            return False  # a separate without a begin (shape removal); nothing to undo
        if count > 1:
            self._touching[pair] = count - 1
            return False
        del self._touching[pair]
        self._left[pair] = self._clock
        self._robot_active[i] -= 1
        return True

    def _begin_robot(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        i, j = self._pair(arbiter, self._robot_of)
        _, new = self._touch(i, j)
        self._touch(j, i)
        if new:
            self._contacts.robot_robot_events += 1

    def _separate_robot(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        i, j = self._pair(arbiter, self._robot_of)
        self._untouch(i, j)
        self._untouch(j, i)

    def _begin_wall(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        i = self._robot_of[_robot_shape(arbiter, self._robot_of)]
        starts, new = self._touch(i, _WALL_KEY)
        self._wall_active += starts
        self._contacts.wall_events += new

    def _separate_wall(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        i = self._robot_of[_robot_shape(arbiter, self._robot_of)]
        self._wall_active -= self._untouch(i, _WALL_KEY)

    def _begin_obstacle(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        i, k = self._pair(arbiter, self._obstacle_of)
        starts, new = self._touch(i, -2 - k)
        self._obstacle_active[k] += starts
        self._contacts.obstacle_events[k] += new

    def _separate_obstacle(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        i, k = self._pair(arbiter, self._obstacle_of)
        self._obstacle_active[k] -= self._untouch(i, -2 - k)


def _top_speed_squared(u: FloatArray) -> float:
    """max_i |u_i|^2 of velocities with shape (n, 2) ((m/s)^2)."""
    if len(u) <= 32:  # plain Python beats numpy's per-call cost here (docs/speed.md)
        return float(max(x * x + y * y for x, y in u.tolist()))
    return float(np.einsum("ij,ij->i", u, u).max())


def _robot_shape(arbiter: pymunk.Arbiter, robots: dict[pymunk.Shape, int]) -> pymunk.Shape:
    a, b = arbiter.shapes
    return a if a in robots else b


def _static_style(shape: pymunk.Shape, collision_type: int) -> None:
    shape.elasticity = 0.0
    shape.friction = 0.0
    shape.collision_type = collision_type


def _obstacle_shapes(static: pymunk.Body, ob: Obstacle) -> list[pymunk.Shape]:
    """The static shapes of one obstacle (m): a box or convex polygon is one Poly, a concave
    polygon its convex parts, a segment a Segment of radius thickness / 2."""
    if isinstance(ob, Box):
        return [pymunk.Poly.create_box_bb(static, pymunk.BB(*ob.min, *ob.max))]
    if isinstance(ob, Circle):
        return [pymunk.Circle(static, ob.radius, offset=ob.center)]
    if isinstance(ob, Segment):
        return [pymunk.Segment(static, ob.a, ob.b, ob.thickness / 2)]
    return [pymunk.Poly(static, part) for part in _convex_parts(ob.points)]


def _convex_parts(points: Sequence[tuple[float, float]]) -> list[list[tuple[float, float]]]:
    """A simple polygon (m, either winding) as convex polygons covering it."""
    pts = [(float(x), float(y)) for x, y in points]
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts.pop()
    area2 = sum(
        x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1], strict=True)
    )
    if area2 < 0:
        pts.reverse()
    turns = [
        (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        for (x0, y0), (x1, y1), (x2, y2) in zip(
            pts, pts[1:] + pts[:1], pts[2:] + pts[:2], strict=True
        )
    ]
    if all(turn >= 0 for turn in turns):
        return [pts]
    hulls = pymunk.autogeometry.convex_decomposition([*pts, pts[0]], 0.0)
    return [[(float(p.x), float(p.y)) for p in hull] for hull in hulls]
