"""``rosbridge``: ROS 1 and ROS 2 robots through the rosbridge v2 JSON protocol, no ROS here.

On each connection the driver advertises one ``geometry_msgs/Twist`` topic per robot
(``cmd_topic``, default ``/robot{i}/cmd_vel``), subscribes to one ``geometry_msgs/PoseStamped``
topic per robot (``pose_topic``, e.g. what ``vrpn_mocap`` publishes) and publishes a zero
Twist to every robot; then it publishes each new command (and the latest one again every
``keepalive`` seconds) and caches every pose that arrives. On close it publishes zero,
unsubscribes and unadvertises. A lost connection is retried with exponential backoff.

The messages (rosbridge v2, https://github.com/RobotWebTools/rosbridge_suite,
ROSBRIDGE_PROTOCOL.md)::

    {"op": "advertise", "id": "hrn-adv-1", "topic": "/robot1/cmd_vel",
     "type": "geometry_msgs/Twist"}
    {"op": "subscribe", "id": "hrn-sub-1", "topic": "/robot1/pose",
     "type": "geometry_msgs/PoseStamped", "queue_length": 1}
    {"op": "publish", "topic": "/robot1/cmd_vel",
     "msg": {"linear": {"x": vx, "y": vy, "z": 0}, "angular": {"x": 0, "y": 0, "z": 0}}}
    {"op": "publish", "topic": "/robot1/pose", "msg": {"header": {...},
     "pose": {"position": {"x": .., "y": .., "z": ..}, "orientation": {"x", "y", "z", "w"}}}}
    {"op": "unsubscribe", "id": "hrn-sub-1", "topic": "/robot1/pose"}
    {"op": "unadvertise", "id": "hrn-adv-1", "topic": "/robot1/cmd_vel"}

Frames: with ``cmd_frame = "body"`` (the ROS convention for cmd_vel on a holonomic base) the
world-frame velocity is rotated by minus the measured heading (the pose's yaw), so that the
robot moves in the world direction the controller wants whatever way it faces.

Threads: the websocket lives on an asyncio event loop in the driver's own thread, so the
caller's tick (on the server's event loop, or any thread) only drops the command into a slot
and wakes that loop with ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from typing import Any, ClassVar

import numpy as np
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import InvalidHandshake, InvalidURI, WebSocketException

from server.drivers.base import Backoff, Driver, DriverError
from server.plant import FloatArray

TWIST = "geometry_msgs/Twist"
POSE_STAMPED = "geometry_msgs/PoseStamped"
#: How long one connection attempt may take (s).
CONNECT_TIMEOUT = 2.0
#: How long closing the websocket may take (s).
CLOSE_TIMEOUT = 0.5
#: Largest message accepted from rosbridge (bytes).
MAX_MESSAGE = 2**22


def twist(vx: float, vy: float, wz: float = 0.0) -> dict[str, Any]:
    """A ``geometry_msgs/Twist`` message: linear (m/s), angular z (rad/s)."""
    return {
        "linear": {"x": vx, "y": vy, "z": 0.0},
        "angular": {"x": 0.0, "y": 0.0, "z": wz},
    }


def yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    """Heading about z (rad, in (-pi, pi]) of a unit quaternion (x, y, z, w)."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def parse_pose(msg: Any) -> tuple[float, float, float]:
    """(x, y, heading) in m, m, rad from a ``geometry_msgs/PoseStamped`` (or ``Pose``)
    message; ValueError saying what arrived if it is not one."""
    try:
        pose = msg.get("pose", msg)
        p, q = pose["position"], pose["orientation"]
        x, y = float(p["x"]), float(p["y"])
        heading = yaw(float(q["x"]), float(q["y"]), float(q["z"]), float(q["w"]))
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(
            "expected a geometry_msgs/PoseStamped: {'pose': {'position': {x, y, z}, "
            f"'orientation': {{x, y, z, w}}}}, got {str(msg)[:200]} ({exc!r})"
        ) from None
    return x, y, heading


class RosbridgeDriver(Driver):
    """Velocity commands to, and poses from, robots behind a rosbridge websocket server.

    Parameters
    ----------
    count : int
        Number of robots n; robot i uses the topics with ``{i}`` replaced by i (1-based).
    url : str
        ``ws://host:port`` of rosbridge_server (default port 9090).
    cmd_topic : str
        Twist topic template.
    pose_topic : str or None
        PoseStamped topic template; None subscribes to nothing (mirror mode, world frame).
    cmd_frame : {"body", "world"}
        Frame of the published Twist.
    **limits
        The :class:`Driver` parameters (max_speed, max_accel, pose_timeout, ...).
    """

    kind: ClassVar[str] = "rosbridge"

    def __init__(
        self,
        count: int,
        url: str = "ws://127.0.0.1:9090",
        cmd_topic: str = "/robot{i}/cmd_vel",
        pose_topic: str | None = "/robot{i}/pose",
        cmd_frame: str = "body",
        *,
        connect_timeout: float = CONNECT_TIMEOUT,
        **limits: Any,
    ) -> None:
        if cmd_frame not in ("body", "world"):
            raise ValueError(f"cmd_frame must be 'body' or 'world', got {cmd_frame!r}")
        if cmd_frame == "body" and pose_topic is None:
            raise ValueError("cmd_frame 'body' needs a pose_topic: headings come from poses")
        super().__init__(count, **limits)
        self.url = url
        self.cmd_topics = [cmd_topic.format(i=i) for i in range(1, count + 1)]
        self.pose_topics = (
            [] if pose_topic is None else [pose_topic.format(i=i) for i in range(1, count + 1)]
        )
        self._pose_index = {t: k for k, t in enumerate(self.pose_topics)}
        self.cmd_frame = cmd_frame
        self.connect_timeout = float(connect_timeout)
        self.bad_messages = 0
        self.last_error = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake_event: asyncio.Event | None = None
        self._stop_event: asyncio.Event | None = None
        self._start(self._thread_main)

    # -- tick side -------------------------------------------------------------------------

    def _wake(self) -> None:
        self._call_soon(self._wake_event)

    def _stop_io(self) -> None:
        self._call_soon(self._stop_event)

    def _call_soon(self, event: asyncio.Event | None) -> None:
        loop = self._loop
        if loop is not None and event is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed: the driver is stopping
                loop.call_soon_threadsafe(event.set)

    def _release(self) -> None:
        """Nothing left: the websocket was closed by its own thread."""

    # -- I/O side: the driver's thread and event loop ---------------------------------------

    def _thread_main(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        self._wake_event = asyncio.Event()
        self._stop_event = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        if self._stopping.is_set():
            return
        backoff = Backoff()
        while not self._stopping.is_set():
            try:
                ws = await self._connect()
                if ws is None:
                    break
                backoff.reset()
                try:
                    await self._session(ws)
                finally:
                    await ws.close()
            except (OSError, TimeoutError, InvalidURI, InvalidHandshake, WebSocketException) as exc:
                reason = f"{self.url}: {_describe(exc)}"
                self.last_error = reason
                self._link_down(reason)
            if self._stopping.is_set():
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop_event.wait(), backoff.next())
        self._loop = None

    async def _connect(self) -> ClientConnection | None:
        """Open the websocket, or None if the driver stops first."""
        assert self._stop_event is not None
        attempt = asyncio.ensure_future(
            connect(
                self.url,
                open_timeout=self.connect_timeout,
                close_timeout=CLOSE_TIMEOUT,
                max_size=MAX_MESSAGE,
            )
        )
        stop = asyncio.ensure_future(self._stop_event.wait())
        await asyncio.wait({attempt, stop}, return_when=asyncio.FIRST_COMPLETED)
        stop.cancel()
        if attempt.done():
            return attempt.result()
        attempt.cancel()
        try:
            ws = await attempt
        except (asyncio.CancelledError, OSError, WebSocketException):
            return None
        await ws.close()
        return None

    async def _session(self, ws: ClientConnection) -> None:
        """One connection: set up topics, zero the robots, then send and receive until the
        connection drops or the driver stops."""
        for k, topic in enumerate(self.cmd_topics, start=1):
            await _send(
                ws, {"op": "advertise", "id": f"hrn-adv-{k}", "topic": topic, "type": TWIST}
            )
        for k, topic in enumerate(self.pose_topics, start=1):
            await _send(
                ws,
                {
                    "op": "subscribe",
                    "id": f"hrn-sub-{k}",
                    "topic": topic,
                    "type": POSE_STAMPED,
                    "queue_length": 1,
                },
            )
        await self._publish(ws, np.zeros((self.count, 2)))
        self._link_up(
            f"{self.url}: advertised {len(self.cmd_topics)} Twist topics, "
            f"subscribed to {len(self.pose_topics)} pose topics"
        )
        receiver = asyncio.create_task(self._receive(ws))
        sender = asyncio.create_task(self._send_loop(ws))
        try:
            done, _ = await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (receiver, sender):
                task.cancel()
            await asyncio.gather(receiver, sender, return_exceptions=True)
        for task in done:
            exc = task.exception()
            if exc is not None:
                raise exc
        if self._stopping.is_set():
            await self._goodbye(ws)
        else:
            raise ConnectionError("rosbridge closed the connection")

    async def _send_loop(self, ws: ClientConnection) -> None:
        assert self._wake_event is not None
        sent = -1
        while not self._stopping.is_set():
            self._wake_event.clear()
            seq, cmd = self._take_command()
            if seq == sent:
                try:
                    await asyncio.wait_for(self._wake_event.wait(), self.keepalive)
                    continue
                except TimeoutError:
                    seq, cmd = self._take_command()  # keepalive: send the latest again
            await self._publish(ws, cmd)
            self._mark_sent(seq)
            sent = seq

    async def _publish(self, ws: ClientConnection, cmd: FloatArray) -> None:
        """Publish one Twist per robot; ``cmd`` has shape (n, 2), world frame, m/s."""
        if self.cmd_frame == "body":
            h = self.headings()
            c, s = np.cos(h), np.sin(h)
            vx = c * cmd[:, 0] + s * cmd[:, 1]
            vy = -s * cmd[:, 0] + c * cmd[:, 1]
        else:
            vx, vy = cmd[:, 0], cmd[:, 1]
        for topic, x, y in zip(self.cmd_topics, vx.tolist(), vy.tolist(), strict=True):
            await _send(ws, {"op": "publish", "topic": topic, "msg": twist(x, y)})

    async def _receive(self, ws: ClientConnection) -> None:
        async for raw in ws:
            try:
                data = json.loads(raw)
            except ValueError:
                self.bad_messages += 1
                continue
            if not isinstance(data, dict):
                self.bad_messages += 1
                continue
            op = data.get("op")
            if op == "publish":
                k = self._pose_index.get(str(data.get("topic")))
                if k is None:
                    continue
                try:
                    x, y, heading = parse_pose(data.get("msg"))
                except ValueError as exc:
                    self.bad_messages += 1
                    self.last_error = str(exc)
                    continue
                self._store_pose(k, x, y, heading)
            elif op == "status" and data.get("level") in ("error", "warning"):
                self.last_error = f"rosbridge {data.get('level')}: {data.get('msg')}"

    async def _goodbye(self, ws: ClientConnection) -> None:
        """Zero the robots, then undo the subscriptions and advertisements."""
        try:
            await self._publish(ws, np.zeros((self.count, 2)))
            for k, topic in enumerate(self.pose_topics, start=1):
                await _send(ws, {"op": "unsubscribe", "id": f"hrn-sub-{k}", "topic": topic})
            for k, topic in enumerate(self.cmd_topics, start=1):
                await _send(ws, {"op": "unadvertise", "id": f"hrn-adv-{k}", "topic": topic})
        except (OSError, WebSocketException):
            pass

    def __repr__(self) -> str:
        return f"RosbridgeDriver(count={self.count}, url={self.url!r})"


async def _send(ws: ClientConnection, message: dict[str, Any]) -> None:
    await ws.send(json.dumps(message, separators=(",", ":")))


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, ConnectionRefusedError):
        return f"connection refused ({text})"
    if isinstance(exc, TimeoutError):
        return "timed out connecting"
    return text


__all__ = ["DriverError", "RosbridgeDriver", "parse_pose", "twist", "yaw"]
