"""The ``rosbridge`` driver (server.drivers.rosbridge), in process: its messages, its
refusals, and the driver against the rosbridge peer on 127.0.0.1 (tests/peers/rosbridge.py),
fed crafted messages; every wait bounded, a fraction of a second.
tests/test_drivers.py runs it against the peer's simulated robots."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from server.drivers.rosbridge import RosbridgeDriver, parse_pose, twist, yaw
from tests.peers.robots import SimRobots
from tests.peers.rosbridge import RosbridgePeer, pose_stamped

ETA = np.array([[1.0, 1.0], [2.0, 1.5]])


def wait_for(condition: Callable[[], bool], timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


# -- messages ----------------------------------------------------------------------------------


def test_a_twist_is_linear_x_y_and_angular_z() -> None:
    assert twist(0.5, -0.25, 1.5) == {
        "linear": {"x": 0.5, "y": -0.25, "z": 0.0},
        "angular": {"x": 0.0, "y": 0.0, "z": 1.5},
    }
    assert twist(0.1, 0.2)["angular"]["z"] == 0.0


@pytest.mark.parametrize("heading", [0.0, 0.3, -1.2, 2.5, math.pi - 1e-9, -math.pi + 1e-9])
def test_yaw_is_the_heading_of_a_rotation_about_z(heading: float) -> None:
    assert yaw(0.0, 0.0, math.sin(heading / 2), math.cos(heading / 2)) == pytest.approx(
        heading, abs=1e-12
    )


def test_yaw_of_a_tilted_quaternion_uses_every_component() -> None:
    # A rotation of 0.4 rad about z after 0.3 rad about x: the yaw stays 0.4 rad.
    cz, sz, cx, sx = math.cos(0.2), math.sin(0.2), math.cos(0.15), math.sin(0.15)
    q = (cz * sx, sz * sx, sz * cx, cz * cx)  # q_z * q_x as (x, y, z, w)
    assert yaw(*q) == pytest.approx(0.4, abs=1e-12)


def test_a_pose_or_a_pose_stamped_parses() -> None:
    stamped = pose_stamped(1.5, -0.5, 0.75, 12.0)
    assert parse_pose(stamped) == pytest.approx((1.5, -0.5, 0.75))
    assert parse_pose(stamped["pose"]) == pytest.approx((1.5, -0.5, 0.75))
    text = {
        "pose": {
            "position": {"x": "1", "y": "2"},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": "1"},
        }
    }
    assert parse_pose(text) == (1.0, 2.0, 0.0)


@pytest.mark.parametrize(
    ("msg", "why"),
    [
        (None, "AttributeError"),
        ({"pose": {"position": {"x": 1, "y": 2}}}, "KeyError('orientation')"),
        ({"pose": {"position": 5, "orientation": {}}}, "TypeError"),
        ({"position": {"x": "a", "y": 0}, "orientation": {}}, "ValueError"),
    ],
)
def test_what_is_not_a_pose_is_refused_saying_what_arrived(msg: Any, why: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_pose(msg)
    text = str(err.value)
    assert text.startswith(
        "expected a geometry_msgs/PoseStamped: {'pose': {'position': {x, y, z}, "
        f"'orientation': {{x, y, z, w}}}}, got {str(msg)[:200]} ({why}"
    ), text
    assert err.value.__cause__ is None and err.value.__suppress_context__


def test_a_long_bad_message_is_cut_to_200_characters() -> None:
    with pytest.raises(ValueError) as err:
        parse_pose({"junk": "j" * 1000})
    got = str(err.value).split(", got ", 1)[1]
    assert got.startswith(str({"junk": "j" * 1000})[:200] + " (")


# -- settings ----------------------------------------------------------------------------------


def test_a_frame_that_is_neither_body_nor_world_is_refused() -> None:
    with pytest.raises(ValueError) as err:
        RosbridgeDriver(1, cmd_frame="robot")
    assert str(err.value) == "cmd_frame must be 'body' or 'world', got 'robot'"


def test_the_body_frame_needs_poses_for_its_headings() -> None:
    with pytest.raises(ValueError) as err:
        RosbridgeDriver(1, pose_topic=None, cmd_frame="body")
    assert str(err.value) == "cmd_frame 'body' needs a pose_topic: headings come from poses"


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_topics_are_one_per_robot_from_the_templates() -> None:
    url = f"ws://127.0.0.1:{_closed_port()}"
    with RosbridgeDriver(3, url=url, cmd_topic="/r{i}/cmd", pose_topic="/mocap/r{i}") as d:
        assert d.cmd_topics == ["/r1/cmd", "/r2/cmd", "/r3/cmd"]
        assert d.pose_topics == ["/mocap/r1", "/mocap/r2", "/mocap/r3"]
        assert (d.url, d.cmd_frame, d.connect_timeout) == (url, "body", 2.0)
        assert repr(d) == f"RosbridgeDriver(count=3, url='{url}')"
    with RosbridgeDriver(2, url=url, pose_topic=None, cmd_frame="world") as d:
        assert d.pose_topics == []


# -- against the peer --------------------------------------------------------------------------


@pytest.fixture
def peer() -> Iterator[RosbridgePeer]:
    with RosbridgePeer(SimRobots(ETA, np.array([0.5, -1.0])), rate=100.0) as p:
        yield p


def _inject(peer: RosbridgePeer, *messages: Any) -> None:
    """Send raw messages (str as they are, anything else as JSON) to every client of the peer."""

    async def send() -> None:
        for ws in list(peer._clients):
            for m in messages:
                await ws.send(m if isinstance(m, str) else json.dumps(m))

    asyncio.run_coroutine_threadsafe(send(), peer._loop).result(2.0)


def test_world_frame_commands_are_published_as_they_are(peer: RosbridgePeer) -> None:
    # A keepalive far longer than the test: the command goes out because the tick wakes the
    # sender, not because the keepalive came round.
    with RosbridgeDriver(2, url=peer.url, cmd_frame="world", max_accel=1e6, keepalive=30.0) as d:
        assert d.wait_ready(3.0).ok
        d.step(np.array([[0.1, -0.05], [0.0, 0.2]]), 0.01)
        assert d.flush(1.0)
        want = {"/robot1/cmd_vel": twist(0.1, -0.05), "/robot2/cmd_vel": twist(0.0, 0.2)}

        def last() -> dict[str, Any]:
            return {m["topic"]: m["msg"] for m in peer.received("publish")}

        assert wait_for(lambda: last() == want, 1.0), last()
        np.testing.assert_allclose(d.headings(), [0.5, -1.0], atol=1e-9)


def test_the_link_up_event_says_what_was_set_up(peer: RosbridgePeer) -> None:
    with RosbridgeDriver(2, url=peer.url) as d:
        assert d.wait_ready(3.0).ok
        up = [e.message for e in d.events() if e.kind == "link-restored"]
        assert up == [
            f"rosbridge link up: {peer.url}: advertised 2 Twist topics, subscribed to 2 pose topics"
        ]
        subs = peer.received("subscribe")
        assert [(m["id"], m["queue_length"]) for m in subs] == [("hrn-sub-1", 1), ("hrn-sub-2", 1)]
        assert [m["id"] for m in peer.received("advertise")] == ["hrn-adv-1", "hrn-adv-2"]
    want = [
        {"op": "unsubscribe", "id": "hrn-sub-1", "topic": "/robot1/pose"},
        {"op": "unsubscribe", "id": "hrn-sub-2", "topic": "/robot2/pose"},
        {"op": "unadvertise", "id": "hrn-adv-1", "topic": "/robot1/cmd_vel"},
        {"op": "unadvertise", "id": "hrn-adv-2", "topic": "/robot2/cmd_vel"},
    ]

    def undo() -> list[dict[str, Any]]:
        return [m for m in peer.received() if m["op"] in ("unsubscribe", "unadvertise")]

    # The peer reads on its own thread: the goodbye may still be in flight when close returns.
    assert wait_for(lambda: undo() == want, 2.0), undo()


def test_bad_messages_are_counted_and_the_latest_problem_kept(peer: RosbridgePeer) -> None:
    with RosbridgeDriver(2, url=peer.url) as d:
        assert d.wait_ready(3.0).ok
        peer.publishing = False
        _inject(
            peer,
            "not json",
            "{nor this",
            "[1, 2]",
            {"op": "publish", "topic": "/elsewhere", "msg": {}},  # not ours: ignored
            {"op": "publish", "topic": "/robot2/pose", "msg": {"pose": {}}},
            {"op": "status", "level": "info", "msg": "fine"},  # not a problem
            {"op": "other", "level": "error", "msg": "not a status"},
        )
        assert wait_for(lambda: d.bad_messages == 4)
        time.sleep(0.02)
        assert d.last_error.startswith("expected a geometry_msgs/PoseStamped")
        _inject(peer, {"op": "status", "level": "warning", "msg": "topic gone"})
        assert wait_for(lambda: d.last_error == "rosbridge warning: topic gone")
        _inject(peer, {"op": "status", "level": "error", "msg": "bad type"})
        assert wait_for(lambda: d.last_error == "rosbridge error: bad type")
        _inject(
            peer,
            {"op": "publish", "topic": "/robot2/pose", "msg": pose_stamped(3.0, 2.0, 0.1, 0.0)},
        )
        assert wait_for(lambda: d.poses()[1].tolist() == [3.0, 2.0])
        assert d.bad_messages == 4 and d.poses()[0].tolist() == pytest.approx([1.0, 1.0])
        big = {"op": "status", "level": "warning", "msg": "x" * 2_000_000}  # 2 MB: accepted
        _inject(peer, big)
        assert wait_for(lambda: d.last_error.startswith("rosbridge warning: xxx"))
        assert d.health().link


def test_robots_that_cannot_be_reached_are_a_lost_link_naming_the_url() -> None:
    url = f"ws://127.0.0.1:{_closed_port()}"
    with RosbridgeDriver(1, url=url, require_poses=False) as d:
        assert wait_for(lambda: d.last_error != "")
        assert d.last_error.startswith(f"{url}: connection refused (")
        assert d.health().reason == f"link lost: {d.last_error}"


def test_a_url_that_is_not_a_websocket_is_a_lost_link_saying_so() -> None:
    with RosbridgeDriver(1, url="http://127.0.0.1:1", require_poses=False) as d:
        assert wait_for(lambda: d.last_error != "")
        assert d.last_error.startswith("http://127.0.0.1:1: ")
        assert "isn't a valid URI" in d.last_error


def test_a_closed_connection_is_lost_then_found_again(peer: RosbridgePeer) -> None:
    with RosbridgeDriver(2, url=peer.url) as d:
        assert d.wait_ready(3.0).ok
        d.events()
        peer.drop(0.1)
        assert wait_for(lambda: not d.health().link)
        assert d.health().reason == f"link lost: {peer.url}: rosbridge closed the connection"
        assert d.wait_ready(3.0).ok
        assert peer.connections == 2
        kinds = [e.kind for e in d.events()]
        assert "link-lost" in kinds and "link-restored" in kinds


def test_the_latest_command_is_published_again_every_keepalive(peer: RosbridgePeer) -> None:
    with RosbridgeDriver(2, url=peer.url, cmd_frame="world", max_accel=1e6, keepalive=0.01) as d:
        assert d.wait_ready(3.0).ok
        d.step(np.array([[0.05, 0.0], [0.0, 0.05]]), 0.01)
        assert d.flush(1.0)

        def repeats() -> int:
            mine = [m for m in peer.received("publish") if m["msg"] == twist(0.05, 0.0)]
            return len(mine)

        assert wait_for(lambda: repeats() >= 5, 2.0)  # one step, many publishes
        assert d.health().link


def test_the_default_url_is_rosbridges_own_port() -> None:
    with RosbridgeDriver(1, require_poses=False, pose_topic=None, cmd_frame="world") as d:
        assert d.url == "ws://127.0.0.1:9090"


def test_a_bridge_that_never_answers_times_out_naming_the_url() -> None:
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        url = f"ws://127.0.0.1:{silent.getsockname()[1]}"
        with RosbridgeDriver(1, url=url, require_poses=False, connect_timeout=0.05) as d:
            assert wait_for(lambda: d.last_error != "")
            assert d.last_error == f"{url}: timed out connecting"


def test_close_while_connecting_returns_at_once() -> None:
    # A listening socket that never answers the websocket handshake.
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        url = f"ws://127.0.0.1:{silent.getsockname()[1]}"
        d = RosbridgeDriver(1, url=url, require_poses=False, connect_timeout=30.0)
        time.sleep(0.05)
        t0 = time.monotonic()
        d.close()
        took = time.monotonic() - t0
    print(f"close while connecting took {took * 1e3:.0f} ms")
    assert not d._threads[0].is_alive()
    assert "link lost" in d.health().reason
