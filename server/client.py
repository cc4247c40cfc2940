"""A scripted operator over the websocket: ``hrn operate URL --operator MODEL``.

It joins a trial exactly as the participant page does (the participant link, role
participant), sees what a participant sees (z and q_r), and answers every frame with a command
from an operator model (``server.operator``) evaluated on that frame's z. It measures two
latencies: the *round trip* from sending command ``seq`` to receiving the first frame that
applied it (frames echo the seq of the command applied), and the websocket *ping* time.

It keeps the server's heartbeat (``heartbeat`` in ``hello``): when it has sent nothing for a
quarter of it (a created or paused trial sends no frames to answer), it sends a ``ping``. A
process that stops (SIGSTOP) stops pinging, and the server treats it as gone.

URL is the ``participant_url`` a trial was created with (``http://HOST:PORT/?trial=ID&
token=T``) or the websocket URL itself (``ws://HOST:PORT/ws/trials/ID?role=participant&
token=T``). A study session's link (``http://HOST:PORT/?session=ID&token=T``) is walked
step by step (:func:`walk`): consent (marked scripted), instructions, each trial driven
through :func:`operate` after posting "ready" once connected, each questionnaire answered
(``--answers``, else every item's midpoint), until the ``done`` step.
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import IO, Any
from urllib.parse import parse_qs, urlencode, urlsplit, urlunsplit

import numpy as np
import orjson
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from server import protocol
from server.operator import OperatorModel, model_of, parse_spec
from server.protocol import HEARTBEAT
from server.scenario import Operator, Problem, ScenarioError

#: Seconds between pings measured for the report (more are sent to keep the heartbeat).
PING_EVERY = 1.0
#: A ping goes out when nothing was sent for this fraction of the server's heartbeat.
IDLE_FRACTION = 0.25


class OperateError(RuntimeError):
    """The server refused the connection or the trial cannot be operated."""


@dataclass
class Report:
    """What an ``operate`` session saw. Latencies in seconds."""

    trial: str = ""
    state: str = ""
    t: float = 0.0
    z: tuple[float, float] | None = None
    reference: tuple[float, float] | None = None
    frames: int = 0
    commands: int = 0
    round_trips: list[float] = field(default_factory=list)
    pings: list[float] = field(default_factory=list)
    errors: list[dict[str, Any]] = field(default_factory=list)

    @staticmethod
    def _pct(values: list[float], p: float) -> float | None:
        return float(np.percentile(values, p)) if values else None

    def as_dict(self) -> dict[str, Any]:
        return {
            "trial": self.trial,
            "state": self.state,
            "t": self.t,
            "z": list(self.z) if self.z else None,
            "distance": (math.dist(self.z, self.reference) if self.z and self.reference else None),
            "frames": self.frames,
            "commands": self.commands,
            "round_trip_p50": self._pct(self.round_trips, 50),
            "round_trip_p99": self._pct(self.round_trips, 99),
            "ping_p50": self._pct(self.pings, 50),
            "ping_p99": self._pct(self.pings, 99),
            "errors": self.errors,
        }

    def text(self) -> str:
        d = self.as_dict()
        where = (
            f"z = ({self.z[0]:.3f}, {self.z[1]:.3f}), {d['distance']:.3f} m from q_r"
            if self.z and d["distance"] is not None
            else "z unknown"
        )
        return (
            f"trial {self.trial}: {self.state} at t = {self.t:.2f} s; {where}\n"
            f"  {self.frames} frames, {self.commands} commands\n"
            f"  command-to-frame round trip p50 {_ms(d['round_trip_p50'])}, "
            f"p99 {_ms(d['round_trip_p99'])} ({len(self.round_trips)} commands)\n"
            f"  websocket ping p50 {_ms(d['ping_p50'])}, p99 {_ms(d['ping_p99'])}"
        )


def _ms(v: float | None) -> str:
    return "n/a" if v is None else f"{1e3 * v:.1f} ms"


def websocket_url(url: str) -> str:
    """The trial websocket URL of a participant link (or the websocket URL unchanged)."""
    parts = urlsplit(url)
    if parts.scheme in ("ws", "wss"):
        return url
    if parts.scheme not in ("http", "https"):
        raise OperateError(
            f"expected an http(s):// participant link or a ws(s):// URL, got {url!r}"
        )
    query = parse_qs(parts.query)
    trial, token = query.get("trial", [""])[0], query.get("token", [""])[0]
    if not trial or not token:
        raise OperateError(
            f"the link must carry ?trial=ID&token=T (the participant_url of a trial), got {url!r}"
        )
    scheme = "wss" if parts.scheme == "https" else "ws"
    q = urlencode({"role": "participant", "token": token})
    return urlunsplit((scheme, parts.netloc, f"/ws/trials/{trial}", q, ""))


def model_from_hello(spec: str, hello: dict[str, Any]) -> OperatorModel:
    """An operator model as a participant could build it: from what ``hello`` shows (q_r,
    the speed limit) and a spec such as ``proportional:gain=0.5``. It is evaluated once per
    frame, so its own time step is the frame period."""
    fields = parse_spec(spec)
    try:
        op = Operator.model_validate(fields)
    except Exception as exc:
        raise ScenarioError(
            "--operator", [Problem("--operator", spec, f"not a valid operator model: {exc}")]
        ) from None
    ref: list[float] | None = hello.get("reference")
    if op.model in ("proportional", "precision", "waypoints") and ref is None:
        raise OperateError("this trial does not show q_r to participants: a model cannot aim")
    if op.model == "replay" and not op.file:
        raise OperateError("replay needs a file: replay:file=out/samples.csv")
    dt = 1.0 / float(hello["rate"])
    vmax = op.vmax if "vmax" in fields else float(hello["vmax"])  # default: the trial's limit
    if op.model == "waypoints":  # as it always was here: targets on reach, no scripts
        op = op.model_copy(update={"times": None, "velocities": []})
    return model_of(op, dt, vmax, seed=0)


async def _send(ws: ClientConnection, text: str) -> bool:
    """Send ``text``; False when the server has closed the socket (a trial that ended
    between its last frame and our answer to it)."""
    try:
        await ws.send(text)
    except ConnectionClosed:
        return False
    return True


async def operate(
    url: str,
    spec: str = "proportional",
    duration: float | None = None,
    log: IO[str] | None = None,
    ready: Callable[[], Awaitable[None]] | None = None,
) -> Report:
    """Drive a trial with an operator model until it ends (or ``duration`` s of wall time
    have passed); return what was seen. ``ready`` is awaited once the trial's ``hello``
    arrived while it is ``created`` (a session's "I'm ready": the participant is connected
    by then)."""
    report = Report()
    start = time.monotonic()
    async with connect(websocket_url(url), compression=None, open_timeout=10, max_size=2**24) as ws:
        first = orjson.loads(await ws.recv())
        if first.get("type") == "error":
            raise OperateError(f"refused: {first.get('message')}")
        if first.get("type") != "hello":
            raise OperateError(f"expected a hello message first, got {first.get('type')!r}")
        hello = first
        report.trial, report.state = hello["trial"], hello["state"]
        ref = hello.get("reference")
        report.reference = (float(ref[0]), float(ref[1])) if ref else None
        model = model_from_hello(spec, hello)
        if ready is not None and report.state == "created":
            await ready()
        elif log is not None and report.state == "created":
            print(
                f"trial {report.trial} is created: waiting for the experimenter to start it",
                file=log,
            )
        seq = 0
        pending: dict[int, float] = {}
        pings: dict[int, float] = {}
        idle = IDLE_FRACTION * float(hello.get("heartbeat", HEARTBEAT))
        next_ping = time.monotonic()
        last_sent = time.monotonic()
        measured = 0
        closed = False  # the server closed the socket: read what is left, send nothing
        while True:
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if not closed and (now >= next_ping or now - last_sent >= idle):
                pid: int | None = None
                if now >= next_ping:  # a measured one
                    pid = measured
                    pings[measured] = time.perf_counter()
                    measured += 1
                    next_ping += PING_EVERY
                closed = not await _send(ws, protocol.ping(pid))
                last_sent = now
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=idle)
            except TimeoutError:
                continue
            except ConnectionClosed:
                break
            now = time.perf_counter()
            msg = orjson.loads(raw)
            kind = msg.get("type")
            if kind == "frame":
                report.frames += 1
                report.t = msg["t"]
                echo = int(msg["seq"])
                for s in [s for s in pending if s <= echo]:
                    report.round_trips.append(now - pending.pop(s))
                z = msg.get("z")
                if z is None:
                    raise OperateError("this trial does not show z to participants")
                report.z = (float(z[0]), float(z[1]))
                if report.state != "running" or closed:
                    continue
                # q_r(t) as the frame shows it, else the trial's (fixed) reference; the
                # models that aim refused to start without one, the others ignore it.
                qr = msg.get("qr") or ref or (0.0, 0.0)
                u_h = model.command(
                    msg["t"], np.array(z, dtype=np.float64), np.array(qr, dtype=np.float64)
                )
                if not await _send(ws, protocol.command(seq, u_h)):
                    closed = True  # read on: what arrived before the close says how it ended
                    continue
                pending[seq] = time.perf_counter()
                last_sent = time.monotonic()
                seq += 1
                report.commands += 1
            elif kind == "status":
                report.state = msg["state"]
                report.t = msg["t"]
                if log is not None:
                    print(f"t = {msg['t']:.2f} s: {msg['state']} ({msg.get('reason')})", file=log)
                if report.state in ("finished", "interrupted"):
                    break
            elif kind == "pong":
                sent = pings.pop(msg.get("id"), None)
                if sent is not None:
                    report.pings.append(now - sent)
            elif kind == "error":
                report.errors.append(msg)
                if log is not None:
                    print(f"server: {msg.get('message')}", file=log)
    return report


def main(
    url: str,
    spec: str | None,
    duration: float | None,
    as_json: bool,
    answers: str | None = None,
) -> int:
    """``hrn operate``: run, print the report; 1 if refused. A session link (``?session=``)
    walks the whole session (``server.walk``), a trial link drives that trial."""
    if "session=" in urlsplit(url).query:
        return walk_main(url, spec, duration, answers)
    if answers is not None:
        print("error: --answers is for a session link (?session=ID&token=T)", file=sys.stderr)
        return 2
    try:
        report = asyncio.run(operate(url, spec or "proportional", duration, log=sys.stderr))
    except OperateError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: cannot connect to {url}: {exc}", file=sys.stderr)
        return 1
    if as_json:
        print(orjson.dumps(report.as_dict(), option=orjson.OPT_INDENT_2).decode())
    else:
        print(report.text())
    return 0


# -- a whole study session: hrn operate SESSION_URL ---------------------------------------------

#: Seconds a walk keeps asking a server that does not answer (a restart) before giving up.
RECONNECT_SECONDS = 30.0


def session_link(url: str) -> tuple[str, str, str]:
    """``(base, session, token)`` of a session link ``http(s)://HOST/?session=ID&token=T``."""
    parts = urlsplit(url)
    query = parse_qs(parts.query)
    session, token = query.get("session", [""])[0], query.get("token", [""])[0]
    if parts.scheme not in ("http", "https") or not session or not token:
        raise OperateError(
            "expected a session link http(s)://HOST/?session=ID&token=T (the session_url "
            f"of an enrolment), got {url!r}"
        )
    base = urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/"), "", ""))
    return base, session, token


def read_answers(given: str | None) -> dict[str, Any]:
    """``--answers``: a JSON object, given inline or as the name of a file holding one."""
    if given is None:
        return {}
    text = given
    if not given.lstrip().startswith("{"):
        try:
            with open(given, encoding="utf-8") as f:
                text = f.read()
        except OSError as exc:
            raise OperateError(
                f"--answers: expected a JSON object or a file holding one, got {given!r} "
                f"({exc.strerror})"
            ) from None
    try:
        value = orjson.loads(text)
    except orjson.JSONDecodeError as exc:
        raise OperateError(f"--answers: not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise OperateError(
            f"--answers: expected a JSON object from item name to value, got {type(value).__name__}"
        )
    return value


def answers_for(items: list[dict[str, Any]], given: dict[str, Any]) -> dict[str, Any]:
    """The answers a scripted participant gives a questionnaire: ``given``'s for its items,
    every other item at its midpoint."""
    from server.questionnaires import midpoint_answers

    out = midpoint_answers(items)
    out.update({k: v for k, v in given.items() if k in out})
    return out


class _Http:
    """The session's REST calls, with its token; a server restarting is waited for."""

    def __init__(self, base: str, session: str, token: str) -> None:
        import httpx

        self.session = session
        self.http = httpx.AsyncClient(
            base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )

    async def call(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        import httpx

        end = time.monotonic() + RECONNECT_SECONDS
        while True:
            try:
                r = await self.http.request(method, path, json=body)
                break
            except httpx.TransportError as exc:
                if time.monotonic() > end:
                    raise OperateError(
                        f"{method} {path}: the server does not answer: {exc}"
                    ) from None
                await asyncio.sleep(0.5)
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text
            raise OperateError(f"{method} {path}: {r.status_code}: {detail}")
        out: dict[str, Any] = r.json()
        return out

    async def get(self) -> dict[str, Any]:
        return await self.call("GET", f"/api/sessions/{self.session}")

    async def post(self, index: int, body: dict[str, Any]) -> dict[str, Any]:
        return await self.call("POST", f"/api/sessions/{self.session}/steps/{index}", body)


async def walk(
    url: str,
    spec: str | None = None,
    answers: dict[str, Any] | None = None,
    duration: float | None = None,
    out: IO[str] | None = None,
    log: IO[str] | None = None,
) -> dict[str, Any]:
    """Walk a study session as its participant would, to its end; one JSON line per step
    on ``out``. Returns the session as the server shows it at the end."""
    base, session, token = session_link(url)
    given = answers or {}
    start = time.monotonic()
    client = _Http(base, session, token)
    ws_base = base.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
    try:
        view = await client.get()
        while view["state"] == "active":
            step = view["current"]
            index, kind = step["index"], step["kind"]
            line: dict[str, Any] = {"step": index, "kind": kind}
            if duration is not None and time.monotonic() - start > duration:
                raise OperateError(f"gave up after {duration} s at step {index} ({kind})")
            if kind == "consent":
                view = await client.post(index, {"accept": True, "scripted": True})
            elif kind == "instructions":
                view = await client.post(index, {})
            elif kind == "questionnaire":
                sent = answers_for(step["data"]["items"], given)
                view = await client.post(index, {"answers": sent})
                line["answers"] = sent
            elif kind in ("practice", "trial") and step["state"] == "interrupted":
                view = await client.post(index, {"repeat": True})
                line["repeat"] = step["trial"]
            elif kind in ("practice", "trial"):
                model = spec or step.get("operator")
                if not model:
                    raise OperateError(
                        f"step {index} ({kind}, condition {step.get('condition')!r}): no "
                        "operator model: give --operator, or an operator to the study's "
                        "condition"
                    )
                ws = f"{ws_base}{step['websocket']}?" + urlencode(
                    {"role": "participant", "token": step["participant_token"]}
                )

                async def ready(i: int = index) -> None:
                    await client.post(i, {"ready": True})

                left = None if duration is None else duration - (time.monotonic() - start)
                report = await operate(ws, model, left, log=log, ready=ready)
                line.update(condition=step.get("condition"), operator=model, **report.as_dict())
                view = await client.get()
            else:
                raise OperateError(f"step {index}: a {kind} step while the session is active")
            if out is not None:
                print(orjson.dumps(line).decode(), file=out, flush=True)
        if out is not None:
            end = {"session": session, "state": view["state"], "progress": view["progress"]}
            print(orjson.dumps(end).decode(), file=out, flush=True)
        return view
    finally:
        await client.http.aclose()


def walk_main(url: str, spec: str | None, duration: float | None, answers: str | None) -> int:
    """``hrn operate SESSION_URL``: walk the session; 1 if refused or not finished."""
    try:
        view = asyncio.run(
            walk(url, spec, read_answers(answers), duration, out=sys.stdout, log=sys.stderr)
        )
    except OperateError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: cannot connect to {url}: {exc}", file=sys.stderr)
        return 1
    return 0 if view["state"] == "finished" else 1
