"""``hrn operate``'s websocket client (server/client.py) against a websockets server of the
test's own on 127.0.0.1: what it does when the trial ends between a frame and its answer."""

from __future__ import annotations

import asyncio

import orjson
from websockets.asyncio.server import ServerConnection, serve

from server import client

HELLO = {
    "type": "hello",
    "trial": "t1",
    "state": "running",
    "role": "participant",
    "reference": [1.0, 1.0],
    "heartbeat": 1.0,
    "rate": 100.0,
    "vmax": 0.2,
}


async def _run_against(handler: object) -> client.Report:
    async with serve(handler, "127.0.0.1", 0) as server:  # type: ignore[arg-type]
        port = next(iter(server.sockets)).getsockname()[1]
        return await asyncio.wait_for(
            client.operate(f"http://127.0.0.1:{port}/?trial=t1&token=x", "proportional"), 10
        )


def test_a_trial_that_ends_right_after_its_last_frame_ends_the_run_without_an_error() -> None:
    # The server sends its last frame and closes at once (the trial finished): the client's
    # answer to that frame meets a closed socket. That is the trial's end, not a crash
    # (it used to raise ConnectionClosedOK out of hrn operate, a session walk left mid-way).
    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps(HELLO).decode())
        frame = {"type": "frame", "t": 0.01, "seq": -1, "z": [0.0, 0.0]}
        await ws.send(orjson.dumps(frame).decode())
        await ws.close(1000, "trial finished")

    report = asyncio.run(_run_against(handler))
    assert report.trial == "t1" and report.frames == 1
    assert report.commands == 0  # the one answer could not go out, and is not counted


def test_what_arrived_before_the_close_is_still_read() -> None:
    # The last frame, the status that the trial finished and the close arrive together: the
    # run ends with the state the status gave, whether or not the answer to the frame went out.
    async def handler(ws: ServerConnection) -> None:
        await ws.send(orjson.dumps(HELLO).decode())
        await ws.send(
            orjson.dumps({"type": "frame", "t": 0.5, "seq": -1, "z": [0.2, 0.1]}).decode()
        )
        status = {"type": "status", "state": "finished", "t": 0.5, "reason": "duration"}
        await ws.send(orjson.dumps(status).decode())
        await ws.close(1000, "trial finished")

    report = asyncio.run(_run_against(handler))
    assert (report.state, report.frames, report.z, report.t) == ("finished", 1, (0.2, 0.1), 0.5)
