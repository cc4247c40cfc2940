"""``/ws/trials/{id}?role=ROLE&token=TOKEN``: a trial's websocket.

The connection is accepted first, so that a refusal can say why: an ``error`` message, then a
close with code 1008 (policy violation). Otherwise the client gets ``hello``, the newest
frame at once, then frames at the display rate and a ``status`` on every change. A
participant sends ``command`` messages; anyone may ``ping``. A bad message gets an ``error``
and the connection stays open.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from fastapi import APIRouter, WebSocket

from server.api.auth import websocket_refusal
from server.api.deps import get_server
from server.broadcast import Client, Close
from server.protocol import BadMessage, Command, Error, Ping, Pong, encode, parse_client
from server.trial import LiveTrial

router = APIRouter()


async def _refuse(ws: WebSocket, code: str, message: str) -> None:
    await ws.send_text(encode(Error(code=code, message=message)))
    # A close reason is at most 123 bytes; the error message above carries the whole text.
    await ws.close(code=1008, reason=message.encode()[:123].decode(errors="ignore"))


@router.websocket("/ws/trials/{trial}")
async def trial_stream(
    ws: WebSocket, trial: str, role: str = "participant", token: str | None = None
) -> None:
    """The websocket of one trial (see the module docstring and ``server.protocol``)."""
    server = get_server(ws)
    await ws.accept()
    rec = server.recorder.trial(trial)
    if rec is None:
        await _refuse(ws, "not-found", f"no trial with id {trial!r}")
        return
    why = websocket_refusal(server, rec, role, token)
    if why is not None:
        await _refuse(ws, "forbidden", why)
        return
    live = server.trials.live(trial)
    if live is None or live.state in ("finished", "interrupted"):
        state = rec.state if live is None else live.state
        await _refuse(
            ws,
            "not-found",
            f"trial {trial} is {state}: nothing to stream; its data is at "
            f"/api/trials/{trial}/samples.csv",
        )
        return
    if role == "participant":
        if live.model_spec:
            await _refuse(
                ws, "model-driven", f"trial {trial} is driven by operator model {live.model_spec!r}"
            )
            return
        if live.participant is not None:
            await _refuse(ws, "busy", f"trial {trial} already has a participant connected")
            return

    # role is checked above; live.handoff lets a due tick go first before each send.
    client = Client(role, ws.send_text, _closer(ws), live.handoff)  # type: ignore[arg-type]
    client.send(encode(live.hello(role)))
    live.broadcaster.add(client)
    if role == "participant":
        live.join(client)
    pump = asyncio.create_task(client.pump(), name=f"ws-{trial}-{role}")
    try:
        await _receive(ws, client, live, role)
    finally:
        live.broadcaster.discard(client)
        if role == "participant":
            live.leave(client)
        pump.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await pump


def _closer(ws: WebSocket) -> Close:
    async def close(code: int, reason: str) -> None:
        await ws.close(code=code, reason=reason)

    return close


async def _receive(ws: WebSocket, client: Client, live: LiveTrial, role: str) -> None:
    while True:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return
        data = msg.get("text")
        if data is None:
            data = msg.get("bytes") or b""
        try:
            parsed = parse_client(data)
        except BadMessage as exc:
            client.send(encode(exc.error))
            continue
        if isinstance(parsed, Ping):
            client.send(encode(Pong(id=parsed.id, ts=time.time())))
        elif isinstance(parsed, Command):
            if role != "participant":
                why = f"role {role} is read-only: only the participant sends commands"
                client.send(encode(Error(code="read-only", message=why)))
                continue
            status, _ = live.command(parsed)
            if status == "rate-limited" and live.rate_warning_due():
                client.send(
                    encode(
                        Error(
                            code="rate-limit",
                            field="seq",
                            value=parsed.seq,
                            message=f"at most {live.display.command_rate:g} commands/s "
                            "are accepted; the excess is dropped",
                        )
                    )
                )
