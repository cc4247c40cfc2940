"""Websocket messages between the server and a browser (or ``hrn operate``).

Every message is a JSON object with a ``type`` and a protocol version ``v``. The pydantic
models below are the contract (tests validate what the server sends against them, and they
validate everything a client sends). The server builds the frequent ``frame`` messages as
plain dicts with the same fields and encodes each once with orjson for every client of a role,
because a pydantic round trip per frame and per client would cost more than the tick itself.

Server -> client: ``hello`` (once, on join: geometry, role, what to show, where the trial is),
``frame`` (at the display rate, only what the role may see; late frames are dropped, not
queued), ``status`` (state changes), ``error``, ``pong``.
Client -> server: ``command`` {seq, vx, vy} in m/s (participant only), ``ping``.

What a participant's frame carries is set by the scenario's ``[display]``: by default z, the
applied command and the echo of the last command applied (the paper's information structure:
the operator sees z and q_r, never the robots). Observers and the experimenter also get every
robot (q, xi and the bodies eta), the energy terms and the metrics so far.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import orjson
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

#: The protocol version this server speaks.
VERSION = 1

Role = Literal["participant", "observer", "experimenter"]
State = Literal["created", "running", "paused", "finished", "interrupted"]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = tuple[float, float]


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid")

    v: Literal[1] = 1
    """Protocol version."""


# -- server -> client ------------------------------------------------------------------------


class Hello(_Message):
    """Sent once on join. Static geometry and where the trial is now (a reloaded page
    rejoins from here: ``t``, ``state`` and the ``trail`` of z so far)."""

    type: Literal["hello"] = "hello"
    role: Role
    trial: str
    state: State
    t: float
    """Trial time now (s)."""
    dt: float
    """Tick period (s)."""
    rate: float
    """Frames per second the server sends."""
    field: dict[str, float]
    """The arena: ``{"width": ..., "height": ...}`` (m)."""
    display: dict[str, bool]
    """What this role is shown (the scenario's ``[display]`` flags; all true for observers)."""
    vmax: float
    """Operator speed limit (m/s): commands faster than this are scaled down to it."""
    deadman: float
    """A command older than this (s) counts as zero: send one at least this often."""
    command_rate: float
    """Most commands per second accepted."""
    drag_gain: float
    """Browser drag gain (1/s): u_h = drag_gain * (pointer - press point)."""
    control: Literal["human", "model", "zero"]
    """Who drives u_h now."""
    reference: Point | None = None
    """q_r (m), if shown."""
    tolerance: float | None = None
    """Arrival tolerance (m), if q_r is shown."""
    obstacles: list[dict[str, Any]] | None = None
    """The scenario's obstacles, as in the scenario file, if shown."""
    trail: list[Point] | None = None
    """z so far, at most ``TRAIL_POINTS`` points evenly spaced in time, if shown."""
    robots: dict[str, Any] | None = None
    """count, radius, accessible (1-based), offsets: if robots are shown."""
    graph: list[tuple[int, int]] | None = None
    """Edges (1-based), if shown."""
    condition: str | None = None
    """The trial's condition label, if shown."""
    participant: str | None = None
    """The participant id (observers and the experimenter only)."""
    scenario: str | None = None
    """The scenario's name (observers and the experimenter only)."""
    columns: list[str] | None = None
    """The columns of a sample row (``server.rows.RowLayout``), as in ``samples.csv``'s
    header: read a row by these names, not by position (observers and the experimenter)."""


class Energy(BaseModel):
    model_config = ConfigDict(extra="forbid")

    S_rob: float
    S_ch: float
    W: float
    """Supply from the operator so far."""
    S0: float
    """S at t = 0: passivity is S_rob + S_ch - S0 <= W."""


class Frame(_Message):
    """One display frame: the newest tick when the frame left."""

    type: Literal["frame"] = "frame"
    t: float
    """Trial time of the sample (s)."""
    k: int
    """Tick index."""
    ts: float
    """Server wall clock when the frame was encoded (s since the epoch), for latency."""
    u: Point
    """u_h applied over this tick (m/s)."""
    seq: int
    """seq of the participant command applied over this tick, -1 if none (a model, zero)."""
    z: Point | None = None
    """z (m), if shown."""
    q: list[Point] | None = None
    """Every robot's q_i (m), if shown (observers: always)."""
    eta: list[Point] | None = None
    """Every body eta_i = q_i + d_i (m), if shown (observers: always)."""
    xi: list[Point] | None = None
    """Observers only."""
    energy: Energy | None = None
    """Observers only."""
    metrics: dict[str, Any] | None = None
    """The measures so far (observers only)."""
    overruns: int | None = None
    """Ticks that started more than one period late so far (observers only)."""


class Status(_Message):
    """A change of the trial's state, its control, its participant's connection, or its
    robots' driver."""

    type: Literal["status"] = "status"
    state: State
    t: float
    control: Literal["human", "model", "zero"]
    reason: str | None = None
    """Why: e.g. ``start``, ``pause``, ``disconnect``, ``estop``, ``duration``, ``stop``;
    on real robots ``driver: ...`` with the driver's sentence (a pause, a resume, or an
    event such as ``driver: rosbridge link lost: ...``, state unchanged)."""
    participant_connected: bool | None = None
    """Observers and the experimenter only."""


class Error(_Message):
    """Something a client sent could not be used; says what was expected and what arrived."""

    type: Literal["error"] = "error"
    code: str
    """Machine-readable: ``bad-message``, ``version``, ``read-only``, ``rate-limit``,
    ``forbidden``, ``busy``, ``not-found``, ``model-driven``."""
    message: str
    field: str | None = None
    value: Any = None


class Pong(_Message):
    """Reply to a ping, echoing its ``id``."""

    type: Literal["pong"] = "pong"
    id: int | float | str | None = None
    ts: float
    """Server wall clock (s since the epoch)."""


ServerMessage = Annotated[Hello | Frame | Status | Error | Pong, Field(discriminator="type")]


# -- client -> server ------------------------------------------------------------------------


class Command(_Message):
    """A velocity command u_h (m/s), world frame. ``seq`` increases per command; frames
    echo the seq of the command they applied."""

    type: Literal["command"]
    seq: Annotated[int, Field(ge=0)]
    vx: Finite
    vy: Finite

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"type": "command", "v": 1, "seq": 7, "vx": 0.1, "vy": -0.05}]
        },
    )


class Ping(_Message):
    type: Literal["ping"]
    id: int | float | str | None = None


ClientMessage = Annotated[Command | Ping, Field(discriminator="type")]

_client_adapter: TypeAdapter[Command | Ping] = TypeAdapter(ClientMessage)
_server_adapter: TypeAdapter[Hello | Frame | Status | Error | Pong] = TypeAdapter(ServerMessage)


class BadMessage(ValueError):
    """A client message that cannot be used, as the ``error`` to send back."""

    def __init__(self, error: Error) -> None:
        self.error = error
        super().__init__(error.message)


_COMMAND_SHAPE = " (a command is {type, v, seq >= 0, vx, vy} in m/s)"


def parse_client(data: str | bytes) -> Command | Ping:
    """Validate one message from a client; raise BadMessage saying what was wrong."""
    try:
        raw = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise BadMessage(
            Error(code="bad-message", message=f"expected a JSON object, got invalid JSON: {exc}")
        ) from None
    if not isinstance(raw, dict):
        raise BadMessage(
            Error(
                code="bad-message",
                message=f"expected a JSON object with 'type' and 'v', got {type(raw).__name__}",
            )
        )
    if raw.get("v", VERSION) != VERSION:
        raise BadMessage(
            Error(
                code="version",
                field="v",
                value=raw.get("v"),
                message=f"this server speaks protocol v = {VERSION}",
            )
        )
    kind = raw.get("type")
    if kind not in ("command", "ping"):
        raise BadMessage(
            Error(
                code="bad-message",
                field="type",
                value=kind,
                message="expected type 'command' or 'ping'",
            )
        )
    try:
        return _client_adapter.validate_python(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"][1:]) or None
        raise BadMessage(
            Error(
                code="bad-message",
                field=field,
                value=_jsonable(err.get("input")),
                message=f"{kind}: {err['msg']}" + (_COMMAND_SHAPE if kind == "command" else ""),
            )
        ) from None


def parse_server(data: str | bytes) -> Hello | Frame | Status | Error | Pong:
    """Validate one message from the server (clients and tests)."""
    return _server_adapter.validate_json(data)


def encode(message: BaseModel | dict[str, Any]) -> str:
    """A message as the text of one websocket frame."""
    if isinstance(message, BaseModel):
        message = message.model_dump(mode="json", exclude_none=True)
    return orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY).decode()


def _jsonable(value: Any) -> Any:
    try:
        orjson.dumps(value)
    except TypeError:
        return repr(value)
    return value
