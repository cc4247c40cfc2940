"""The pymunk plant: exact free motion, contact that stops bodies, contact counting, speed.

What every plant must do is in ``test_plant_conformance.py``; this file checks what is
particular to rigid bodies with contact.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pymunk
import pymunk.batch as batch
import pytest

from server.physics import PymunkPlant
from server.plant import FloatArray, KinematicPlant
from server.scenario import PAPER_OFFSETS, Box, Circle, Polygon, Scenario, Segment

R = 0.06  # robot radius (m)
W, H = 3.5, 2.5  # field (m)
DT = 0.01  # tick (s)

Obstacle = Box | Circle | Segment | Polygon


def one(x: float, y: float, obstacles: Sequence[Obstacle] = (), grace: float = 0.1) -> PymunkPlant:
    return PymunkPlant(np.array([[x, y]]), R, W, H, obstacles, grace=grace)


def drive(plant: PymunkPlant, velocity: Sequence[Sequence[float]], seconds: float) -> FloatArray:
    """Step with a constant velocity; return the poses of every tick, shape (ticks, n, 2)."""
    v = np.array(velocity, dtype=np.float64)
    track: FloatArray = np.array([plant.step(v, DT).copy() for _ in range(round(seconds / DT))])
    return track


# -- geometry helpers for the checks (independent of the plant) ----------------------------


def _segment_distance(p: FloatArray, a: Sequence[float], b: Sequence[float]) -> FloatArray:
    """Distance of points p (shape (k, 2)) to the segment ab."""
    a_, b_ = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = b_ - a_
    t = np.clip(((p - a_) @ d) / (d @ d), 0.0, 1.0)
    dist: FloatArray = np.hypot(*(p - a_ - t[:, None] * d).T)
    return dist


def _inside_polygon(p: FloatArray, pts: Sequence[Sequence[float]]) -> FloatArray:
    inside = np.zeros(len(p), dtype=bool)
    x, y = p[:, 0], p[:, 1]
    for k in range(len(pts)):
        (x1, y1), (x2, y2) = pts[k], pts[(k + 1) % len(pts)]
        if y1 == y2:
            continue
        crosses = ((y1 > y) != (y2 > y)) & (x < x1 + (y - y1) * (x2 - x1) / (y2 - y1))
        inside ^= crosses
    return inside


def signed_distance(ob: Obstacle, p: FloatArray) -> FloatArray:
    """Distance of the centres p (shape (k, 2)) to the obstacle's surface (m), negative
    inside it."""
    if isinstance(ob, Circle):
        dist: FloatArray = np.hypot(*(p - np.array(ob.center)).T) - ob.radius
        return dist
    if isinstance(ob, Segment):
        return _segment_distance(p, ob.a, ob.b) - ob.thickness / 2
    if isinstance(ob, Box):
        (x0, y0), (x1, y1) = ob.min, ob.max
        pts: list[tuple[float, float]] = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    else:
        pts = list(ob.points)
    d = np.min([_segment_distance(p, pts[k], pts[(k + 1) % len(pts)]) for k in range(len(pts))], 0)
    signed: FloatArray = np.where(_inside_polygon(p, pts), -d, d)
    return signed


# -- free motion ---------------------------------------------------------------------------


def test_first_tick_moves_by_dt_v() -> None:
    plant = one(1.0, 1.0)
    eta = plant.step(np.array([[0.3, -0.2]]), DT)
    np.testing.assert_allclose(eta, [[1.0 + 0.003, 1.0 - 0.002]], rtol=0, atol=1e-12)


def test_free_motion_equals_kinematic_update_every_tick() -> None:
    """Random speeds (so the number of substeps varies from 1 to 10) and three tick lengths
    (so the substep length changes often): still eta[k+1] = eta[k] + dt v[k] to 1e-9 m."""
    rng = np.random.default_rng(1)
    n = 9
    start = np.array([[20.0 + 20 * (i % 3), 20.0 + 20 * (i // 3)] for i in range(n)])
    plant = PymunkPlant(start, R, 80.0, 80.0)
    kin = KinematicPlant(start)
    for k in range(400):
        v = rng.uniform(-1.0, 1.0, (n, 2)) * rng.choice([0.0, 0.01, 0.1, 1.0])
        dt = [0.01, 0.005, 0.02][k % 7 % 3]
        got = plant.step(v, dt)
        want = kin.step(v, dt)
        assert np.abs(got - want).max() < 1e-9, f"tick {k}"
    assert plant.contacts().robot_events.sum() == 0


def test_free_motion_exact_for_a_thousand_robots() -> None:
    n, cols = 1000, 32
    start = np.array([[0.5 + 0.3 * (i % cols), 0.5 + 0.3 * (i // cols)] for i in range(n)])
    plant = PymunkPlant(start, R, 11.0, 11.0)
    kin = KinematicPlant(start)
    rng = np.random.default_rng(2)
    for _ in range(50):
        v = rng.uniform(-0.1, 0.1, (n, 2))
        assert np.abs(plant.step(v, DT) - kin.step(v, DT)).max() < 1e-9
    assert plant.contacts().robot_robot_events == 0


def test_bodies_never_rotate_and_static_body_stays_put() -> None:
    post: list[Obstacle] = [Circle(kind="circle", center=(2.0, 1.0), radius=0.1)]
    plant = PymunkPlant(np.array([[1.0, 1.0], [1.5, 1.02]]), R, W, H, post)
    drive(plant, [[0.5, 0.1], [-0.5, 0.0]], 2.0)
    plant.halt()
    drive(plant, [[0.3, 0.4], [0.0, -1.0]], 3.0)
    assert plant.contacts().robot_events.sum() >= 3
    for body in plant.space.bodies:
        assert body.angle == 0.0
        assert body.angular_velocity == 0.0
    static = plant.space.static_body
    assert tuple(static.position) == (0.0, 0.0)
    assert tuple(static.velocity) == (0.0, 0.0)


def test_space_and_bodies_are_set_up_as_specified() -> None:
    obstacles: list[Obstacle] = [
        Box(kind="box", min=(0.5, 0.5), max=(0.7, 0.7)),
        Circle(kind="circle", center=(1.0, 2.0), radius=0.1),
        Segment(kind="segment", a=(2.0, 0.5), b=(2.0, 1.5), thickness=0.02),
        Polygon(kind="polygon", points=[(3.0, 0.2), (3.3, 0.2), (3.1, 0.5)]),
    ]
    plant = PymunkPlant(np.array([[1.5, 1.5], [2.5, 1.5]]), R, W, H, obstacles)
    space = plant.space
    assert tuple(space.gravity) == (0.0, 0.0)
    assert space.damping == 1.0
    assert space.collision_slop <= 1e-3
    robots = [b for b in space.bodies if b.body_type == pymunk.Body.DYNAMIC]
    assert len(robots) == 2
    for body in robots:
        assert body.moment == math.inf
        (shape,) = body.shapes
        assert isinstance(shape, pymunk.Circle)
        assert shape.radius == R
        assert shape.elasticity == 0.0
    statics = [s for s in space.shapes if s.body is space.static_body]
    assert len(statics) == 4 + len(obstacles)
    seg = next(s for s in statics if isinstance(s, pymunk.Segment))
    assert seg.radius == pytest.approx(0.01)
    assert all(s.elasticity == 0.0 for s in statics)


# -- contact -------------------------------------------------------------------------------


@pytest.mark.parametrize("direction", [(1, 0), (-1, 0), (0, 1), (0, -1)])
@pytest.mark.parametrize("start", [(1.75, 1.25), (1.7531, 1.2517)])
def test_robot_driven_into_a_wall_stops_at_it(
    direction: tuple[int, int], start: tuple[float, float]
) -> None:
    plant = one(*start)
    track = drive(plant, [direction], 10.0)[:, 0]
    x, y = track[:, 0], track[:, 1]
    penetration = np.max([R - x, x - (W - R), R - y, y - (H - R)], axis=0)
    assert penetration.max() < 2e-3  # m
    assert penetration[-1] > -1e-6  # it did reach the wall and stays pressed on it
    assert (x > 0).all() and (x < W).all() and (y > 0).all() and (y < H).all()
    assert plant.contacts().wall_events == 1


@pytest.mark.parametrize(
    ("start", "direction"),
    [((0.5, 0.5), (-1, 0)), ((3.0, 0.5), (1, 0)), ((0.5, 0.5), (0, -1)), ((0.5, 2.0), (0, 1))],
)
def test_the_walls_close_the_field_near_its_corners(
    start: tuple[float, float], direction: tuple[int, int]
) -> None:
    track = drive(one(*start), [direction], 3.0)[:, 0]
    x, y = track[:, 0], track[:, 1]
    assert (x > 0).all() and (x < W).all() and (y > 0).all() and (y < H).all()


@pytest.mark.parametrize("x0", [1.0, 1.0037])
def test_robot_driven_into_a_thin_segment_stops_at_it(x0: float) -> None:
    wall = Segment(kind="segment", a=(1.75, 0.5), b=(1.75, 2.0), thickness=0.02)
    plant = one(x0, 1.25, [wall])
    track = drive(plant, [[1.0, 0.0]], 10.0)[:, 0]
    depth = R - signed_distance(wall, track)
    assert (track[:, 0] < 1.75).all()  # never crosses
    assert depth.max() < 2e-3
    assert depth[-1] > -1e-6
    assert plant.contacts().obstacle_events.tolist() == [1]


U_SHAPE = [
    (2.0, 0.8),
    (2.6, 0.8),
    (2.6, 1.7),
    (2.0, 1.7),
    (2.0, 1.5),
    (2.4, 1.5),
    (2.4, 1.0),
    (2.0, 1.0),
]
OBSTACLES: list[Obstacle] = [
    Box(kind="box", min=(2.0, 1.0), max=(2.4, 1.5)),
    Circle(kind="circle", center=(2.2, 1.25), radius=0.2),
    Segment(kind="segment", a=(2.0, 0.9), b=(2.0, 1.6), thickness=0.02),
    Polygon(kind="polygon", points=[(2.0, 0.9), (2.5, 1.25), (2.0, 1.6)]),
    Polygon(kind="polygon", points=U_SHAPE),
    Polygon(kind="polygon", points=U_SHAPE[::-1]),
]


@pytest.mark.parametrize("obstacle", OBSTACLES, ids=lambda ob: ob.kind)
def test_every_obstacle_kind_stops_a_robot(obstacle: Obstacle) -> None:
    decoy = Circle(kind="circle", center=(3.0, 0.3), radius=0.1)
    plant = one(1.0, 1.25, [decoy, obstacle])
    track = drive(plant, [[1.0, 0.0]], 4.0)[:, 0]
    depth = R - signed_distance(obstacle, track)
    assert depth.max() < 2e-3
    assert depth[-1] > -1e-6
    assert plant.contacts().obstacle_events.tolist() == [0, 1]


@pytest.mark.parametrize("points", [U_SHAPE, U_SHAPE[::-1]], ids=["ccw", "cw"])
def test_concave_polygon_is_not_filled_in(points: list[tuple[float, float]]) -> None:
    """A robot drives into the notch of a U to its bottom (x = 2.4), not only to the mouth
    (x = 2.0), where the polygon's convex hull would stop it."""
    plant = one(1.0, 1.25, [Polygon(kind="polygon", points=points)])
    final = drive(plant, [[0.5, 0.0]], 5.0)[-1, 0]
    assert final[0] == pytest.approx(2.4 - R, abs=2e-3)
    assert final[1] == pytest.approx(1.25, abs=1e-6)


def test_robots_driven_into_each_other_do_not_overlap() -> None:
    plant = PymunkPlant(np.array([[1.0, 1.25], [2.0, 1.27]]), R, W, H)
    track = drive(plant, [[0.2, 0.0], [-0.2, 0.0]], 5.0)
    gap = np.hypot(*(track[:, 0] - track[:, 1]).T) - 2 * R
    assert gap.min() > -5e-3
    assert gap.min() < 1e-3  # they did meet (then, frictionless and off-centre, slid past)
    assert plant.contacts().robot_robot_events == 1


def test_a_crowd_converging_on_one_point_does_not_overlap() -> None:
    rng = np.random.default_rng(3)
    n = 12
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    start = np.c_[1.75 + 0.9 * np.cos(angles), 1.25 + 0.9 * np.sin(angles)]
    plant = PymunkPlant(start, R, W, H)
    target = np.array([1.75, 1.25])
    worst = 0.0
    for _ in range(800):
        eta = plant.poses()
        v = target - eta
        v *= 0.2 / np.maximum(np.hypot(*v.T), 0.2)[:, None]
        v += rng.normal(0, 0.02, v.shape)
        eta = plant.step(v, DT)
        d = np.hypot(*(eta[:, None] - eta[None]).transpose(2, 0, 1)) + 10 * np.eye(n)
        worst = max(worst, 2 * R - d.min())
    assert worst < 5e-3
    assert plant.contacts().robot_robot_events > 0


def test_robot_pushed_along_a_wall_slides_along_it() -> None:
    plant = one(1.0, 0.3)
    track = drive(plant, [[0.3, -0.3]], 3.0)[:, 0]
    pressed = track[150:]  # on the wall since ~0.8 s
    np.testing.assert_allclose(pressed[:, 1], R, atol=2e-3)
    np.testing.assert_allclose(np.diff(pressed[:, 0]), 0.3 * DT, atol=1e-6)


# -- speed cap -----------------------------------------------------------------------------


def test_max_speed_scales_fast_commands_and_keeps_direction() -> None:
    plant = PymunkPlant(np.array([[1.0, 1.0], [2.0, 1.0]]), R, W, H, max_speed=0.1)
    v = np.array([[0.3, 0.4], [0.06, -0.08]])  # 0.5 m/s (capped) and 0.1 m/s (kept)
    before = v.copy()
    eta = plant.step(v, DT).copy()
    np.testing.assert_allclose(
        eta, [[1.0 + 0.0006, 1.0 + 0.0008], [2.0 + 0.0006, 1.0 - 0.0008]], atol=1e-12
    )
    np.testing.assert_array_equal(v, before)  # the caller's array is left alone
    eta2 = plant.step(v, DT)
    np.testing.assert_allclose(eta2 - eta, [[0.0006, 0.0008], [0.0006, -0.0008]], atol=1e-12)


def test_no_cap_without_max_speed() -> None:
    plant = one(1.0, 1.0)
    eta = plant.step(np.array([[3.0, 4.0]]), DT)
    np.testing.assert_allclose(eta, [[1.03, 1.04]], atol=1e-12)


# -- contact counting ----------------------------------------------------------------------


def test_wall_contacts_count_events_and_time() -> None:
    plant = one(3.0, 1.25)
    drive(plant, [[0.5, 0.0]], 2.0)  # reaches the wall after 0.88 s: 1.12 s in contact
    drive(plant, [[-0.5, 0.0]], 1.0)  # leaves at once
    drive(plant, [[0.5, 0.0]], 2.0)  # from 2.94: 1.0 s to get there, 1.0 s in contact
    c = plant.contacts()
    assert c.wall_events == 2
    assert c.robot_events.tolist() == [2]
    assert c.wall_time == pytest.approx(2.12, abs=0.03)
    assert c.robot_time[0] == pytest.approx(c.wall_time)
    assert c.robot_robot_events == 0


def test_sliding_round_a_curved_obstacle_is_one_event() -> None:
    """Sliding round a circle the body parts from it by micrometres and strikes it again a
    tick later, over and over; the grace period makes that one event."""
    post = Circle(kind="circle", center=(2.0, 1.25), radius=0.2)
    plant = one(1.0, 1.3, [post])
    track = drive(plant, [[0.3, 0.0]], 8.0)[:, 0]
    assert track[-1, 0] > 2.5  # it got round
    assert (R - signed_distance(post, track)).max() < 3e-3
    assert plant.contacts().obstacle_events.tolist() == [1]
    chattering = one(1.0, 1.3, [post], grace=0.0)
    drive(chattering, [[0.3, 0.0]], 8.0)
    assert chattering.contacts().obstacle_events[0] > 1  # what the grace period hides


def test_a_corner_is_one_wall_contact() -> None:
    plant = one(3.0, 2.0)
    drive(plant, [[0.5, 0.5]], 3.0)
    np.testing.assert_allclose(plant.poses(), [[W - R, H - R]], atol=2e-3)
    c = plant.contacts()
    assert c.wall_events == 1
    assert c.robot_events.tolist() == [1]


def test_obstacle_and_robot_contacts_are_attributed() -> None:
    obstacles: list[Obstacle] = [
        Circle(kind="circle", center=(0.5, 2.0), radius=0.1),
        Box(kind="box", min=(2.0, 0.2), max=(2.2, 0.6)),
        Circle(kind="circle", center=(3.0, 2.0), radius=0.1),
    ]
    start = np.array([[1.0, 0.4], [1.0, 1.5], [1.3, 1.5], [3.0, 1.0]])
    plant = PymunkPlant(start, R, W, H, obstacles)
    # Robot 1 into obstacle 1; robots 2 and 3 into each other; robot 4 stays free.
    drive(plant, [[0.5, 0.0], [0.1, 0.0], [-0.1, 0.0], [0.0, 0.0]], 3.0)
    c = plant.contacts()
    assert c.obstacle_events.tolist() == [0, 1, 0]
    assert c.robot_robot_events == 1
    assert c.robot_events.tolist() == [1, 1, 1, 0]
    assert c.wall_events == 0
    # Robot 1 touches from t ~ 1.88 s, robots 2 and 3 from t ~ 0.9 s.
    np.testing.assert_allclose(c.robot_time, [1.12, 2.1, 2.1, 0.0], atol=0.03)
    np.testing.assert_allclose(c.obstacle_time, [0.0, 1.12, 0.0], atol=0.03)
    assert c.as_dict()["total_events"] == 3


def test_an_obstacle_counts_its_time_while_any_robot_touches_it() -> None:
    box = Box(kind="box", min=(1.5, 1.0), max=(2.0, 1.5))
    start = np.array([[1.3, 1.25], [2.2, 1.25]])  # 0.14 m from the box on either side
    plant = PymunkPlant(start, R, W, H, [Circle(kind="circle", center=(3.0, 2.0), radius=0.1), box])
    drive(plant, [[0.2, 0.0], [-0.2, 0.0]], 1.0)  # both pressed on the box from t ~ 0.7 s
    c = plant.contacts()
    assert c.obstacle_events.tolist() == [0, 2]
    np.testing.assert_allclose(c.obstacle_time, [0.0, 0.3], atol=0.02)
    drive(plant, [[-0.2, 0.0], [-0.2, 0.0]], 1.0)  # robot 1 leaves, robot 2 keeps pushing
    np.testing.assert_allclose(c.obstacle_time, [0.0, 1.3], atol=0.02)
    np.testing.assert_allclose(c.robot_time, [0.3, 1.3], atol=0.02)
    drive(plant, [[0.0, 0.0], [0.2, 0.0]], 1.0)  # robot 2 leaves too: the clock stops
    np.testing.assert_allclose(c.obstacle_time, [0.0, 1.3], atol=0.02)
    assert c.wall_events == 0 and c.robot_robot_events == 0


def test_the_walls_count_their_time_while_any_robot_touches_them() -> None:
    start = np.array([[0.2, 1.0], [0.2, 2.0]])  # 0.14 m from the left wall
    plant = PymunkPlant(start, R, W, H)
    drive(plant, [[-0.2, 0.0], [-0.2, 0.0]], 1.0)
    c = plant.contacts()
    assert c.wall_events == 2
    np.testing.assert_allclose(c.wall_time, 0.3, atol=0.02)
    drive(plant, [[0.2, 0.0], [-0.2, 0.0]], 1.0)  # robot 1 leaves, robot 2 stays
    np.testing.assert_allclose(c.wall_time, 1.3, atol=0.02)
    drive(plant, [[0.0, 0.0], [0.2, 0.0]], 1.0)
    np.testing.assert_allclose(c.wall_time, 1.3, atol=0.02)


# -- halt and close ------------------------------------------------------------------------


def test_halt_stops_every_body_where_it_is_reported() -> None:
    plant = PymunkPlant(np.array([[1.0, 1.0], [2.0, 1.0]]), R, W, H)
    drive(plant, [[0.5, 0.2], [-0.3, 0.1]], 0.5)
    here = plant.poses()
    plant.halt()
    np.testing.assert_array_equal(plant.poses(), here)
    for body in plant.space.bodies:
        assert tuple(body.velocity) == (0.0, 0.0)
    for _ in range(10):
        np.testing.assert_allclose(plant.step(np.zeros((2, 2)), DT), here, atol=1e-12)
    v = np.array([[0.1, 0.0], [0.0, 0.1]])
    np.testing.assert_allclose(plant.step(v, DT), here + DT * v, atol=1e-12)


def test_close_halts_and_refuses_further_steps() -> None:
    plant = one(1.0, 1.0)
    drive(plant, [[0.5, 0.0]], 0.2)
    plant.close()
    plant.close()
    for body in plant.space.bodies:
        assert tuple(body.velocity) == (0.0, 0.0)
    with pytest.raises(RuntimeError, match="closed"):
        plant.step(np.zeros((1, 2)), DT)


# -- construction and input checks ---------------------------------------------------------


def test_from_scenario_places_bodies_at_q_plus_d() -> None:
    scenario = Scenario.parse(
        {
            "robots": {"max_speed": 0.1},
            "obstacles": [
                {"kind": "box", "min": [0.2, 0.2], "max": [0.5, 0.4]},
                {"kind": "segment", "a": [1.0, 0.2], "b": [1.0, 0.8]},
            ],
        }
    )
    plant = PymunkPlant.from_scenario(scenario)
    assert plant.count == 6
    np.testing.assert_allclose(plant.poses(), np.add(PAPER_OFFSETS, [2.6, 1.6]))
    assert plant.contacts().obstacle_events.shape == (2,)
    eta = plant.step(np.ones((6, 2)), DT)  # 1.41 m/s, capped at 0.1
    step = eta - (np.add(PAPER_OFFSETS, [2.6, 1.6]))
    np.testing.assert_allclose(np.hypot(*step.T), 0.1 * DT)
    radii = {s.radius for s in plant.space.shapes if isinstance(s, pymunk.Circle)}
    assert radii == {scenario.robots.radius}


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf])
def test_bad_dt_is_refused(dt: float) -> None:
    plant = one(1.0, 1.0)
    with pytest.raises(ValueError, match="dt"):
        plant.step(np.zeros((1, 2)), dt)
    np.testing.assert_array_equal(plant.poses(), [[1.0, 1.0]])


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"radius": math.inf}, "radius must be a positive finite number (m), got inf"),
        ({"width": math.inf}, "width must be a positive finite number (m), got inf"),
        ({"height": 0.0}, "height must be a positive finite number (m), got 0.0"),
        ({"max_speed": math.inf}, "max_speed must be positive and finite (m/s), got inf"),
        ({"travel": 0.0}, "travel must be positive and finite (m), got 0.0"),
        ({"travel": math.inf}, "travel must be positive and finite (m), got inf"),
        ({"max_substeps": 0}, "max_substeps must be >= 1, got 0"),
        ({"grace": -0.1}, "grace must be >= 0 and finite (s), got -0.1"),
        ({"grace": math.inf}, "grace must be >= 0 and finite (s), got inf"),
    ],
)
def test_each_bad_setting_is_refused_with_its_limit(kw: dict[str, float], message: str) -> None:
    args: dict[str, float] = {"radius": R, "width": W, "height": H, **kw}
    with pytest.raises(ValueError) as err:
        PymunkPlant(np.ones((1, 2)), **args)  # type: ignore[arg-type]
    assert str(err.value) == message


def test_the_smallest_settings_are_allowed() -> None:
    plant = PymunkPlant(np.ones((1, 2)), R, W, H, max_substeps=1, grace=0.0)
    np.testing.assert_allclose(plant.step(np.array([[0.05, 0.0]]), DT), [[1.0005, 1.0]])


def test_non_finite_starts_are_refused_saying_so() -> None:
    with pytest.raises(ValueError) as err:
        PymunkPlant(np.array([[1.0, math.inf]]), R, W, H)
    assert str(err.value) == "initial positions must be finite numbers (m)"


@pytest.mark.parametrize(
    ("initial", "kw", "match"),
    [
        (np.zeros((3,)), {}, "shape"),
        (np.zeros((0, 2)), {}, "shape"),
        (np.array([[1.0, math.nan]]), {}, "finite"),
        (np.ones((1, 2)), {"radius": 0.0}, "radius"),
        (np.ones((1, 2)), {"width": -1.0}, "width"),
        (np.ones((1, 2)), {"max_speed": 0.0}, "max_speed"),
    ],
)
def test_bad_construction_is_refused(initial: FloatArray, kw: dict[str, float], match: str) -> None:
    args: dict[str, float] = {"radius": R, "width": W, "height": H, **kw}
    with pytest.raises(ValueError, match=match):
        PymunkPlant(initial, **args)  # type: ignore[arg-type]


# -- how the work is done, and what it costs -----------------------------------------------


def test_each_step_is_one_batch_write_and_one_batch_read(monkeypatch: pytest.MonkeyPatch) -> None:
    """No Python loop over bodies: a tick at n = 1000 costs one batch call each way."""
    calls = {"set": 0, "get": 0}
    set_space_bodies, get_space_bodies = batch.set_space_bodies, batch.get_space_bodies

    def counting_set(space: pymunk.Space, fields: batch.BodyFields, buf: batch.Buffer) -> None:
        calls["set"] += 1
        set_space_bodies(space, fields, buf)

    def counting_get(space: pymunk.Space, fields: batch.BodyFields, buf: batch.Buffer) -> None:
        calls["get"] += 1
        get_space_bodies(space, fields, buf)

    n, cols = 1000, 32
    start = np.array([[0.5 + 0.3 * (i % cols), 0.5 + 0.3 * (i // cols)] for i in range(n)])
    plant = PymunkPlant(start, R, 11.0, 11.0)
    v = np.full((n, 2), 0.01)
    plant.step(v, DT)
    monkeypatch.setattr(batch, "set_space_bodies", counting_set)
    monkeypatch.setattr(batch, "get_space_bodies", counting_get)
    for _ in range(5):
        plant.step(v, DT)
    assert calls == {"set": 5, "get": 5}
