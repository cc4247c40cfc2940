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

Numbers from clients are strict JSON numbers (a string such as ``"0.1"`` or ``true`` is
refused), finite and in range: ``seq`` an integer 0 <= seq < ``SEQ_LIMIT`` (2^53, the
integers a JavaScript number and a float64 hold exactly), ``vx``/``vy`` within
+-``COMMAND_LIMIT`` m/s. :func:`parse_client` is the one place that checks them: the layers
behind it (the trial, the gate, the runner, the recorder) take them as they come. A refused
message gets an ``error`` naming the field, the value and the rule; the connection stays.

Heartbeat: a participant sends something (a ``command`` or a ``ping``) at least every
``heartbeat`` s (announced in ``hello``); the server treats a participant silent for longer
as gone (its trial's ``display.on_disconnect`` policy applies) and closes the socket with
code ``HEARTBEAT_CLOSE``. Clients ping when they have sent nothing for ``heartbeat / 4``.

What a participant's frame carries is set by the scenario's ``[display]``: by default z, the
applied command and the echo of the last command applied (the paper's information structure:
the operator sees z and q_r, never the robots), and q_r itself when it moves
(``[reference] motion``; ``hello`` says so with ``reference_moves``). Observers and the
experimenter also get every robot (q, xi and the bodies eta), the energy terms and the
metrics so far.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import orjson
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

#: The protocol version this server speaks.
VERSION = 1
#: ``seq`` is an integer below this: 2^53, exact in a JavaScript number, a float64 and SQLite.
SEQ_LIMIT = 2**53
#: Largest magnitude of a command component (m/s); faster commands are clamped to vmax
#: anyway, so this only refuses numbers that cannot be a hand's command.
COMMAND_LIMIT = 1000.0
#: Longest ``id`` of a ping (characters, if a string): the pong echoes it.
PING_ID_LIMIT = 64
#: Most seconds a participant may stay silent (no command, no ping) before it counts as gone.
HEARTBEAT = 1.0
#: Close code for a participant whose heartbeat lapsed (4000-4999: the application's own;
#: 4408 as HTTP's 408 Request Timeout).
HEARTBEAT_CLOSE = 4408
#: Close code for a refusal or a message flood (policy violation).
POLICY_CLOSE = 1008

Role = Literal["participant", "observer", "experimenter"]
State = Literal["created", "running", "paused", "finished", "interrupted"]
Control = Literal["human", "model", "zero"]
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
    heartbeat: float = HEARTBEAT
    """A participant silent for longer than this (s) counts as gone: ping when idle."""
    drag_gain: float
    """Browser drag gain (1/s): u_h = drag_gain * (pointer - press point)."""
    control: Literal["human", "model", "zero"]
    """Who drives u_h now."""
    reference: Point | None = None
    """q_r (m) when the client joined, if shown (the constant q_r when it does not move)."""
    reference_moves: bool | None = None
    """Whether q_r moves (``[reference] motion`` is not ``none``), if q_r is shown: when it
    does, every frame carries ``qr``, the q_r to draw and aim at."""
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


class Links(BaseModel):
    """Each edge's energy balance over its link (``Channel.link_state()``): arrays of shape
    (E, 2), edges in the order of ``graph.edges``, column 0 the direction side i receives,
    column 1 the one side j receives; energies after the paper's 1/m, as S."""

    model_config = ConfigDict(extra="forbid")

    active: bool
    """Whether the channel's link layer is on (off: every number is 0)."""
    observer: list[Point]
    """W_h, the passivity observer: energy sent to the direction minus energy given out."""
    emitted: list[Point]
    """Energy the sender emitted on the direction so far."""
    given: list[Point]
    """Energy the receiver gave out so far."""
    lost: list[tuple[int, int]]
    """Messages lost so far."""
    actions: list[tuple[int, int]]
    """Ticks the passivity controller acted (``channel.tdpa``)."""
    broken: list[bool]
    """Per edge: an observer is below -1e-9 (a ``passivity`` event), until both are >= 0."""
    dissipated: float
    """D, the energy the links removed so far."""


class Frame(_Message):
    """One display frame: the newest tick when the frame left (for the participant under a
    display link: the tick it is shown, ``Simulation.shown_tick``)."""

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
    qr: Point | None = None
    """q_r (m) now, if the role is shown q_r and it moves (absent otherwise): the newest
    tick's, also in a participant frame that a display link delays, since q_r is the task,
    shown by the participant's own machine, not something the network carries."""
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
    links: Links | None = None
    """Each edge's energy balance (observers only, ``LINKS_RATE`` times a second)."""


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


Component = Annotated[
    float, Field(strict=True, allow_inf_nan=False, ge=-COMMAND_LIMIT, le=COMMAND_LIMIT)
]


class Command(_Message):
    """A velocity command u_h (m/s), world frame. ``seq`` increases per command; frames
    echo the seq of the command they applied."""

    type: Literal["command"]
    seq: Annotated[int, Field(strict=True, ge=0, lt=SEQ_LIMIT)]
    vx: Component
    vy: Component

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"type": "command", "v": 1, "seq": 7, "vx": 0.1, "vy": -0.05}]
        },
    )


PingId = (
    Annotated[int, Field(strict=True, gt=-SEQ_LIMIT, lt=SEQ_LIMIT)]
    | Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-SEQ_LIMIT, le=SEQ_LIMIT)]
    | Annotated[str, Field(max_length=PING_ID_LIMIT)]
    | None
)


class Ping(_Message):
    """Anything to say that the client is alive; answered with a ``pong``."""

    type: Literal["ping"]
    id: PingId = None


ClientMessage = Annotated[Command | Ping, Field(discriminator="type")]

_client_adapter: TypeAdapter[Command | Ping] = TypeAdapter(ClientMessage)
_server_adapter: TypeAdapter[Hello | Frame | Status | Error | Pong] = TypeAdapter(ServerMessage)


class BadMessage(ValueError):
    """A client message that cannot be used, as the ``error`` to send back."""

    def __init__(self, error: Error) -> None:
        self.error = error
        super().__init__(error.message)


_COMMAND_KEYS = frozenset(("type", "v", "seq", "vx", "vy"))
_PING_KEYS = frozenset(("type", "v", "id"))
_COMMAND_SHAPE = "a command is {type, v, seq, vx, vy}"


def _bad(field: str | None, value: Any, message: str, code: str = "bad-message") -> BadMessage:
    return BadMessage(Error(code=code, field=field, value=_jsonable(value), message=message))


def _kind(value: Any) -> str:
    """What a JSON value is, in JSON's words."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, list):
        return "an array"
    return "an object"


def _shown(value: Any) -> str:
    text = orjson.dumps(_jsonable(value)).decode()
    return text if len(text) <= 60 else text[:57] + "..."


def _component(raw: dict[str, Any], key: str) -> float:
    value = raw[key]
    kind = type(value)
    if kind is float or kind is int:
        v = float(value)
        if -COMMAND_LIMIT <= v <= COMMAND_LIMIT:  # NaN fails too (orjson never makes one)
            return v
        rule = f"within +-COMMAND_LIMIT = {COMMAND_LIMIT:g} m/s"
    else:
        rule = f"a JSON number (m/s), not {_kind(value)}"
    raise _bad(key, value, f"command.{key}: expected {rule}; got {_shown(value)}")


def _command(raw: dict[str, Any]) -> Command:
    if raw.keys() != _COMMAND_KEYS and (raw.keys() | {"v"}) != _COMMAND_KEYS:
        extra = sorted(raw.keys() - _COMMAND_KEYS)
        if extra:
            raise _bad(
                extra[0], raw[extra[0]], f"command: unknown field {extra[0]!r}; {_COMMAND_SHAPE}"
            )
        missing = sorted(_COMMAND_KEYS - raw.keys() - {"v"})
        raise _bad(missing[0], None, f"command: field {missing[0]!r} is missing; {_COMMAND_SHAPE}")
    seq = raw["seq"]
    if type(seq) is not int or not 0 <= seq < SEQ_LIMIT:
        rule = (
            f"an integer, 0 <= seq < SEQ_LIMIT = 2^53, not {_kind(seq)}"
            if type(seq) is not int
            else "0 <= seq < SEQ_LIMIT = 2^53"
        )
        raise _bad("seq", seq, f"command.seq: expected {rule}; got {_shown(seq)}")
    vx = _component(raw, "vx")
    vy = _component(raw, "vy")
    return Command.model_construct(type="command", v=VERSION, seq=seq, vx=vx, vy=vy)


def _ping(raw: dict[str, Any]) -> Ping:
    extra = sorted(raw.keys() - _PING_KEYS)
    if extra:
        raise _bad(
            extra[0], raw[extra[0]], f"ping: unknown field {extra[0]!r}; a ping is {{type, v, id}}"
        )
    pid = raw.get("id")
    kind = type(pid)
    ok = (
        pid is None
        or (kind is int and -SEQ_LIMIT < pid < SEQ_LIMIT)
        or (kind is float and -SEQ_LIMIT <= pid <= SEQ_LIMIT)
        or (kind is str and len(pid) <= PING_ID_LIMIT)
    )
    if not ok:
        raise _bad(
            "id",
            pid,
            "ping.id: expected null, a number (|id| < 2^53) or a string of at most "
            f"PING_ID_LIMIT = {PING_ID_LIMIT} characters; got {_shown(pid)}",
        )
    return Ping.model_construct(type="ping", v=VERSION, id=pid)


def parse_client(data: str | bytes) -> Command | Ping:
    """Check one message from a client; raise BadMessage saying what was wrong.

    The one check of client numbers (see the module docstring); O(1) and cheap, without a
    pydantic round trip, so that a flood of messages costs the event loop little. The
    pydantic models above state the same rules (tests check that both agree)."""
    try:
        raw = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise _bad(None, None, f"expected a JSON object, got invalid JSON: {exc}") from None
    if type(raw) is not dict:
        raise _bad(None, None, f"expected a JSON object with 'type' and 'v', got {_kind(raw)}")
    v = raw.get("v", VERSION)
    if type(v) is not int or v != VERSION:
        raise _bad(
            "v",
            v,
            f"expected protocol v = {VERSION} (the one this server speaks), got v = {_shown(v)}",
            code="version",
        )
    kind = raw.get("type")
    if kind == "command":
        return _command(raw)
    if kind == "ping":
        return _ping(raw)
    raise _bad("type", kind, f"expected type 'command' or 'ping', got {_shown(kind)}")


def parse_server(data: str | bytes) -> Hello | Frame | Status | Error | Pong:
    """Validate one message from the server (clients and tests)."""
    return _server_adapter.validate_json(data)


def validate_client(raw: Any) -> Command | Ping:
    """The pydantic models' verdict on a client message (tests: the same rules as
    :func:`parse_client`)."""
    return _client_adapter.validate_python(raw)


# -- builders: every message the server sends is made here -----------------------------------


def status(
    state: State,
    t: float,
    control: Control,
    reason: str | None,
    participant_connected: bool | None = None,
) -> dict[str, Any]:
    """A ``status`` message (see :class:`Status`); ``participant_connected`` only for the
    roles that see everything."""
    msg: dict[str, Any] = {
        "type": "status",
        "v": VERSION,
        "state": state,
        "t": t,
        "control": control,
        "reason": reason,
    }
    if participant_connected is not None:
        msg["participant_connected"] = participant_connected
    return msg


def error(code: str, message: str, field: str | None = None, value: Any = None) -> str:
    """An ``error`` message, encoded (see :class:`Error`)."""
    msg: dict[str, Any] = {"type": "error", "v": VERSION, "code": code, "message": message}
    if field is not None:
        msg["field"] = field
    if value is not None:
        msg["value"] = _jsonable(value)
    return encode(msg)


def pong(ping: Ping, ts: float) -> str:
    """The ``pong`` answering ``ping``, encoded, with the server's wall clock ``ts``."""
    msg: dict[str, Any] = {"type": "pong", "v": VERSION, "ts": ts}
    if ping.id is not None:
        msg["id"] = ping.id
    return encode(msg)


def command(seq: int, u_h: tuple[float, float]) -> str:
    """A ``command`` message (clients), encoded: u_h (m/s) and its ``seq``."""
    return encode({"type": "command", "v": VERSION, "seq": seq, "vx": u_h[0], "vy": u_h[1]})


def ping(id: int | str | None = None) -> str:
    """A ``ping`` message (clients), encoded."""
    msg: dict[str, Any] = {"type": "ping", "v": VERSION}
    if id is not None:
        msg["id"] = id
    return encode(msg)


def hello(**fields: Any) -> dict[str, Any]:
    """A ``hello`` message (see :class:`Hello` for the fields; the optional ones are left
    out when None)."""
    return {"type": "hello", "v": VERSION, **{k: v for k, v in fields.items() if v is not None}}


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
