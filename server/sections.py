"""The tables of a scenario file: one frozen pydantic model per TOML table.

[field], [robots], [graph], [channel], [reference], [sim], [operator] and [display], each
with the defaults of the paper's experiment; the whole scenario, its resolved views and its
loading are server/scenario.py, which re-exports every name here. The link keys of [channel]
and [display] (issue 11) and the motion keys of [reference] (issue 12) are written out only
when they are in use, so that a scenario without them reads exactly as it did before them.

In: a parsed table (a dict) from Scenario's validation. Out: the validated section models.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    Field,
    SerializationInfo,
    SerializerFunctionWrapHandler,
    model_serializer,
)

from server.fieldtypes import (
    FROZEN,
    Amplitude,
    Burst,
    DelayModel,
    Every,
    Finite,
    Gain,
    JumpLength,
    Length,
    NonNegative,
    Point,
    Policy,
    Positive,
    Probability,
    ReferenceMotion,
    Speed,
    Steps,
    Trace,
    limited,
)
from server.limits import MAX_REFERENCE_MOVES, MAX_SEED, MAX_SPEED

REFERENCE_MOTION_KEYS: dict[str, tuple[str, ...]] = {
    "none": (),
    "steps": ("interval", "jump", "moves"),
    "multisine": ("amplitude", "frequencies"),
    "path": ("points", "times"),
}
#: Every motion key of [reference].
REFERENCE_KEYS = tuple(k for keys in REFERENCE_MOTION_KEYS.values() for k in keys)


class _Model(BaseModel):
    model_config = FROZEN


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
    moves: Annotated[int, Field(ge=0, **limited("MAX_REFERENCE_MOVES", MAX_REFERENCE_MOVES))] = 10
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
    seed: Annotated[int, Field(ge=0, **limited("MAX_SEED", MAX_SEED))] = 0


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
        float, Field(ge=0, allow_inf_nan=False, **limited("MAX_SPEED", MAX_SPEED))
    ] = 0.0
    """precision: stationary RMS per axis (m/s) of the remnant, white noise through
    1/(T_N s + 1) added before the speed limit, seeded by sim.seed."""
    noise: Annotated[float, Field(ge=0, allow_inf_nan=False, **limited("MAX_SPEED", MAX_SPEED))] = (
        0.0
    )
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
