"""ReadAhead: uvicorn's sans-I/O websocket protocol, pausing reads at READ_AHEAD queued
messages instead of one (server.api.readahead)."""

from __future__ import annotations

import asyncio
from typing import Any

from server.api.readahead import READ_AHEAD, ReadAhead


class _Transport:
    """What the protocol calls on its transport: pauses and resumes, counted."""

    def __init__(self) -> None:
        self.paused = 0
        self.resumed = 0

    def pause_reading(self) -> None:
        self.paused += 1

    def resume_reading(self) -> None:
        self.resumed += 1


def _protocol() -> tuple[ReadAhead, _Transport]:
    # Only the fields send_receive_event_to_app and receive use (a whole protocol needs a
    # server and a handshake; these two methods are the rule).
    proto: Any = ReadAhead.__new__(ReadAhead)
    transport = _Transport()
    proto.transport = transport
    proto.queue = asyncio.Queue()
    proto.read_paused = False
    proto.close_sent = False
    proto.frames = []
    proto.curr_msg_data_type = "text"
    return proto, transport


def _arrive(proto: Any, text: str) -> None:
    proto.frames = [text.encode()]
    proto.curr_msg_data_type = "text"
    proto.send_receive_event_to_app()


def test_read_ahead_is_two() -> None:
    assert READ_AHEAD == 2  # the docs' numbers were measured with this


def test_one_message_queued_does_not_pause_reading() -> None:
    proto, transport = _protocol()
    _arrive(proto, "a")
    assert transport.paused == 0 and proto.read_paused is False
    assert proto.queue.get_nowait() == {"type": "websocket.receive", "text": "a"}


def test_the_second_message_queued_pauses_reading_once() -> None:
    proto, transport = _protocol()
    _arrive(proto, "a")
    _arrive(proto, "b")
    assert transport.paused == 1 and proto.read_paused is True
    _arrive(proto, "c")  # already paused: not paused again
    assert transport.paused == 1 and proto.queue.qsize() == 3


def test_reading_resumes_once_the_app_has_taken_everything() -> None:
    async def main() -> tuple[list[Any], int, int]:
        proto: Any
        proto, transport = _protocol()
        _arrive(proto, "a")
        _arrive(proto, "b")
        got = [(await proto.receive())["text"]]
        resumed_after_one = transport.resumed
        got.append((await proto.receive())["text"])
        return got, resumed_after_one, transport.resumed

    got, after_one, after_two = asyncio.run(main())
    assert got == ["a", "b"]
    assert (after_one, after_two) == (0, 1)


def test_an_unpaused_read_is_not_resumed() -> None:
    async def main() -> int:
        proto, transport = _protocol()
        _arrive(proto, "a")
        await proto.receive()
        return transport.resumed

    assert asyncio.run(main()) == 0


def test_bytes_pass_through_unchanged() -> None:
    proto, transport = _protocol()
    proto.frames = [b"\x00\x01"]
    proto.curr_msg_data_type = "bytes"
    proto.send_receive_event_to_app()
    assert proto.queue.get_nowait() == {"type": "websocket.receive", "bytes": b"\x00\x01"}
    assert transport.paused == 0
