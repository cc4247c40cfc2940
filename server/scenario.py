"""Scenario files: the pydantic model of a scenario, and reading one from TOML.

A scenario is everything that defines a trial: the field, the robots, the graph, the channel,
the reference, the time step, the default operator model, what the participant sees and the
obstacles. Every field has a default that reproduces the paper's experiment (6 robots on a
ring, T = 0.5 s, scattering), so an empty file is a valid scenario.

In: a TOML file or text, or a parsed document (a dict), with ``--set`` overrides
(server/overrides.py). Out: a validated, frozen :class:`Scenario` and its resolved views
(edges, offsets, initial positions, per-edge values), or one :class:`ScenarioError`.
Validation happens in two passes, both reported together as one ScenarioError: the model's
own field checks (types, ranges, unknown keys; translated in server/problems.py), then the
cross-field checks (server/checks.py: graph connectivity, counts, obstacles inside the field,
robots clear of obstacles, the allocation budgets of server/limits.py).
Every problem names the field (dotted path, robot ids 1-based), the value that arrived and
what is allowed.

The names other modules import from here (Problem, ScenarioError, apply_overrides, the MAX_*
limits...) are re-exported in ``__all__``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import tomli_w
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    SerializationInfo,
    SerializerFunctionWrapHandler,
    Tag,
    ValidationError,
    model_serializer,
)

from server.limits import (
    MAX_DELAY_SLOTS,
    MAX_GAIN,
    MAX_LENGTH,
    MAX_REACTION_TICKS,
    MAX_REFERENCE_MOVES,
    MAX_SAMPLE_VALUES,
    MAX_SEED,
    MAX_SPEED,
    MAX_TICKS,
    MAX_TOPIC_WIDTH,
)
from server.overrides import apply_overrides, parse_override, read_toml
from server.problems import ECHO_DEPTH, Problem, ScenarioError, problems_from_pydantic, too_deep
from server.traces import inline_trace

__all__ = [
    "CHANNEL_LINK_KEYS",
    "DISPLAY_LINK_KEYS",
    "ECHO_DEPTH",
    "MAX_DELAY_SLOTS",
    "MAX_GAIN",
    "MAX_LENGTH",
    "MAX_REACTION_TICKS",
    "MAX_SAMPLE_VALUES",
    "MAX_SEED",
    "MAX_SPEED",
    "MAX_TICKS",
    "MAX_TOPIC_WIDTH",
    "PAPER_OFFSETS",
    "REFERENCE_KEYS",
    "REFERENCE_MOTION_KEYS",
    "Box",
    "Channel",
    "Circle",
    "DelayModel",
    "Display",
    "Driver",
    "FieldSize",
    "Graph",
    "Obstacle",
    "Operator",
    "Point",
    "Policy",
    "Polygon",
    "Problem",
    "Reference",
    "ReferenceMotion",
    "Robots",
    "Scenario",
    "ScenarioError",
    "Segment",
    "Sim",
    "apply_overrides",
    "load",
    "loads",
    "parse_override",
]


def _limited(name: str, value: float) -> dict[str, Any]:
    """Field arguments of an upper bound that the error message names (see
    server/problems.py: _limit_name)."""
    return {"le": value, "json_schema_extra": {"limit": name}}


X = TypeVar("X")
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
#: A probability below 1 (a link that loses every message is no link).
Probability = Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]
#: A mean burst length of losses, in messages.
Burst = Annotated[float, Field(ge=1, allow_inf_nan=False, **_limited("MAX_TICKS", MAX_TICKS))]
#: A count of ticks between two messages.
Every = Annotated[int, Field(ge=1, **_limited("MAX_TICKS", MAX_TICKS))]
DelayModel = Literal["constant", "uniform", "steps", "random-walk", "trace"]
Policy = Literal["hold", "zero", "passive-hold"]
#: A row [t, T] of delay_steps: from t (s) on, messages are sent with delay T (s).
Step = tuple[NonNegative, NonNegative]
#: How the reference moves (issue 12).
ReferenceMotion = Literal["none", "steps", "multisine", "path"]
#: A jump length of a steps reference (m).
JumpLength = Annotated[
    float, Field(ge=0, allow_inf_nan=False, **_limited("MAX_LENGTH", MAX_LENGTH))
]
#: A multisine's amplitude (m): one for both axes, or [ax, ay].
Amplitude = Annotated[
    Annotated[Length, Tag("float")] | Annotated[tuple[Length, Length], Tag("tuple[ax, ay]")],
    Discriminator(lambda v: "tuple[ax, ay]" if isinstance(v, list | tuple) else "float"),
]
#: The keys of [reference] that belong to each motion (the others are refused with it).
REFERENCE_MOTION_KEYS: dict[str, tuple[str, ...]] = {
    "none": (),
    "steps": ("interval", "jump", "moves"),
    "multisine": ("amplitude", "frequencies"),
    "path": ("points", "times"),
}
#: Every motion key of [reference].
REFERENCE_KEYS = tuple(k for keys in REFERENCE_MOTION_KEYS.values() for k in keys)


# The unions below pick their member by the value's shape, so that a bad value is told
# what is wrong with it as what it looks like, not as every member; the tags look like the
# member names that server/problems.py leaves out of a field's path.


def _rows_or_edges(value: Any) -> str:
    nested = isinstance(value, list) and value and isinstance(value[0], list | tuple)
    per_edge = nested and value[0] and isinstance(value[0][0], list | tuple)
    return "list[per edge]" if per_edge else "list[rows]"


def _row_width(value: Any) -> str:
    return (
        "tuple[t, edge, delay]"
        if isinstance(value, list | tuple) and len(value) == 3
        else ("tuple[t, delay]")
    )


def _file_or_rows(value: Any) -> str:
    return "str" if isinstance(value, str) else "list[rows]"


#: delay_steps: rows for every edge, or one list of rows per edge.
Steps = Annotated[
    Annotated[list[Step], Tag("list[rows]")] | Annotated[list[list[Step]], Tag("list[per edge]")],
    Discriminator(_rows_or_edges),
]
#: A row of a delay trace: [t, delay] for every edge, or [t, "i-j", delay] for one edge.
TraceRow = Annotated[
    Annotated[tuple[NonNegative, NonNegative], Tag("tuple[t, delay]")]
    | Annotated[tuple[NonNegative, str, NonNegative], Tag("tuple[t, edge, delay]")],
    Discriminator(_row_width),
]
#: A trace: a file name (read by load), or its rows.
Trace = Annotated[
    Annotated[str, Tag("str")] | Annotated[list[TraceRow], Tag("list[rows]")],
    Discriminator(_file_or_rows),
]
#: A topic template, made once per robot: short, and with a short field width.
Topic = Annotated[str, Field(max_length=200)]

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
    # The link layer (issue 11; docs/model.md, "Link models"): each key one value, or one
    # per edge. At their defaults the layer is off and the channel is exactly as before.
    delay_model: DelayModel | list[DelayModel] = "constant"
    """How T(sigma), the delay of a message sent at sigma, is drawn."""
    delay_min: NonNegative | list[NonNegative] | None = None
    """uniform and random-walk: the smallest delay (s)."""
    delay_max: NonNegative | list[NonNegative] | None = None
    """uniform and random-walk: the largest delay (s)."""
    delay_walk: NonNegative | list[NonNegative] | None = None
    """random-walk: std of the change per knot (s); default (delay_max - delay_min) / 4."""
    delay_period: Positive | list[Positive] = 1.0
    """random-walk: time between knots (s); T is linear between knots."""
    delay_steps: Steps | None = None
    """steps: rows [t, T], for every edge or one list per edge; ``delay`` before the first."""
    trace: Trace | None = None
    """trace: a CSV file next to the scenario file (inlined when loaded), or its rows."""
    jitter: NonNegative | list[NonNegative] = 0.0
    """Std of each message's own extra delay (s), truncated at +-JITTER_SPAN std."""
    loss: Probability | list[Probability] = 0.0
    """Stationary probability that a message is lost."""
    loss_burst: Burst | list[Burst] = 1.0
    """Mean burst length of losses (messages); 1 = independent losses."""
    send_every: Every | list[Every] = 1
    """A message is sent on ticks k with k % send_every == 0 only."""
    policy: Policy | list[Policy] = "zero"
    """What the receiver gives when no fresh wave arrived."""
    scaling: bool | list[bool] = False
    """The time-varying-delay correction (scale by f, f^2 = (sigma_k - sigma_k-1) / h)."""
    tdpa: bool | list[bool] = False
    """The passivity controller on each half-edge (the observer always runs)."""

    @model_serializer(mode="wrap")
    def _dump(
        self, handler: SerializerFunctionWrapHandler, info: SerializationInfo
    ) -> dict[str, Any]:
        out: dict[str, Any] = _without_unused(self, handler(self), info, CHANNEL_LINK_KEYS)
        return out


class Reference(_Model):
    """q_r(t), the operator's desired position: constant, or moving (issue 12; docs/model.md,
    "A moving reference"). Keys of another ``motion`` are refused (server/referencechecks.py)."""

    position: Point = (0.55, 0.60)
    """q_r at t = 0 (m): the constant when ``motion = "none"``, the centre of a multisine."""
    tolerance: Length = 0.05
    """Arrival tolerance (m)."""
    motion: ReferenceMotion = "none"
    """How q_r moves: not at all, in ``steps``, as a ``multisine``, along a ``path``."""
    interval: Positive = 15.0
    """steps: a jump at t = interval, 2 interval, ..., moves interval (s)."""
    jump: tuple[JumpLength, JumpLength] = (0.3, 0.5)
    """steps: [min, max] of the jump length (m), drawn uniformly; the direction uniformly."""
    moves: Annotated[int, Field(ge=0, **_limited("MAX_REFERENCE_MOVES", MAX_REFERENCE_MOVES))] = 10
    """steps: the number of jumps."""
    amplitude: Amplitude = 0.05
    """multisine: the amplitude of each sine (m), one for both axes or [ax, ay]."""
    frequencies: list[Positive] = []
    """multisine: the frequencies (Hz), distinct; each sine has its own seeded phase per axis."""
    points: list[Point] = []
    """path: the knots' positions (m), reached at ``times``; linear in between."""
    times: list[Positive] = []
    """path: the time (s) of each point, strictly increasing; the last point is held after."""

    @model_serializer(mode="wrap")
    def _dump(
        self, handler: SerializerFunctionWrapHandler, info: SerializationInfo
    ) -> dict[str, Any]:
        data = handler(self)
        if not info.mode_is_json() or not isinstance(data, dict):
            return data  # type: ignore[no-any-return]
        # Files and summaries carry the keys of their motion only: motion = "none" reads
        # exactly as a reference did before it could move.
        own = REFERENCE_MOTION_KEYS[self.motion]
        out: dict[str, Any] = {}
        for k, v in data.items():
            if k == "motion" and self.motion == "none":
                continue
            if k in REFERENCE_KEYS and k not in own:
                continue
            out[k] = v
        return out


class Sim(_Model):
    dt: Annotated[float, Field(gt=0, le=1.0, allow_inf_nan=False)] = 0.01
    """Tick period h (s)."""
    duration: Positive = 600.0
    """Trial length (s)."""
    plant: Literal["pymunk", "kinematic"] = "pymunk"
    seed: Annotated[int, Field(ge=0, **_limited("MAX_SEED", MAX_SEED))] = 0


class Operator(_Model):
    """The operator model of headless runs, and the speed limit of every operator."""

    model: Literal["proportional", "precision", "waypoints", "replay", "none"] = "proportional"
    gain: Gain = 0.5
    """K in u_h = sat_vmax(K (target - z)) (1/s)."""
    vmax: Speed = 0.2
    """Operator speed limit (m/s): caps models and clamps human commands alike."""
    reaction_delay: NonNegative = 0.0
    """tau_h (s): the model sees e = q_r - z as it was tau_h ago."""
    lag: NonNegative = 0.0
    """Time constant of a first-order lag on u_h (s); 0 means none (precision: T_I)."""
    lead: NonNegative = 0.0
    """precision: T_L (s), the lead (T_L s + 1); 0 means none."""
    neuromuscular: NonNegative = 0.0
    """precision: T_N (s), the neuromuscular lag 1/(T_N s + 1); 0 means none."""
    remnant: Annotated[
        float, Field(ge=0, allow_inf_nan=False, **_limited("MAX_SPEED", MAX_SPEED))
    ] = 0.0
    """precision: stationary RMS per axis (m/s) of the remnant, white noise through
    1/(T_N s + 1) added before the speed limit, seeded by sim.seed."""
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
    """replay: a samples.csv whose uhsent_x, uhsent_y columns (the command as sent), else
    uh_x, uh_y, are played back."""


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
    # The human links (issue 11): constant delay, jitter, independent losses.
    delay: NonNegative = 0.0
    """Delay of the frames the participant sees (s)."""
    jitter: NonNegative = 0.0
    """Std of each frame's own extra delay (s)."""
    loss: Probability = 0.0
    """Probability that a frame is lost."""
    command_delay: NonNegative = 0.0
    """Delay of the participant's commands on their way to the robots (s)."""
    command_jitter: NonNegative = 0.0
    """Std of each command's own extra delay (s)."""
    command_loss: Probability = 0.0
    """Probability that a command is lost."""

    @model_serializer(mode="wrap")
    def _dump(
        self, handler: SerializerFunctionWrapHandler, info: SerializationInfo
    ) -> dict[str, Any]:
        out: dict[str, Any] = _without_unused(self, handler(self), info, DISPLAY_LINK_KEYS)
        return out


#: The link keys of [channel] and [display] (issue 11). Written out (files, summaries, the
#: API's JSON) only when they differ from their defaults, so that a scenario without links
#: reads exactly as it did before them.
CHANNEL_LINK_KEYS = (
    "delay_model",
    "delay_min",
    "delay_max",
    "delay_walk",
    "delay_period",
    "delay_steps",
    "trace",
    "jitter",
    "loss",
    "loss_burst",
    "send_every",
    "policy",
    "scaling",
    "tdpa",
)
DISPLAY_LINK_KEYS = (
    "delay",
    "jitter",
    "loss",
    "command_delay",
    "command_jitter",
    "command_loss",
)


def _without_unused(
    model: BaseModel, data: Any, info: SerializationInfo, keys: Sequence[str]
) -> Any:
    """``data`` (a model's JSON dump) without the link keys at their defaults. Python dumps
    keep every key, so that a copy rebuilt from one (server/params.py) is complete."""
    if not info.mode_is_json() or not isinstance(data, dict):
        return data
    fields = type(model).model_fields
    return {
        k: v for k, v in data.items() if k not in keys or getattr(model, k) != fields[k].default
    }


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

    def edge_values(self, value: X | list[X]) -> list[X]:
        """One value per edge, of any type: the list as given, or the value repeated."""
        if isinstance(value, list):
            return list(value)
        return [value] * len(self.edge_list())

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
            raise ScenarioError(source, problems_from_pydantic(exc, Scenario)) from None
        except RecursionError:
            raise ScenarioError(source, [too_deep("scenario")]) from None
        # Imported here, not at the top: the checks read these models (isinstance on the
        # obstacle kinds, Driver's defaults), so server.checks imports this module.
        from server.checks import check

        problems = check(scenario)
        if problems:
            raise ScenarioError(source, problems)
        return scenario

    def to_toml(self) -> str:
        return tomli_w.dumps(_tomlable(self.model_dump(mode="json", exclude_none=True)))


# -- loading ---------------------------------------------------------------------------------


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Read a scenario TOML file, apply ``key=value`` overrides, validate. A trace file it
    names (``channel.trace``) is read from the file's folder and inlined as rows."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(source, [Problem("file", source, f"cannot read: {exc}")]) from None
    data = apply_overrides(read_toml(text, source), overrides, source)
    return Scenario.parse(inline_trace(data, path.parent, source), source=source)


def loads(text: str, source: str = "scenario", overrides: Sequence[str] = ()) -> Scenario:
    return Scenario.parse(
        apply_overrides(read_toml(text, source), overrides, source), source=source
    )


def _tomlable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _tomlable(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_tomlable(v) for v in value]
    return value
