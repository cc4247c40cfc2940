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
token=T``).
"""

from __future__ import annotations

import asyncio
import math
import sys
import time
from dataclasses import dataclass, field
from typing import IO, Any
from urllib.parse import parse_qs, urlencode, urlsplit, urlunsplit

import numpy as np
import orjson
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from server import protocol
from server.operator import Idle, OperatorModel, Proportional, Replay, Waypoints, parse_spec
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
    if op.model in ("proportional", "waypoints") and ref is None:
        raise OperateError("this trial does not show q_r to participants: a model cannot aim")
    dt = 1.0 / float(hello["rate"])
    vmax = op.vmax if "vmax" in fields else float(hello["vmax"])  # default: the trial's limit
    kw: dict[str, Any] = dict(
        gain=op.gain,
        vmax=vmax,
        dt=dt,
        reaction_delay=op.reaction_delay,
        lag=op.lag,
        noise=op.noise,
        seed=0,
    )
    if op.model == "proportional" and ref is not None:
        return Proportional(ref, **kw)
    if op.model == "waypoints" and ref is not None:
        return Waypoints(ref, op.points, op.reach, **kw)
    if op.model == "replay":
        if not op.file:
            raise OperateError("replay needs a file: replay:file=out/samples.csv")
        return Replay(op.file)
    return Idle()


async def operate(
    url: str,
    spec: str = "proportional",
    duration: float | None = None,
    log: IO[str] | None = None,
) -> Report:
    """Drive a trial with an operator model until it ends (or ``duration`` s of wall time
    have passed); return what was seen."""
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
        if log is not None and report.state == "created":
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
        while True:
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if now >= next_ping or now - last_sent >= idle:
                pid: int | None = None
                if now >= next_ping:  # a measured one
                    pid = measured
                    pings[measured] = time.perf_counter()
                    measured += 1
                    next_ping += PING_EVERY
                await ws.send(protocol.ping(pid))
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
                if report.state != "running":
                    continue
                u_h = model.command(msg["t"], np.array(z, dtype=np.float64))
                await ws.send(protocol.command(seq, u_h))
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


def main(url: str, spec: str, duration: float | None, as_json: bool) -> int:
    """``hrn operate``: run, print the report; 1 if refused."""
    try:
        report = asyncio.run(operate(url, spec, duration, log=sys.stderr))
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
