"""Scenario files: the pydantic model, TOML loading and saving, and ``--set`` overrides.

A scenario is everything that defines a trial: the field, the robots, the graph, the channel,
the reference, the time step, the default operator model, what the participant sees and the
obstacles. Every field has a default that reproduces the paper's experiment (6 robots on a
ring, T = 0.5 s, scattering), so an empty file is a valid scenario.

Validation happens in two passes, both reported together as one :class:`ScenarioError`:
the model's own field checks (types, ranges, unknown keys), then the cross-field checks
(graph connectivity, counts, obstacles inside the field, robots clear of obstacles).
Every problem names the field (dotted path, robot ids 1-based), the value that arrived and
what is allowed.
"""

from __future__ import annotations

import itertools
import math
import re
import string
import tomllib
import typing
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic.fields import FieldInfo

from server.errors import Invalid

# -- limits: what a scenario may ask for ------------------------------------------------------
# Each is far above what a study needs (the paper: dt = 0.01 s, T = 0.5 s, 600 s; a lab at
# dt = 1 ms, T = 5 s, one hour) and far below what would exhaust a server. The error that
# enforces one names it.

#: Most delay-line slots a channel may hold: ticks of the longest delay x half-edges (each
#: slot is one message, 2 floats: 16 bytes, so at most 160 MB).
MAX_DELAY_SLOTS = 10_000_000
#: Most ticks in a trial: sim.duration / sim.dt (10 h at dt = 1 ms, 100 h at dt = 0.01 s).
MAX_TICKS = 36_000_000
#: Most sample values a trial may produce: ticks x (8 + 4 x robots.count) (12 GB of float64;
#: an hour at dt = 1 ms with up to 102 robots).
MAX_SAMPLE_VALUES = 1_500_000_000
#: Most ticks the operator model's reaction delay may span: operator.reaction_delay / sim.dt.
MAX_REACTION_TICKS = 1_000_000
#: Largest speed (m/s): operator.vmax, operator.noise, robots.max_speed, driver.max_speed.
MAX_SPEED = 100.0
#: Largest gain: operator.gain, display.drag_gain (1/s), graph.a, graph.b, channel.sigma.
MAX_GAIN = 10_000.0
#: Largest length (m): the field's sides, |coordinates|, radii, tolerances.
MAX_LENGTH = 10_000.0
#: Largest sim.seed: 2^53 - 1, so that it is exact in every JSON reader.
MAX_SEED = 2**53 - 1


def _limited(name: str, value: float) -> dict[str, Any]:
    """Field arguments of an upper bound that the error message names (see _limit_name)."""
    return {"le": value, "json_schema_extra": {"limit": name}}


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Length = Annotated[float, Field(gt=0, allow_inf_nan=False, **_limited("MAX_LENGTH", MAX_LENGTH))]
Coordinate = Annotated[
    float, Field(ge=-MAX_LENGTH, allow_inf_nan=False, **_limited("MAX_LENGTH", MAX_LENGTH))
]
Speed = Annotated[float, Field(gt=0, allow_inf_nan=False, **_limited("MAX_SPEED", MAX_SPEED))]
Gain = Annotated[float, Field(gt=0, allow_inf_nan=False, **_limited("MAX_GAIN", MAX_GAIN))]
Point = tuple[Coordinate, Coordinate]
#: A topic template, made once per robot: short, and with a short field width.
Topic = Annotated[str, Field(max_length=200)]
#: Widest field a topic template may pad {i} to ({i:03d} is 3).
MAX_TOPIC_WIDTH = 32

#: The paper's formation offsets d_1..d_6 (m), Section V-A.
PAPER_OFFSETS: tuple[Point, ...] = (
    (0.35, 0.175),
    (0.0, 0.175),
    (-0.35, 0.175),
    (-0.35, -0.175),
    (0.0, -0.175),
    (0.35, -0.175),
)


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FieldSize(_Model):
    """The rectangular arena [0, width] x [0, height] (m), walled on all four sides."""

    width: Length = 3.5
    height: Length = 2.5


class Robots(_Model):
    count: Annotated[int, Field(ge=1, le=100_000)] = 6
    radius: Length = 0.06
    """Body radius (m)."""
    initial: Point | list[Point] = (2.6, 1.6)
    """q_i(0) (m): one point for every robot, or one point per robot."""
    offsets: list[Point] | None = None
    """d_i (m); the body sits at eta_i = q_i + d_i. Default: the paper's six offsets for
    count = 6, a centred grid with spacing 3 radius otherwise."""
    accessible: list[int] = [3, 4]
    """V_h, 1-based ids of the robots the operator commands and sees."""
    max_speed: Speed | None = None
    """Cap on each robot's speed (m/s); none by default."""


class Graph(_Model):
    edges: list[tuple[int, int]] | None = None
    """Undirected edges, each pair once, 1-based. Default: the ring 1-2-...-n-1 (the paper's
    graph is only drawn in a lost figure; the ring is our stated assumption)."""
    a: Gain | list[Gain] = 0.2
    """a_ij: scalar, or one per edge in the order of ``edges``."""
    b: Gain | list[Gain] = 0.05
    """b_ij: scalar, or one per edge."""


class Channel(_Model):
    kind: Literal["direct", "delayed", "scattering"] = "scattering"
    delay: NonNegative | list[NonNegative] = 0.5
    """T (s): scalar, or one per edge. Must be 0 for ``direct``."""
    sigma: Gain = 1.0
    """Scattering impedance."""
    history: Literal["steady", "zero"] = "steady"
    """What the delay lines hold before t = 0."""


class Reference(_Model):
    position: Point = (0.55, 0.60)
    """q_r (m)."""
    tolerance: Length = 0.05
    """Arrival tolerance (m)."""


class Sim(_Model):
    dt: Annotated[float, Field(gt=0, le=1.0, allow_inf_nan=False)] = 0.01
    """Tick period h (s)."""
    duration: Positive = 600.0
    """Trial length (s)."""
    plant: Literal["pymunk", "kinematic"] = "pymunk"
    seed: Annotated[int, Field(ge=0, **_limited("MAX_SEED", MAX_SEED))] = 0


class Operator(_Model):
    """The operator model of headless runs, and the speed limit of every operator."""

    model: Literal["proportional", "waypoints", "replay", "none"] = "proportional"
    gain: Gain = 0.5
    """K in u_h = sat_vmax(K (target - z)) (1/s)."""
    vmax: Speed = 0.2
    """Operator speed limit (m/s): caps models and clamps human commands alike."""
    reaction_delay: NonNegative = 0.0
    """tau_h (s): the model sees z(t - tau_h)."""
    lag: NonNegative = 0.0
    """Time constant of a first-order lag on u_h (s); 0 means none."""
    noise: Annotated[
        float, Field(ge=0, allow_inf_nan=False, **_limited("MAX_SPEED", MAX_SPEED))
    ] = 0.0
    """Standard deviation of white noise added to u_h per axis (m/s), seeded by sim.seed."""
    points: list[Point] = []
    """waypoints: targets visited in order before q_r."""
    reach: Length = 0.05
    """waypoints: distance (m) at which z counts as having reached a target."""
    times: list[NonNegative] | None = None
    """waypoints: the time (s) each point becomes the target, instead of on reaching the
    previous one (q_r follows the last point on reach)."""
    velocities: list[tuple[NonNegative, Finite, Finite]] = []
    """waypoints: a velocity script instead of targets, rows [t, vx, vy]: u_h = (vx, vy)
    (m/s, capped at vmax) from t (s) until the next row; open loop."""
    file: str | None = None
    """replay: a samples.csv whose uh_x, uh_y columns are played back."""


class Display(_Model):
    """What the participant sees. The paper's information structure: z, q_r, obstacles."""

    z: bool = True
    reference: bool = True
    obstacles: bool = True
    trail: bool = True
    robots: bool = False
    graph: bool = False
    condition: bool = False
    rate: Annotated[float, Field(gt=0, le=240, allow_inf_nan=False)] = 60.0
    """Frames per second sent to browsers."""
    drag_gain: Gain = 1.0
    """Browser drag: u_h = drag_gain * (pointer - press point) (1/s), then clamped."""
    on_disconnect: Literal["pause", "continue", "model"] = "pause"
    """What a live trial does when its participant's connection drops: ``pause`` it,
    ``continue`` with zero input, or let the ``[operator]`` model take over (recorded)."""
    deadman: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 0.25
    """Dead-man timeout (s): a participant command older than this counts as zero."""
    command_rate: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)] = 100.0
    """Most participant commands per second the server accepts; the excess is dropped."""


class Driver(_Model):
    """Real robots (issue 5): where the velocity commands go and, in ``closed`` mode, where
    the measured positions come from. See docs/robots.md. Fields that belong to another
    ``kind`` are refused, so a typo in ``kind`` cannot pass silently."""

    kind: Literal["rosbridge", "omni-serial", "udp"]
    mode: Literal["mirror", "closed"] = "mirror"
    """``mirror``: the simulation stays the plant and the robots get the same velocities (a
    dry run); ``closed``: the robots are the plant, their measured poses are the positions."""
    max_speed: Speed = 0.3
    """Speed limit per robot applied before a command leaves the process (m/s)."""
    max_accel: Positive = 1.0
    """Acceleration limit per robot (m/s^2): |v[k] - v[k-1]| <= max_accel * dt."""
    pose_timeout: Positive = 0.2
    """A pose older than this (s) stops the robots and makes the driver unhealthy."""
    command_timeout: Positive = 0.5
    """Dead-man (s): with no new command for this long the driver sends zero by itself."""
    # rosbridge
    url: str = "ws://127.0.0.1:9090"
    """rosbridge websocket, ``ws://host:port``."""
    cmd_topic: Topic = "/robot{i}/cmd_vel"
    """geometry_msgs/Twist topic per robot; ``{i}`` is the 1-based robot id."""
    pose_topic: Topic | None = "/robot{i}/pose"
    """geometry_msgs/PoseStamped topic per robot; ``{i}`` is the 1-based robot id."""
    cmd_frame: Literal["body", "world"] = "body"
    """Frame of the Twist: ``body`` (the ROS convention for cmd_vel: rotated by the measured
    heading) or ``world``."""
    # udp
    host: str = "127.0.0.1"
    """Where command datagrams go."""
    send_port: Annotated[int, Field(ge=1, le=65535)] = 9870
    listen_port: Annotated[int, Field(ge=0, le=65535)] = 9871
    """Local UDP port that receives pose datagrams, on 127.0.0.1 unless listen_host says
    otherwise (0: any free port)."""
    listen_host: str = "127.0.0.1"
    # omni-serial
    port: str = "/dev/rfcomm0"
    """Serial device (a Bluetooth SPP link appears as one, e.g. /dev/rfcomm0)."""
    baud: Annotated[int, Field(ge=300, le=4_000_000)] = 115200
    wheel_angles: list[Finite] = [90.0, 210.0, 330.0]
    """Angle of each wheel's position around the base from the body x axis (degrees); 3 or
    4 wheels, each driving tangentially (counter-clockwise positive)."""
    wheel_radius: Positive = 0.024
    """m."""
    base_radius: Positive = 0.06
    """Distance from the base centre to each wheel (m)."""
    pose_source: Literal["serial", "udp", "none"] = "serial"
    """omni-serial: where poses come from: pose frames on the same serial link, pose
    datagrams on ``listen_port`` (a camera tracker), or none (mirror mode only: heading 0)."""


class Box(_Model):
    kind: Literal["box"]
    min: Point
    max: Point


class Circle(_Model):
    kind: Literal["circle"]
    center: Point
    radius: Length


class Segment(_Model):
    kind: Literal["segment"]
    a: Point
    b: Point
    thickness: Length = 0.02


class Polygon(_Model):
    kind: Literal["polygon"]
    points: Annotated[list[Point], Field(min_length=3)]


Obstacle = Annotated[Box | Circle | Segment | Polygon, Field(discriminator="kind")]


class Scenario(_Model):
    name: str = "paper-delay"
    description: str = ""
    field: FieldSize = FieldSize()
    robots: Robots = Robots()
    graph: Graph = Graph()
    channel: Channel = Channel()
    reference: Reference = Reference()
    sim: Sim = Sim()
    operator: Operator = Operator()
    display: Display = Display()
    obstacles: list[Obstacle] = []
    driver: Driver | None = None

    # Resolved views: what the defaults mean for this robot count.

    def edge_list(self) -> list[tuple[int, int]]:
        """The graph's edges (1-based pairs); the ring when none are given."""
        if self.graph.edges is not None:
            return [(int(a), int(b)) for a, b in self.graph.edges]
        n = self.robots.count
        if n == 1:
            return []
        if n == 2:
            return [(1, 2)]
        return [(i, i % n + 1) for i in range(1, n + 1)]

    def offset_list(self) -> list[Point]:
        if self.robots.offsets is not None:
            return list(self.robots.offsets)
        n = self.robots.count
        if n == len(PAPER_OFFSETS):
            return list(PAPER_OFFSETS)
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        s = 3.0 * self.robots.radius
        return [
            ((i % cols - (cols - 1) / 2) * s, ((rows - 1) / 2 - i // cols) * s) for i in range(n)
        ]

    def initial_list(self) -> list[Point]:
        init = self.robots.initial
        if isinstance(init, tuple):
            return [init] * self.robots.count
        return list(init)

    def per_edge(self, value: float | list[float]) -> list[float]:
        if isinstance(value, list):
            return [float(v) for v in value]
        return [float(value)] * len(self.edge_list())

    def resolved(self) -> Scenario:
        """The same scenario with every default spelled out (what a summary records)."""
        return self.model_copy(
            update={
                "robots": self.robots.model_copy(update={"offsets": self.offset_list()}),
                "graph": self.graph.model_copy(update={"edges": self.edge_list()}),
            }
        )

    @classmethod
    def parse(cls, data: Mapping[str, Any], source: str = "scenario") -> Scenario:
        """Validate raw data (a parsed TOML or JSON document); raise ScenarioError listing
        every problem found."""
        try:
            scenario = cls.model_validate(dict(data))
        except ValidationError as exc:
            raise ScenarioError(source, _problems_from_pydantic(exc)) from None
        except RecursionError:
            raise ScenarioError(source, [_too_deep("scenario")]) from None
        problems = check(scenario)
        if problems:
            raise ScenarioError(source, problems)
        return scenario

    def to_toml(self) -> str:
        return tomli_w.dumps(_tomlable(self.model_dump(mode="json", exclude_none=True)))


def _too_deep(field: str) -> Problem:
    return Problem(field, None, "nested too deeply to read (a scenario is a few tables deep)")


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a scenario: where, what arrived, what is allowed."""

    field: str
    value: Any
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message} (got {self.value!r})"

    def as_dict(self) -> dict[str, Any]:
        return {"field": self.field, "value": _jsonable(self.value), "message": self.message}


class ScenarioError(Invalid):
    """A scenario that cannot be run; ``problems`` lists every reason."""

    def __init__(self, source: str, problems: Sequence[Problem]) -> None:
        self.source = source
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{source}: {len(self.problems)} problem(s)\n{lines}")

    def detail(self) -> list[dict[str, Any]]:
        """One ``{"field", "value", "message"}`` per problem (the 422 body's ``detail``)."""
        return [p.as_dict() for p in self.problems]


# -- loading, saving, overrides ------------------------------------------------------------


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Read a scenario TOML file, apply ``key=value`` overrides, validate."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(
            str(path), [Problem("file", str(path), f"cannot read: {exc}")]
        ) from None
    return loads(text, source=str(path), overrides=overrides)


def loads(text: str, source: str = "scenario", overrides: Sequence[str] = ()) -> Scenario:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, [Problem("toml", None, f"not valid TOML: {exc}")]) from None
    except RecursionError:
        raise ScenarioError(source, [_too_deep("toml")]) from None
    return Scenario.parse(apply_overrides(data, overrides, source), source=source)


def parse_override(item: str) -> tuple[str, Any]:
    """``"channel.delay=1.0"`` -> ``("channel.delay", 1.0)``; the value is read as TOML
    (numbers, strings, booleans, arrays), else taken as a bare string."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(
            "--set", [Problem("--set", item, "expected key=value, e.g. channel.delay=1.0")]
        )
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def apply_overrides(
    data: Mapping[str, Any], overrides: Sequence[str] | Mapping[str, Any], source: str = "--set"
) -> dict[str, Any]:
    """A copy of ``data`` with dotted-key overrides set. Unknown keys are left for the model
    to refuse, so the error names them like any other unknown key."""
    try:
        out: dict[str, Any] = _deepcopy(dict(data))
    except RecursionError:
        raise ScenarioError(source, [_too_deep("scenario")]) from None
    items = (
        list(overrides.items())
        if isinstance(overrides, Mapping)
        else [parse_override(s) for s in overrides]
    )
    for key, value in items:
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ScenarioError(
                    source, [Problem(key, value, f"'{part}' is not a table, cannot set '{key}'")]
                )
            node = child
        node[parts[-1]] = value
    return out


# -- cross-field checks --------------------------------------------------------------------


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
    problems.extend(_check_budgets(s, edges))
    return problems


def _check_budgets(s: Scenario, edges: Sequence[tuple[int, int]]) -> list[Problem]:
    """What the trial would allocate, against the MAX_* limits, before anything is built."""
    problems: list[Problem] = []
    dt = s.sim.dt
    ticks = s.sim.duration / dt
    cols = 8 + 4 * s.robots.count
    if ticks > MAX_TICKS:
        problems.append(
            Problem(
                "sim.duration",
                s.sim.duration,
                f"{s.sim.duration:g} s at sim.dt = {dt:g} s is {ticks:.3g} ticks; the limit is "
                f"MAX_TICKS = {MAX_TICKS:,}: shorten sim.duration or lengthen sim.dt",
            )
        )
    elif ticks * cols > MAX_SAMPLE_VALUES:
        problems.append(
            Problem(
                "sim.duration",
                s.sim.duration,
                f"{ticks:.3g} ticks of {cols} sample values each (8 + 4 x robots.count) is "
                f"{ticks * cols:.3g} values; the limit is MAX_SAMPLE_VALUES = "
                f"{MAX_SAMPLE_VALUES:,}: shorten sim.duration or lengthen sim.dt",
            )
        )
    delays = s.per_edge(s.channel.delay)
    if s.channel.kind != "direct" and delays and len(delays) == len(edges):
        longest = max(delays)
        depth, half = longest / dt, 2 * len(edges)
        if depth < 2.0**62:  # as the channel rounds it
            slots: float = round(depth) * half
            count = f"{slots:,} delay-line slots ({round(depth):,} ticks x {half} half-edges)"
        else:
            slots = depth * half
            count = f"{slots:.3g} delay-line slots ({depth:.3g} ticks x {half} half-edges)"
        if slots > MAX_DELAY_SLOTS:
            problems.append(
                Problem(
                    "channel.delay",
                    s.channel.delay,
                    f"a delay of {longest:g} s at sim.dt = {dt:g} s needs {count}; the limit "
                    f"is MAX_DELAY_SLOTS = {MAX_DELAY_SLOTS:,}",
                )
            )
    reaction = s.operator.reaction_delay / dt
    if reaction > MAX_REACTION_TICKS:
        problems.append(
            Problem(
                "operator.reaction_delay",
                s.operator.reaction_delay,
                f"{s.operator.reaction_delay:g} s at sim.dt = {dt:g} s is {reaction:.3g} ticks "
                f"to remember; the limit is MAX_REACTION_TICKS = {MAX_REACTION_TICKS:,}",
            )
        )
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


# -- error formatting ----------------------------------------------------------------------


def _problems_from_pydantic(exc: ValidationError) -> list[Problem]:
    # A union (number | list) reports once per member; the first member's reason is the
    # one a person needs, so keep one problem per field.
    out: dict[str, Problem] = {}
    for err in exc.errors():
        p = _problem_from_pydantic(err)
        out.setdefault(p.field, p)
    return list(out.values())


def _problem_from_pydantic(err: Mapping[str, Any]) -> Problem:
    loc = [p for p in err.get("loc", ()) if not _is_union_tag(p)]
    field = ""
    for part in loc:
        if isinstance(part, int):
            field += f"[{part}]"
        else:
            field += ("." if field else "") + str(part)
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    if kind == "extra_forbidden":
        parent = field.rpartition(".")[0] or "the top level"
        allowed = _allowed_keys(loc[:-1])
        msg = f"unknown key in {parent}" + (f"; allowed: {', '.join(allowed)}" if allowed else "")
    elif kind == "finite_number":
        msg = "must be a finite number (no inf or nan)"
    elif kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        sym = {
            "greater_than": ">",
            "greater_than_equal": ">=",
            "less_than": "<",
            "less_than_equal": "<=",
        }[kind]
        bound = next(iter(ctx.values()), "?")
        msg = f"must be {sym} {bound}"
        limit = _limit_name(loc, bound)
        if limit is not None:
            msg += f" (the limit {limit})"
    elif kind == "literal_error":
        msg = f"must be one of {ctx.get('expected', '?')}"
    elif kind == "union_tag_invalid":
        msg = f"obstacle kind must be one of {ctx.get('expected_tags', '?')}"
    else:
        msg = str(err.get("msg", "invalid"))
    return Problem(field or "scenario", _shallow(err.get("input")), msg)


def _is_union_tag(part: Any) -> bool:
    # pydantic puts the union member's name into loc ("float", "list[...]", "box"...).
    return isinstance(part, str) and (
        part in {"float", "int", "box", "circle", "segment", "polygon", "constrained-float"}
        or part.startswith(("list[", "tuple[", "function-"))
    )


def _limit_name(loc: Sequence[Any], bound: Any) -> str | None:
    """The name of the limit constant (MAX_SPEED...) behind a bound that ``loc`` broke."""
    model: type[BaseModel] | None = Scenario
    info: FieldInfo | None = None
    for part in loc:
        if model is None or isinstance(part, int):
            continue
        info = model.model_fields.get(str(part))
        if info is None:
            return None
        model = _model_of(info.annotation)
    if info is None:
        return None
    names = {
        f.json_schema_extra["limit"]
        for f in _field_infos(info, depth=0)
        if isinstance(f.json_schema_extra, dict)
        and any(bound in (getattr(m, "le", None), getattr(m, "ge", None)) for m in f.metadata)
    }
    return ", ".join(sorted(map(str, names))) or None


def _field_infos(ann: Any, depth: int) -> Iterator[FieldInfo]:
    """Every FieldInfo in an annotation (through unions, lists, tuples and Annotated)."""
    if depth > 8:
        return
    if isinstance(ann, FieldInfo):
        yield ann
        ann = ann.annotation
    for arg in typing.get_args(ann):
        yield from _field_infos(arg, depth + 1)


def _allowed_keys(loc: Sequence[Any]) -> list[str]:
    model: type[BaseModel] | None = Scenario
    for part in loc:
        if model is None or isinstance(part, int):
            continue
        info = model.model_fields.get(str(part))
        if info is None:
            return []
        model = _model_of(info.annotation)
    return sorted(model.model_fields) if model is not None else []


def _model_of(ann: Any) -> type[BaseModel] | None:
    """The table model behind an annotation: ``Robots``, or ``Driver`` in ``Driver | None``;
    for a list of obstacles, none (their keys depend on the kind)."""
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    members = [m for m in typing.get_args(ann) if isinstance(m, type) and issubclass(m, BaseModel)]
    return members[0] if len(members) == 1 else None


#: How deep a value that arrived is echoed in a problem; deeper parts become "...".
ECHO_DEPTH = 8


def _shallow(value: Any, depth: int = ECHO_DEPTH) -> Any:
    """``value`` with what is nested deeper than ``depth`` replaced by ``"..."``, so that a
    hostile document cannot make the error itself recurse without end."""
    if isinstance(value, dict | list | tuple):
        if depth <= 0:
            return "..."
        if isinstance(value, dict):
            return {k: _shallow(v, depth - 1) for k, v in value.items()}
        return [_shallow(v, depth - 1) for v in value]
    return value


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


def _deepcopy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deepcopy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deepcopy(v) for v in value]
    return value


def _tomlable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _tomlable(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_tomlable(v) for v in value]
    return value
