"""Websocket messages: what clients may send, and what the server's fast path builds."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import numpy as np
import orjson
import pytest
from pydantic import ValidationError

from server import protocol
from server.broadcast import Frames, Trail
from server.protocol import BadMessage, Command, Ping, parse_client
from server.runner import Latest
from server.scenario import Scenario
from server.simulation import Simulation


def test_a_command_and_a_ping_parse() -> None:
    cmd = parse_client('{"type": "command", "v": 1, "seq": 3, "vx": 0.1, "vy": -0.2}')
    assert isinstance(cmd, Command) and (cmd.seq, cmd.vx, cmd.vy) == (3, 0.1, -0.2)
    assert isinstance(parse_client(b'{"type": "ping", "v": 1, "id": 9}'), Ping)


@pytest.mark.parametrize(
    ("text", "code", "field"),
    [
        ('{"type": "command", "v": 1, "seq": 1, "vx": NaN, "vy": 0}', "bad-message", None),
        ('{"type": "command", "v": 1, "seq": 1, "vx": 1e999, "vy": 0}', "bad-message", None),
        ('{"type": "command", "v": 1, "seq": 1, "vx": "fast", "vy": 0}', "bad-message", "vx"),
        ('{"type": "command", "v": 1, "seq": -1, "vx": 0, "vy": 0}', "bad-message", "seq"),
        ('{"type": "command", "v": 1, "seq": 1, "vx": 0}', "bad-message", "vy"),
        ('{"type": "command", "v": 1, "seq": 1, "vx": 0, "vy": 0, "w": 1}', "bad-message", "w"),
        ('{"type": "command", "v": 2, "seq": 1, "vx": 0, "vy": 0}', "version", "v"),
        ('{"type": "teleport", "v": 1}', "bad-message", "type"),
        ("[1, 2]", "bad-message", None),
        ("not json", "bad-message", None),
    ],
)
def test_bad_messages_say_what_was_wrong(text: str, code: str, field: str | None) -> None:
    with pytest.raises(BadMessage) as info:
        parse_client(text)
    err = info.value.error
    assert err.code == code and err.field == field and err.message


def _latest() -> tuple[Scenario, Latest, float]:
    s = Scenario.parse({"sim": {"plant": "kinematic"}, "obstacles": []})
    sim = Simulation(s)
    row = sim.step((0.1, 0.0)).row.copy()
    return s, Latest(0, row, 4), sim.s0


def test_participant_frames_carry_only_what_display_allows() -> None:
    s, latest, s0 = _latest()
    frames = Frames(s, s0)
    msg = frames.participant(latest, 1.0)
    assert set(msg) == {"type", "v", "t", "k", "ts", "u", "seq", "z"}
    parsed = protocol.parse_server(protocol.encode(msg))
    assert isinstance(parsed, protocol.Frame) and parsed.seq == 4 and parsed.q is None
    shown = Scenario.parse({"sim": {"plant": "kinematic"}, "display": {"robots": True, "z": False}})
    msg = Frames(shown, s0).participant(latest, 1.0)
    assert "z" not in msg and np.asarray(msg["q"]).shape == (6, 2)


def test_observer_frames_carry_everything_and_validate() -> None:
    s, latest, s0 = _latest()
    msg = Frames(s, s0).observer(latest, 1.0, {"samples": 1}, 0)
    parsed = protocol.parse_server(protocol.encode(msg))
    assert isinstance(parsed, protocol.Frame)
    assert parsed.q is not None and len(parsed.q) == 6 and parsed.energy is not None
    assert parsed.eta is not None
    d = np.array(s.offset_list())
    assert np.allclose(np.array(parsed.eta) - np.array(parsed.q), d)
    assert s0 == parsed.energy.S0 and parsed.metrics == {"samples": 1}


def test_trail_stays_bounded_and_evenly_spaced() -> None:
    trail = Trail()
    for k in range(200_000):
        trail.add(k * 0.01, np.array([k, 0.0]))
    assert len(trail.points) < protocol_trail_limit()
    xs = np.diff([p[0] for p in trail.points])
    assert np.all(xs == xs[0])


def protocol_trail_limit() -> int:
    from server.broadcast import TRAIL_POINTS

    return TRAIL_POINTS


def test_a_client_hands_off_to_the_runner_before_every_send() -> None:
    from server.broadcast import Client

    log: list[str] = []

    async def send(text: str) -> None:
        log.append(text)

    async def close(code: int, reason: str) -> None:
        log.append(f"close {code}")

    async def run() -> None:
        client = Client("observer", send, close, handoff=lambda: log.append("handoff"))
        client.send("hello")
        client.offer_frame("frame")
        pump = asyncio.create_task(client.pump())
        while "frame" not in log:
            await asyncio.sleep(0)
        client.close(1000, "done")
        await pump

    # A thread of its own: asyncio.run refuses where a loop runs (the browser tests' one).
    thread = threading.Thread(target=lambda: asyncio.run(run()))
    thread.start()
    thread.join(30)
    assert log == ["handoff", "hello", "handoff", "frame", "close 1000"]


# -- strict client numbers: the fast check and the models agree ------------------------------

_MESSAGES = [
    {"type": "command", "v": 1, "seq": 0, "vx": 0.0, "vy": 0},
    {"type": "command", "seq": 2**53 - 1, "vx": -1000.0, "vy": 1000},
    {"type": "command", "v": 1, "seq": 2**53, "vx": 0.1, "vy": 0.0},
    {"type": "command", "v": 1, "seq": 2**63, "vx": 0.1, "vy": 0.0},
    {"type": "command", "v": 1, "seq": "99999999999999999999999999", "vx": 0.1, "vy": 0},
    {"type": "command", "v": 1, "seq": "7", "vx": 0.1, "vy": 0},
    {"type": "command", "v": 1, "seq": 7.0, "vx": 0.1, "vy": 0},
    {"type": "command", "v": 1, "seq": True, "vx": 0.1, "vy": 0},
    {"type": "command", "v": 1, "seq": -1, "vx": 0.1, "vy": 0},
    {"type": "command", "v": 1, "seq": 1, "vx": "0.1", "vy": 0},
    {"type": "command", "v": 1, "seq": 1, "vx": True, "vy": 0},
    {"type": "command", "v": 1, "seq": 1, "vx": 0.1, "vy": None},
    {"type": "command", "v": 1, "seq": 1, "vx": 1000.5, "vy": 0},
    {"type": "command", "v": 1, "seq": 1, "vx": [0.1], "vy": 0},
    {"type": "command", "v": True, "seq": 1, "vx": 0.1, "vy": 0},
    {"type": "ping", "v": 1},
    {"type": "ping", "v": 1, "id": 3},
    {"type": "ping", "v": 1, "id": "a" * 64},
    {"type": "ping", "v": 1, "id": "a" * 65},
    {"type": "ping", "v": 1, "id": True},
    {"type": "ping", "v": 1, "id": 2**60},
    {"type": "ping", "v": 1, "id": {"x": 1}},
]


@pytest.mark.parametrize("raw", _MESSAGES, ids=lambda m: orjson.dumps(m).decode()[:60])
def test_the_fast_check_and_the_models_agree(raw: dict[str, Any]) -> None:
    text = orjson.dumps(raw)
    try:
        fast: Command | Ping | None = parse_client(text)
    except BadMessage as exc:
        fast = None
        err = exc.error
        assert err.message and (err.field is not None or err.code != "bad-message"), err
        if err.field is not None:
            # The error names the field, the value sent, and the rule.
            assert err.field in err.message and "expected" in err.message, err.message
    if raw.get("v") is True:
        assert fast is None  # the models take True for 1; the protocol does not
        return
    try:
        model: Command | Ping | None = protocol.validate_client(raw)
    except ValidationError:
        model = None
    assert (fast is None) == (model is None), (fast, model)
    if fast is not None:
        assert fast.model_dump() == model.model_dump()  # type: ignore[union-attr]


def test_a_refusal_names_the_field_the_value_and_the_rule() -> None:
    with pytest.raises(BadMessage) as info:
        parse_client(b'{"type":"command","v":1,"seq":"99999999999999999999999999","vx":0,"vy":0}')
    err = info.value.error
    assert err.field == "seq" and err.value == "99999999999999999999999999"
    assert "SEQ_LIMIT = 2^53" in err.message and "not a string" in err.message
    with pytest.raises(BadMessage) as info:
        parse_client(b'{"type":"command","v":1,"seq":1,"vx":"0.1","vy":0}')
    assert info.value.error.message == (
        'command.vx: expected a JSON number (m/s), not a string; got "0.1"'
    )


def test_the_builders_make_valid_messages() -> None:
    status = protocol.status("running", 1.5, "human", "start", True)
    assert isinstance(protocol.parse_server(protocol.encode(status)), protocol.Status)
    bare = protocol.status("paused", 2.0, "zero", "estop")
    assert "participant_connected" not in bare
    err = protocol.parse_server(protocol.error("bad-message", "why", "vx", "0.1"))
    assert isinstance(err, protocol.Error) and (err.field, err.value) == ("vx", "0.1")
    ping = parse_client('{"type": "ping", "v": 1, "id": "abc"}')
    assert isinstance(ping, Ping)
    pong = protocol.parse_server(protocol.pong(ping, 12.5))
    assert isinstance(pong, protocol.Pong) and (pong.id, pong.ts) == ("abc", 12.5)


def test_parsing_a_command_is_cheap() -> None:
    """O(1) and without a pydantic round trip: counted in calls, not timed."""
    text = b'{"type":"command","v":1,"seq":12,"vx":0.1,"vy":-0.05}'
    calls = 0
    real = protocol._client_adapter.validate_python

    def counting(*a: Any, **k: Any) -> Any:
        nonlocal calls
        calls += 1
        return real(*a, **k)

    protocol._client_adapter.validate_python = counting  # type: ignore[method-assign]
    try:
        for _ in range(100):
            parse_client(text)
    finally:
        protocol._client_adapter.validate_python = real  # type: ignore[method-assign]
    assert calls == 0


# -- every refusal: the field, the value sent and the rule, word for word --------------------

_SEQ_RULE = "0 <= seq < SEQ_LIMIT = 2^53"
_NOT_INT = f"an integer, {_SEQ_RULE}, not"
_PING_RULE = (
    "ping.id: expected null, a number (|id| < 2^53) or a string of at most "
    "PING_ID_LIMIT = 64 characters; got"
)
_SHAPE = "a command is {type, v, seq, vx, vy}"
_REFUSALS = [
    (
        b'{"type":"command","v":1,"seq":1,"vx":0,"vy":0,"w":[1]}',
        "w",
        [1],
        f"command: unknown field 'w'; {_SHAPE}",
    ),
    (b'{"type":"command","seq":1,"vx":0}', "vy", None, f"command: field 'vy' is missing; {_SHAPE}"),
    (
        b'{"type":"command","v":1,"vx":0,"vy":0}',
        "seq",
        None,
        f"command: field 'seq' is missing; {_SHAPE}",
    ),
    (
        b'{"type":"command","v":1,"seq":-1,"vx":0,"vy":0}',
        "seq",
        -1,
        f"command.seq: expected {_SEQ_RULE}; got -1",
    ),
    (
        b'{"type":"command","v":1,"seq":9007199254740992,"vx":0,"vy":0}',
        "seq",
        2**53,
        f"command.seq: expected {_SEQ_RULE}; got 9007199254740992",
    ),
    (
        b'{"type":"command","v":1,"seq":7.0,"vx":0,"vy":0}',
        "seq",
        7.0,
        f"command.seq: expected {_NOT_INT} a number; got 7.0",
    ),
    (
        b'{"type":"command","v":1,"seq":null,"vx":0,"vy":0}',
        "seq",
        None,
        f"command.seq: expected {_NOT_INT} null; got null",
    ),
    (
        b'{"type":"command","v":1,"seq":true,"vx":0,"vy":0}',
        "seq",
        True,
        f"command.seq: expected {_NOT_INT} a boolean; got true",
    ),
    (
        b'{"type":"command","v":1,"seq":[1],"vx":0,"vy":0}',
        "seq",
        [1],
        f"command.seq: expected {_NOT_INT} an array; got [1]",
    ),
    (
        b'{"type":"command","v":1,"seq":{},"vx":0,"vy":0}',
        "seq",
        {},
        f"command.seq: expected {_NOT_INT} an object; got {{}}",
    ),
    (
        b'{"type":"command","v":1,"seq":1,"vx":1000.5,"vy":0}',
        "vx",
        1000.5,
        "command.vx: expected within +-COMMAND_LIMIT = 1000 m/s; got 1000.5",
    ),
    (
        b'{"type":"command","v":1,"seq":1,"vx":0,"vy":-2000}',
        "vy",
        -2000,
        "command.vy: expected within +-COMMAND_LIMIT = 1000 m/s; got -2000",
    ),
    (
        b'{"type":"command","v":1,"seq":1,"vx":0,"vy":[0]}',
        "vy",
        [0],
        "command.vy: expected a JSON number (m/s), not an array; got [0]",
    ),
    (
        b'{"type":"ping","v":1,"id":3,"b":2,"a":1}',
        "a",
        1,
        "ping: unknown field 'a'; a ping is {type, v, id}",
    ),
    (b'{"type":"ping","v":1,"id":true}', "id", True, f"{_PING_RULE} true"),
    (
        b'{"type":"ping","v":1,"id":-9007199254740992}',
        "id",
        -(2**53),
        f"{_PING_RULE} -9007199254740992",
    ),
    (b'{"type":"ping","v":1,"id":9007199254740992}', "id", 2**53, f"{_PING_RULE} 9007199254740992"),
    (b'{"type":"ping","v":1,"id":1e16}', "id", 1e16, f"{_PING_RULE} 1e+16"),
    (
        b'{"type":"command","v":2,"seq":1,"vx":0,"vy":0}',
        "v",
        2,
        "expected protocol v = 1 (the one this server speaks), got v = 2",
    ),
    (
        b'{"type":"teleport","v":1}',
        "type",
        "teleport",
        "expected type 'command' or 'ping', got \"teleport\"",
    ),
    (b'{"v":1}', "type", None, "expected type 'command' or 'ping', got null"),
    (b"[1]", None, None, "expected a JSON object with 'type' and 'v', got an array"),
    (b"null", None, None, "expected a JSON object with 'type' and 'v', got null"),
    (b"true", None, None, "expected a JSON object with 'type' and 'v', got a boolean"),
    (b"3", None, None, "expected a JSON object with 'type' and 'v', got a number"),
    (b'"s"', None, None, "expected a JSON object with 'type' and 'v', got a string"),
]


@pytest.mark.parametrize(
    ("text", "field", "value", "message"), _REFUSALS, ids=lambda x: str(x)[:40]
)
def test_each_refusal_names_the_field_the_value_and_the_rule(
    text: bytes, field: str | None, value: Any, message: str
) -> None:
    with pytest.raises(BadMessage) as info:
        parse_client(text)
    err = info.value.error
    assert (err.field, err.value, err.message) == (field, value, message)
    assert str(info.value) == message
    # As sent to the client: the same error, valid against the model.
    sent = protocol.parse_server(protocol.encode(err))
    assert isinstance(sent, protocol.Error) and sent.value == value


def test_a_long_value_is_shown_cut_to_sixty_characters() -> None:
    # JSON text of 60 characters is shown whole; of 61, as its first 57 and "...".
    whole = "x" * 58
    with pytest.raises(BadMessage) as info:
        parse_client(orjson.dumps({"type": whole, "v": 1}))
    assert info.value.error.message.endswith(f'got "{whole}"')
    cut = "y" * 59
    with pytest.raises(BadMessage) as info:
        parse_client(orjson.dumps({"type": cut, "v": 1}))
    err = info.value.error
    assert err.message.endswith('got "' + "y" * 56 + "...") and err.value == cut


@pytest.mark.parametrize(
    "pid", [-(2**53) + 1, 2**53 - 1, -9007199254740992.0, 9007199254740992.0, 1.5, -0.5, ""]
)
def test_a_ping_id_within_the_bounds_is_echoed(pid: Any) -> None:
    ping = parse_client(orjson.dumps({"type": "ping", "v": 1, "id": pid}))
    assert isinstance(ping, Ping) and ping.id == pid and type(ping.id) is type(pid)
    assert protocol.validate_client({"type": "ping", "v": 1, "id": pid}).model_dump() == (
        ping.model_dump()
    )
    pong = orjson.loads(protocol.pong(ping, 3.0))
    assert pong == {"type": "pong", "v": 1, "ts": 3.0, "id": pid}


def test_the_client_builders_send_what_the_server_parses() -> None:
    text = protocol.command(7, (0.25, -0.5))
    assert orjson.loads(text) == {"type": "command", "v": 1, "seq": 7, "vx": 0.25, "vy": -0.5}
    cmd = parse_client(text)
    assert isinstance(cmd, Command) and (cmd.seq, cmd.vx, cmd.vy, cmd.v) == (7, 0.25, -0.5, 1)
    assert orjson.loads(protocol.ping()) == {"type": "ping", "v": 1}
    assert orjson.loads(protocol.ping("a")) == {"type": "ping", "v": 1, "id": "a"}
    assert orjson.loads(protocol.ping(0)) == {"type": "ping", "v": 1, "id": 0}
    ping = parse_client(protocol.ping(5))
    assert isinstance(ping, Ping) and ping.id == 5
    assert orjson.loads(protocol.pong(parse_client(protocol.ping()), 1.0)) == {  # type: ignore[arg-type]
        "type": "pong",
        "v": 1,
        "ts": 1.0,
    }


def test_a_hello_leaves_out_what_is_not_shown_and_validates() -> None:
    fields: dict[str, Any] = {
        "role": "participant",
        "trial": "t1",
        "state": "created",
        "t": 0.0,
        "dt": 0.01,
        "rate": 30.0,
        "field": {"width": 4.0, "height": 3.0},
        "display": {"z": True},
        "vmax": 1.0,
        "deadman": 0.5,
        "command_rate": 60.0,
        "heartbeat": 1.0,
        "drag_gain": 2.0,
        "control": "human",
    }
    msg = protocol.hello(**fields, reference=None, trail=[(0.0, 1.0)])
    assert msg == {"type": "hello", "v": 1, **fields, "trail": [(0.0, 1.0)]}
    hello = protocol.parse_server(protocol.encode(msg))
    assert isinstance(hello, protocol.Hello) and hello.reference is None
    assert hello.trail == [(0.0, 1.0)]


def test_an_encoded_model_leaves_out_its_empty_fields() -> None:
    status = protocol.Status(state="running", t=1.0, control="human")
    assert orjson.loads(protocol.encode(status)) == {
        "v": 1,
        "type": "status",
        "state": "running",
        "t": 1.0,
        "control": "human",
    }
    connected = protocol.parse_server(
        protocol.encode(protocol.status("paused", 2.0, "zero", "x", False))
    )
    assert isinstance(connected, protocol.Status) and connected.participant_connected is False
    connected = protocol.parse_server(
        protocol.encode(protocol.status("paused", 2.0, "zero", "x", True))
    )
    assert isinstance(connected, protocol.Status) and connected.participant_connected is True


def test_an_error_value_json_cannot_hold_is_sent_as_its_repr() -> None:
    sent = orjson.loads(protocol.error("bad-message", "why", "vx", {1, 2}))
    assert sent == {
        "type": "error",
        "v": 1,
        "code": "bad-message",
        "message": "why",
        "field": "vx",
        "value": "{1, 2}",
    }
    assert orjson.loads(protocol.error("busy", "why")) == {
        "type": "error",
        "v": 1,
        "code": "busy",
        "message": "why",
    }


def test_a_moving_reference_is_announced_in_hello_and_carried_by_frames() -> None:
    hello = protocol.parse_server(
        orjson.dumps(
            {
                **protocol.hello(
                    role="participant", trial="t1", state="running", t=3.0, dt=0.01,
                    rate=60.0, field={"width": 3.5, "height": 2.5}, display={"reference": True},
                    vmax=0.2, deadman=0.25, command_rate=100.0, drag_gain=1.0,
                    control="human", reference=[1.0, 2.0], reference_moves=True,
                    tolerance=0.05,
                )
            }
        )
    )  # fmt: skip
    assert isinstance(hello, protocol.Hello)
    assert hello.reference == (1.0, 2.0) and hello.reference_moves is True
    frame = protocol.parse_server(
        '{"type": "frame", "v": 1, "t": 0.5, "k": 50, "ts": 1.0, "u": [0, 0], "seq": -1,'
        ' "qr": [1.5, 0.25]}'
    )
    assert isinstance(frame, protocol.Frame) and frame.qr == (1.5, 0.25)
    # A q_r is a point: two numbers, nothing else.
    for bad in ("[1.5]", "[1.5, 0.25, 0]", '"here"'):
        with pytest.raises(ValidationError, match="qr"):
            protocol.parse_server(
                '{"type": "frame", "v": 1, "t": 0.5, "k": 50, "ts": 1.0, "u": [0, 0],'
                f' "seq": -1, "qr": {bad}}}'
            )
    # Absent, as in every frame of a reference that does not move.
    still = protocol.parse_server(
        '{"type": "frame", "v": 1, "t": 0.5, "k": 50, "ts": 1.0, "u": [0, 0], "seq": -1}'
    )
    assert isinstance(still, protocol.Frame) and still.qr is None
