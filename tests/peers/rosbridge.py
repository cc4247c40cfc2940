"""A rosbridge v2 peer: a websocket server that speaks the protocol as rosbridge_server does,
records every op it receives and drives simulated robots with the Twists published to it,
publishing each robot's PoseStamped (as vrpn_mocap would) at ``rate`` Hz to subscribers."""

from __future__ import annotations

import asyncio
import json
import math
import threading
import time
from concurrent.futures import Future
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from tests.peers.robots import SimRobots

TWIST = ("geometry_msgs/Twist", "geometry_msgs/msg/Twist")
POSE = ("geometry_msgs/PoseStamped", "geometry_msgs/msg/PoseStamped")


def pose_stamped(x: float, y: float, heading: float, t: float) -> dict[str, Any]:
    """A ROS 2 geometry_msgs/PoseStamped as rosbridge encodes it."""
    sec = int(t)
    return {
        "header": {"stamp": {"sec": sec, "nanosec": int((t - sec) * 1e9)}, "frame_id": "world"},
        "pose": {
            "position": {"x": x, "y": y, "z": 0.0},
            "orientation": {
                "x": 0.0,
                "y": 0.0,
                "z": math.sin(heading / 2),
                "w": math.cos(heading / 2),
            },
        },
    }


class RosbridgePeer:
    """rosbridge on ws://127.0.0.1:PORT for ``robots``; ``ops`` lists (t, op dict) received."""

    def __init__(
        self,
        robots: SimRobots,
        cmd_topic: str = "/robot{i}/cmd_vel",
        pose_topic: str = "/robot{i}/pose",
        rate: float = 50.0,
        port: int = 0,
    ) -> None:
        self.robots = robots
        n = robots.count
        self.cmd_index = {cmd_topic.format(i=i): i - 1 for i in range(1, n + 1)}
        self.pose_topics = [pose_topic.format(i=i) for i in range(1, n + 1)]
        self.period = 1.0 / rate
        self.port = port
        self.ops: list[tuple[float, dict[str, Any]]] = []
        self.publishing = True
        self.connections = 0
        self._lock = threading.Lock()
        self._clients: dict[ServerConnection, set[str]] = {}
        self._advertised: dict[ServerConnection, set[str]] = {}
        self._server: Server | None = None
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rosbridge-peer", daemon=True)
        self._thread.start()
        if not self._ready.wait(5.0):
            raise RuntimeError("rosbridge peer did not start")

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def received(self, op: str | None = None) -> list[dict[str, Any]]:
        with self._lock:
            return [m for _, m in self.ops if op is None or m.get("op") == op]

    # -- control from the test's thread ----------------------------------------------------

    def drop(self, down_for: float) -> Future[None]:
        """Close every connection and stop listening for ``down_for`` s, then listen again
        on the same port (a rosbridge restart). Returns when the link is down."""
        done = threading.Event()
        fut = asyncio.run_coroutine_threadsafe(self._drop(down_for, done), self._loop)
        done.wait(5.0)
        return fut

    def close(self) -> None:
        if not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(self._stop(), self._loop).result(5.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)

    def __enter__(self) -> RosbridgePeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the peer's loop -------------------------------------------------------------------

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._listen())
        self._publisher = self._loop.create_task(self._publish())
        self._ready.set()
        try:
            self._loop.run_forever()
        finally:
            pending = asyncio.all_tasks(self._loop)
            for task in pending:
                task.cancel()
            self._loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            self._loop.close()

    async def _listen(self) -> None:
        self._server = await serve(self._handler, "127.0.0.1", self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _stop(self) -> None:
        self._publisher.cancel()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def _drop(self, down_for: float, done: threading.Event) -> None:
        assert self._server is not None
        self._server.close()
        await self._server.wait_closed()
        self._server = None
        self.robots.stop()  # what the robots' own watchdogs do with no commands
        done.set()
        await asyncio.sleep(down_for)
        await self._listen()

    async def _handler(self, ws: ServerConnection) -> None:
        self.connections += 1
        self._clients[ws] = set()
        self._advertised[ws] = set()
        try:
            async for raw in ws:
                message = json.loads(raw)
                with self._lock:
                    self.ops.append((time.monotonic(), message))
                await self._dispatch(ws, message)
        except ConnectionClosed:
            pass
        finally:
            self._clients.pop(ws, None)
            self._advertised.pop(ws, None)

    async def _dispatch(self, ws: ServerConnection, m: dict[str, Any]) -> None:
        op, topic = m.get("op"), m.get("topic")
        if op == "advertise":
            if m.get("type") not in TWIST or topic not in self.cmd_index:
                await self._status(ws, f"advertise: unexpected {topic} of type {m.get('type')}")
                return
            self._advertised[ws].add(topic)
        elif op == "unadvertise":
            self._advertised[ws].discard(str(topic))
        elif op == "subscribe":
            if m.get("type") not in (None, *POSE) or topic not in self.pose_topics:
                await self._status(ws, f"subscribe: unexpected {topic} of type {m.get('type')}")
                return
            self._clients[ws].add(topic)
        elif op == "unsubscribe":
            self._clients[ws].discard(str(topic))
        elif op == "publish":
            i = self.cmd_index.get(str(topic))
            if i is None or topic not in self._advertised[ws]:
                await self._status(ws, f"publish: {topic} was not advertised")
                return
            lin, ang = m["msg"]["linear"], m["msg"]["angular"]
            self.robots.set_body(i, float(lin["x"]), float(lin["y"]), float(ang["z"]))
        else:
            await self._status(ws, f"unknown op {op!r}")

    async def _status(self, ws: ServerConnection, text: str) -> None:
        await ws.send(json.dumps({"op": "status", "level": "error", "msg": text}))

    async def _publish(self) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            next_t += self.period
            await asyncio.sleep(max(0.0, next_t - loop.time()))
            if not self.publishing or not self._clients:
                continue
            eta, heading, _ = self.robots.state()
            now = time.time()
            for ws, topics in list(self._clients.items()):
                for k, topic in enumerate(self.pose_topics):
                    if topic not in topics:
                        continue
                    msg = pose_stamped(float(eta[k, 0]), float(eta[k, 1]), float(heading[k]), now)
                    try:
                        await ws.send(json.dumps({"op": "publish", "topic": topic, "msg": msg}))
                    except ConnectionClosed:
                        break
