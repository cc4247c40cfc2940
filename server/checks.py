"""Cross-field checks: what is wrong with a scenario beyond its fields one by one.

In: a :class:`~server.scenario.Scenario` that passed the model's field checks. Out: every
cross-field problem, each naming its field: the graph (ids, self-loops, duplicates,
connectivity), per-edge and per-robot counts, obstacles and robots inside the field, robots
clear of obstacles and of each other (a k-d tree above a few hundred robots), the operator
model's script, the [driver] table (fields of another kind, topic templates), the time step,
the link keys (server/linkchecks.py) and the allocation budgets of server/limits.py.
"""

from __future__ import annotations

import itertools
import math
import re
import string
from collections.abc import Iterable, Sequence

from server.limits import MAX_TOPIC_WIDTH, check_budgets
from server.linkchecks import check_links
from server.problems import Problem
from server.referencechecks import check_reference
from server.scenario import Box, Circle, Driver, Point, Polygon, Scenario, Segment

#: The [operator] keys only model 'precision' has (each refused, when set, for another).
PRECISION_ONLY = ("lead", "neuromuscular", "remnant")


def check(s: Scenario) -> list[Problem]:
    """Every cross-field problem of a scenario that passed the model's field checks."""
    problems: list[Problem] = []
    n = s.robots.count
    add = problems.append

    # Graph.
    edges = s.edge_list()
    seen: set[tuple[int, int]] = set()
    for k, (a, b) in enumerate(edges):
        where = f"graph.edges[{k}]"
        if not (1 <= a <= n and 1 <= b <= n):
            add(Problem(where, [a, b], f"robot ids must be between 1 and robots.count = {n}"))
            continue
        if a == b:
            add(Problem(where, [a, b], "self-loops are not allowed: an edge joins two robots"))
            continue
        key = (min(a, b), max(a, b))
        if key in seen:
            add(Problem(where, [a, b], "duplicate edge: each pair is listed once"))
        seen.add(key)
    if n > 1 and not problems:
        comps = _components(n, seen)
        if len(comps) > 1:
            add(
                Problem(
                    "graph.edges",
                    [list(e) for e in edges] if len(edges) <= 20 else f"{len(edges)} edges",
                    "the graph must be connected; separate groups of robots: "
                    + "; ".join("{" + ", ".join(map(str, c)) + "}" for c in comps[:5]),
                )
            )
    for gain in ("a", "b"):
        value = getattr(s.graph, gain)
        if isinstance(value, list) and len(value) != len(edges):
            add(
                Problem(
                    f"graph.{gain}",
                    value,
                    f"one gain per edge: expected {len(edges)} values, or a single number",
                )
            )
    if isinstance(s.channel.delay, list) and len(s.channel.delay) != len(edges):
        add(
            Problem(
                "channel.delay",
                s.channel.delay,
                f"one delay per edge: expected {len(edges)} values, or a single number",
            )
        )
    if s.channel.kind == "direct" and any(d > 0 for d in s.per_edge(s.channel.delay)):
        add(
            Problem(
                "channel.delay",
                s.channel.delay,
                "kind 'direct' has no delay: set channel.delay = 0, or kind 'scattering' "
                "or 'delayed'",
            )
        )

    # Accessible robots.
    acc = s.robots.accessible
    if not acc:
        add(Problem("robots.accessible", acc, "at least one robot must be accessible"))
    for k, i in enumerate(acc):
        if not 1 <= i <= n:
            add(Problem(f"robots.accessible[{k}]", i, f"robot ids must be between 1 and {n}"))
    if len(set(acc)) != len(acc):
        add(Problem("robots.accessible", acc, "each robot is listed once"))

    # Counts.
    if isinstance(s.robots.initial, list) and len(s.robots.initial) != n:
        add(
            Problem(
                "robots.initial",
                s.robots.initial,
                f"one point for all robots, or one per robot: expected {n} points",
            )
        )
    if s.robots.offsets is not None and len(s.robots.offsets) != n:
        add(
            Problem(
                "robots.offsets", s.robots.offsets, f"one offset per robot: expected {n} points"
            )
        )

    # Geometry: obstacles inside the field, robots inside the field and clear of obstacles.
    w, h = s.field.width, s.field.height
    for k, ob in enumerate(s.obstacles):
        pts = _obstacle_extent(ob)
        if any(not (0 <= x <= w and 0 <= y <= h) for x, y in pts):
            add(
                Problem(
                    f"obstacles[{k}]",
                    ob.model_dump(mode="json"),
                    f"obstacles must lie inside the field [0, {w}] x [0, {h}]",
                )
            )
        if isinstance(ob, Box) and not (ob.min[0] < ob.max[0] and ob.min[1] < ob.max[1]):
            add(Problem(f"obstacles[{k}].max", list(ob.max), "max must exceed min on both axes"))
    if (
        s.reference.position[0] < 0
        or s.reference.position[0] > w
        or s.reference.position[1] < 0
        or s.reference.position[1] > h
    ):
        add(
            Problem(
                "reference.position",
                list(s.reference.position),
                f"q_r must lie inside the field [0, {w}] x [0, {h}]",
            )
        )
    problems += check_reference(s)
    if not any(p.field.startswith("robots.") for p in problems):
        r = s.robots.radius
        bodies = [
            (q[0] + d[0], q[1] + d[1])
            for q, d in zip(s.initial_list(), s.offset_list(), strict=True)
        ]
        for i, (x, y) in enumerate(bodies, start=1):
            if not (r <= x <= w - r and r <= y <= h - r):
                add(
                    Problem(
                        f"robots.initial (robot {i})",
                        [x, y],
                        f"robot {i}'s body (q_i(0) + d_i, radius {r}) must start inside the "
                        f"field [0, {w}] x [0, {h}]",
                    )
                )
                continue
            for k, ob in enumerate(s.obstacles):
                if _circle_hits(ob, x, y, r):
                    add(
                        Problem(
                            f"robots.initial (robot {i})",
                            [x, y],
                            f"robot {i} would start inside obstacles[{k}] ({ob.kind}); "
                            "move the robot or the obstacle",
                        )
                    )
        # Overlapping bodies at start would be pushed apart by the physics at t = 0.
        pair = _first_overlap(bodies, r)
        if pair is not None:
            i, j = pair
            add(
                Problem(
                    "robots.offsets",
                    [i + 1, j + 1],
                    f"robots {i + 1} and {j + 1} would start overlapping "
                    f"(bodies closer than 2 x radius = {2 * r})",
                )
            )

    # Operator.
    op = s.operator
    if op.model == "replay" and not op.file:
        add(Problem("operator.file", None, "model 'replay' needs operator.file (a samples.csv)"))
    if op.model != "precision":
        for name in PRECISION_ONLY:
            if getattr(op, name):
                add(
                    Problem(
                        f"operator.{name}",
                        getattr(op, name),
                        f"{name} belongs to model 'precision' only (the model is {op.model!r})",
                    )
                )
    elif op.noise:
        add(
            Problem(
                "operator.noise",
                op.noise,
                "model 'precision' has no noise key: its noise is the remnant (operator.remnant)",
            )
        )
    if op.times is not None:
        if len(op.times) != len(op.points):
            add(
                Problem(
                    "operator.times",
                    op.times,
                    f"one time per point: expected {len(op.points)} values",
                )
            )
        elif any(b < a for a, b in itertools.pairwise(op.times)):
            add(Problem("operator.times", op.times, "times must not decrease"))
    if op.velocities:
        if op.points:
            add(
                Problem(
                    "operator.velocities",
                    [list(v) for v in op.velocities],
                    "give either points (targets) or velocities (a script), not both",
                )
            )
        ts = [v[0] for v in op.velocities]
        if any(b < a for a, b in itertools.pairwise(ts)):
            add(
                Problem(
                    "operator.velocities",
                    [list(v) for v in op.velocities],
                    "rows [t, vx, vy] must be in time order",
                )
            )

    if s.driver is not None:
        problems.extend(_check_driver(s.driver, n))

    # Time: the physics needs a step shorter than a body radius at the top speed.
    vtop = s.robots.max_speed or max(1.0, s.operator.vmax)
    if s.sim.plant == "pymunk" and s.sim.dt * vtop > s.robots.radius:
        add(
            Problem(
                "sim.dt",
                s.sim.dt,
                f"with the pymunk plant a tick must move a robot less than its radius: "
                f"dt x speed ({vtop} m/s) must stay below robots.radius = {s.robots.radius}",
            )
        )
    if not any(p.field.startswith("graph.") for p in problems):
        problems.extend(check_links(s, edges))
    problems.extend(check_budgets(s, edges))
    return problems


#: Which fields of [driver] each kind uses; the rest are refused when given.
_DRIVER_FIELDS: dict[str, frozenset[str]] = {
    "rosbridge": frozenset({"url", "cmd_topic", "pose_topic", "cmd_frame"}),
    "udp": frozenset({"host", "send_port", "listen_port", "listen_host"}),
    "omni-serial": frozenset(
        {
            "port",
            "baud",
            "wheel_angles",
            "wheel_radius",
            "base_radius",
            "pose_source",
            "listen_port",
            "listen_host",
        }
    ),
}
_DRIVER_COMMON = frozenset(
    {"kind", "mode", "max_speed", "max_accel", "pose_timeout", "command_timeout"}
)


def _check_driver(d: Driver, n: int) -> list[Problem]:
    """Cross-field problems of the [driver] table, for n robots."""
    problems: list[Problem] = []
    add = problems.append
    own = _DRIVER_FIELDS[d.kind]
    # A saved scenario spells out every default, so only a value that differs is refused.
    foreign = [
        name
        for name in sorted(d.model_fields_set - _DRIVER_COMMON - own)
        if getattr(d, name) != Driver.model_fields[name].default
    ]
    for name in foreign:
        users = [k for k, f in _DRIVER_FIELDS.items() if name in f]
        add(
            Problem(
                f"driver.{name}",
                getattr(d, name),
                f"not used by kind '{d.kind}' (only by {', '.join(users)}); "
                f"kind '{d.kind}' takes: {', '.join(sorted(own | _DRIVER_COMMON))}",
            )
        )
    if d.kind == "rosbridge":
        if not d.url.startswith(("ws://", "wss://")):
            add(Problem("driver.url", d.url, "a websocket URL: ws://host:port or wss://..."))
        topics: list[tuple[str, str | None]] = [("cmd_topic", d.cmd_topic)]
        topics.append(("pose_topic", d.pose_topic))
        for name, template in topics:
            if template is None:
                continue
            widths = [
                int(w)
                for _, _, spec, _ in _fields(template)
                for w in re.findall(r"\d+", spec or "")
            ]
            if any("{" in (spec or "") for _, _, spec, _ in _fields(template)):
                add(Problem(f"driver.{name}", template, "no field inside a field's format"))
                continue
            if any(w > MAX_TOPIC_WIDTH for w in widths):
                add(
                    Problem(
                        f"driver.{name}",
                        template,
                        f"a field width of {max(widths)} in the template; the limit is "
                        f"MAX_TOPIC_WIDTH = {MAX_TOPIC_WIDTH}",
                    )
                )
                continue
            try:
                names = {template.format(i=i) for i in range(1, n + 1)}
            except (KeyError, IndexError, ValueError) as exc:
                add(
                    Problem(
                        f"driver.{name}",
                        template,
                        f"a topic template whose only placeholder is {{i}}, the 1-based "
                        f"robot id, e.g. '/robot{{i}}/cmd_vel' ({exc!r})",
                    )
                )
                continue
            if len(names) < n:
                add(
                    Problem(
                        f"driver.{name}",
                        template,
                        f"the {n} robots need one topic each: put {{i}} (the 1-based robot "
                        "id) in the template, e.g. '/robot{i}/cmd_vel'",
                    )
                )
        if d.pose_topic is None and (d.mode == "closed" or d.cmd_frame == "body"):
            why = "mode 'closed'" if d.mode == "closed" else "cmd_frame 'body' (needs headings)"
            add(Problem("driver.pose_topic", None, f"{why} needs a pose topic per robot"))
    if d.kind == "omni-serial":
        if len(d.wheel_angles) not in (3, 4):
            add(
                Problem(
                    "driver.wheel_angles",
                    d.wheel_angles,
                    "3 or 4 wheel angles (degrees from the body x axis)",
                )
            )
        elif len({round(a % 360.0, 6) for a in d.wheel_angles}) < len(d.wheel_angles):
            add(Problem("driver.wheel_angles", d.wheel_angles, "each wheel at its own angle"))
        if d.pose_source == "none" and d.mode == "closed":
            add(
                Problem(
                    "driver.pose_source",
                    d.pose_source,
                    "mode 'closed' needs poses: 'serial' or 'udp'",
                )
            )
        if n > 255:
            add(Problem("robots.count", n, "omni-serial frames carry robot ids 1..255"))
    return problems


def _first_overlap(bodies: Sequence[tuple[float, float]], r: float) -> tuple[int, int] | None:
    """The first pair (i < j, 0-based, in order) of discs of radius r that overlap. Above
    a few hundred bodies the candidates come from a k-d tree, so that validation stays
    O(n log n) (100,000 robots: a tenth of a second) instead of O(n^2)."""
    limit = (2 * r) ** 2 * (1 - 1e-9)
    n = len(bodies)
    if n <= 300:
        candidates: Iterable[tuple[int, int]] = itertools.combinations(range(n), 2)
    else:
        import numpy as np
        from scipy.spatial import cKDTree

        found = cKDTree(np.asarray(bodies)).query_pairs(2 * r, output_type="ndarray")
        candidates = sorted((int(a), int(b)) for a, b in found)
    for i, j in candidates:
        dx = bodies[i][0] - bodies[j][0]
        dy = bodies[i][1] - bodies[j][1]
        if dx * dx + dy * dy < limit:
            return i, j
    return None


def _fields(template: str) -> list[tuple[str, str | None, str | None, str | None]]:
    """The replacement fields of a format template, with their specs (none if malformed:
    formatting it then says why)."""
    try:
        return list(string.Formatter().parse(template))
    except ValueError:
        return []


def _components(n: int, edges: set[tuple[int, int]]) -> list[list[int]]:
    adj: dict[int, list[int]] = {i: [] for i in range(1, n + 1)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen: set[int] = set()
    comps: list[list[int]] = []
    for start in range(1, n + 1):
        if start in seen:
            continue
        stack, comp = [start], []
        seen.add(start)
        while stack:
            v = stack.pop()
            comp.append(v)
            for u in adj[v]:
                if u not in seen:
                    seen.add(u)
                    stack.append(u)
        comps.append(sorted(comp))
    return comps


def _obstacle_extent(ob: Box | Circle | Segment | Polygon) -> list[tuple[float, float]]:
    if isinstance(ob, Box):
        return [ob.min, ob.max]
    if isinstance(ob, Circle):
        (x, y), r = ob.center, ob.radius
        return [(x - r, y - r), (x + r, y + r)]
    if isinstance(ob, Segment):
        t = ob.thickness / 2
        return [
            (p[0] + sx * t, p[1] + sy * t) for p in (ob.a, ob.b) for sx in (-1, 1) for sy in (-1, 1)
        ]
    return list(ob.points)


def _circle_hits(ob: Box | Circle | Segment | Polygon, x: float, y: float, r: float) -> bool:
    """Whether a disc of radius r at (x, y) overlaps the obstacle."""
    if isinstance(ob, Box):
        cx = min(max(x, ob.min[0]), ob.max[0])
        cy = min(max(y, ob.min[1]), ob.max[1])
        return (x - cx) ** 2 + (y - cy) ** 2 < r * r
    if isinstance(ob, Circle):
        return (x - ob.center[0]) ** 2 + (y - ob.center[1]) ** 2 < (r + ob.radius) ** 2
    if isinstance(ob, Segment):
        return _segment_distance(x, y, ob.a, ob.b) < r + ob.thickness / 2
    pts = ob.points
    if _point_in_polygon(x, y, pts):
        return True
    return any(
        _segment_distance(x, y, pts[k], pts[(k + 1) % len(pts)]) < r for k in range(len(pts))
    )


def _segment_distance(x: float, y: float, a: Point, b: Point) -> float:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    ll = dx * dx + dy * dy
    t = 0.0 if ll == 0 else min(1.0, max(0.0, ((x - ax) * dx + (y - ay) * dy) / ll))
    return math.hypot(x - ax - t * dx, y - ay - t * dy)


def _point_in_polygon(x: float, y: float, pts: Sequence[Point]) -> bool:
    inside = False
    for k in range(len(pts)):
        (x1, y1), (x2, y2) = pts[k], pts[(k + 1) % len(pts)]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside
