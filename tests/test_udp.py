"""The ``udp`` driver (server.drivers.udp), in process: its datagrams byte for byte, every
refusal of a pose datagram, and the driver against a bare socket on 127.0.0.1 standing in for
a lab's bridge (every wait bounded, a fraction of a second). tests/test_drivers.py runs it
against the UDP peer's simulated robots."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from server.drivers.udp import PoseListener, UdpDriver, decode_poses, encode_commands


def wait_for(condition: Callable[[], bool], timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.002)
    return condition()


# -- datagrams ---------------------------------------------------------------------------------


def test_a_command_datagram_is_compact_json() -> None:
    (one,) = encode_commands(np.array([[0.1, -0.2], [0.0, 0.5]]), 7, 1.23456789)
    assert one == (
        b'{"type":"cmd","v":1,"seq":7,"t":1.234568,"frame":"world","robots":'
        b'[{"id":1,"vx":0.1,"vy":-0.2},{"id":2,"vx":0.0,"vy":0.5}]}'
    )


def test_many_robots_are_split_over_datagrams_with_one_seq() -> None:
    out = [json.loads(d) for d in encode_commands(np.ones((1200, 2)), 3, 0.5)]
    assert [len(m["robots"]) for m in out] == [500, 500, 200]
    assert [m["robots"][0]["id"] for m in out] == [1, 501, 1001]
    assert out[-1]["robots"][-1]["id"] == 1200
    assert {m["seq"] for m in out} == {3}
    assert encode_commands(np.ones((500, 2)), 1, 0.0).__len__() == 1


def test_a_pose_datagram_gives_each_robots_pose() -> None:
    data = json.dumps(
        {
            "type": "poses",
            "v": 1,
            "robots": [{"id": 2, "x": 1.5, "y": 0.5, "theta": 0.25}, {"id": 1, "x": 1, "y": 2}],
        }
    ).encode()
    assert decode_poses(data, 2) == [(1, 1.5, 0.5, 0.25), (0, 1.0, 2.0, None)]
    # Without a version it is version 1.
    assert decode_poses(b'{"type": "poses", "robots": []}', 2) == []


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            b"nope",
            "a pose datagram is JSON, got b'nope' (Expecting value: line 1 column 1 (char 0))",
        ),
        (b"[1, 2]", "expected {'type': 'poses', 'v': 1, 'robots': [...]}, got [1, 2]"),
        (
            b'{"type": "cmd"}',
            "expected {'type': 'poses', 'v': 1, 'robots': [...]}, got {'type': 'cmd'}",
        ),
        (b'{"type": "poses", "v": 2, "robots": []}', "pose datagram version 1 expected, got 2"),
        (b'{"type": "poses", "robots": 5}', "'robots' must be a list of poses, got 5"),
        (
            b'{"type": "poses", "robots": [{"id": 1, "y": 2}]}',
            "each pose is {'id': 1.., 'x': m, 'y': m, 'theta': rad}, got {'id': 1, 'y': 2} "
            "(KeyError('x'))",
        ),
        (
            b'{"type": "poses", "robots": [{"id": 1, "x": 1, "y": 2, "theta": "up"}]}',
            "each pose is {'id': 1.., 'x': m, 'y': m, 'theta': rad}, got "
            "{'id': 1, 'x': 1, 'y': 2, 'theta': 'up'} (ValueError(\"could not convert string "
            "to float: 'up'\"))",
        ),
        (
            b'{"type": "poses", "robots": [7]}',
            "each pose is {'id': 1.., 'x': m, 'y': m, "
            "'theta': rad}, got 7 (TypeError(\"'int' object is not subscriptable\"))",
        ),
        (
            b'{"type": "poses", "robots": [{"id": 0, "x": 1, "y": 2}]}',
            "pose for robot 0: ids are 1..2",
        ),
        (
            b'{"type": "poses", "robots": [{"id": 3, "x": 1, "y": 2}]}',
            "pose for robot 3: ids are 1..2",
        ),
        (
            b'{"type": "poses", "robots": [{"id": 1, "x": NaN, "y": 2}]}',
            "pose for robot 1 is not finite: x=nan, y=2.0",
        ),
        (
            b'{"type": "poses", "robots": [{"id": 2, "x": 1, "y": Infinity}]}',
            "pose for robot 2 is not finite: x=1.0, y=inf",
        ),
    ],
)
def test_a_bad_pose_datagram_is_refused_saying_what_arrived(data: bytes, message: str) -> None:
    with pytest.raises(ValueError) as err:
        decode_poses(data, 2)
    assert str(err.value) == message


def test_long_refusals_are_cut_short() -> None:
    junk = b"x" * 1000
    with pytest.raises(ValueError) as err:
        decode_poses(junk, 2)
    assert str(err.value).startswith("a pose datagram is JSON, got b'" + "x" * 80 + "' (")
    big = json.dumps({"type": "other", "pad": "y" * 500}).encode()
    with pytest.raises(ValueError) as err:
        decode_poses(big, 2)
    assert (
        len(str(err.value))
        == len("expected {'type': 'poses', 'v': 1, 'robots': [...]}, got ") + 120
    )
    many = json.dumps({"type": "poses", "robots": "z" * 500}).encode()
    with pytest.raises(ValueError) as err:
        decode_poses(many, 2)
    assert len(str(err.value)) == 200
    item = json.dumps({"type": "poses", "robots": [{"id": 1, "pad": "w" * 500}]}).encode()
    with pytest.raises(ValueError) as err:
        decode_poses(item, 2)
    assert len(str(err.value)) == 300


# -- the pose listener -------------------------------------------------------------------------


@pytest.fixture
def listener() -> Iterator[tuple[PoseListener, list[tuple[Any, ...]], threading.Event]]:
    got: list[tuple[Any, ...]] = []
    stop = threading.Event()
    pl = PoseListener(2, lambda *pose: got.append(pose), stop, "127.0.0.1", 0)
    thread = threading.Thread(target=pl.run, daemon=True)
    thread.start()
    yield pl, got, stop
    stop.set()
    thread.join(2.0)
    assert not thread.is_alive()
    pl.close()


def test_the_listener_stores_good_poses_and_counts_bad_datagrams(
    listener: tuple[PoseListener, list[tuple[Any, ...]], threading.Event],
) -> None:
    pl, got, _ = listener
    assert pl.address[0] == "127.0.0.1" and pl.address[1] > 0
    assert (pl.bad_datagrams, pl.last_error) == (0, "")
    time.sleep(0.12)  # a few read timeouts: the listener keeps listening through them
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.sendto(b"[1]", pl.address)
        tx.sendto(b"garbage", pl.address)
        tx.sendto(
            b'{"type": "poses", "robots": [{"id": 2, "x": 1, "y": 2, "theta": 3}]}', pl.address
        )
        assert wait_for(lambda: bool(got))
    assert got == [(1, 1.0, 2.0, 3.0)]
    assert pl.bad_datagrams == 2 and pl.last_error.startswith("a pose datagram is JSON")


def test_the_listener_survives_a_failing_socket(
    listener: tuple[PoseListener, list[tuple[Any, ...]], threading.Event],
) -> None:
    pl, got, _ = listener
    address = pl.address
    pl.sock.close()  # every read now fails
    assert wait_for(lambda: pl.last_error.startswith("receiving poses failed: "))
    fresh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fresh.bind(address)
    fresh.settimeout(0.05)
    pl.sock = fresh  # the link comes back: the listener reads again
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.sendto(b'{"type": "poses", "robots": [{"id": 1, "x": 1, "y": 1}]}', address)
        assert wait_for(lambda: bool(got))
    assert got == [(0, 1.0, 1.0, None)]


def test_a_port_in_use_is_named_with_its_errno() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(OSError) as err:
            PoseListener(1, lambda *a: None, threading.Event(), "127.0.0.1", port)
    assert err.value.errno == 98  # EADDRINUSE
    assert str(err.value).startswith(f"[Errno 98] cannot listen for poses on 127.0.0.1:{port}: ")


# -- the driver, against a bare socket as the bridge -------------------------------------------


class Bridge:
    """A socket on 127.0.0.1 that collects the driver's command datagrams."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.port: int = self.sock.getsockname()[1]

    def next(self) -> tuple[dict[str, Any], tuple[str, int]]:
        data, addr = self.sock.recvfrom(65535)
        return json.loads(data), addr

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def bridge() -> Iterator[Bridge]:
    b = Bridge()
    yield b
    b.close()


def test_the_driver_zeroes_first_sends_each_command_and_zeroes_last(bridge: Bridge) -> None:
    d = UdpDriver(
        2, send_port=bridge.port, listen_port=0, require_poses=False, max_accel=1e6, keepalive=10.0
    )
    try:
        first, addr = bridge.next()
        assert addr == d.address  # commands leave from where poses are received
        assert (
            first["seq"] == 1 and [(r["vx"], r["vy"]) for r in first["robots"]] == [(0.0, 0.0)] * 2
        )
        d.step(np.array([[0.1, 0.0], [0.0, -0.1]]), 0.02)
        before = []
        msg, _ = bridge.next()
        while msg["robots"][0]["vx"] == 0.0 and len(before) < 5:  # the start's zeroes
            before.append(msg)
            msg, _ = bridge.next()
        assert all(r["vx"] == r["vy"] == 0.0 for m in before for r in m["robots"])
        assert msg["seq"] == 2 + len(before) and msg["frame"] == "world"
        assert 0.0 <= msg["t"] < 5.0  # seconds since the driver started
        assert [(r["id"], r["vx"], r["vy"]) for r in msg["robots"]] == [
            (1, 0.1, 0.0),
            (2, 0.0, -0.1),
        ]
        sent = msg["seq"]
        assert d.flush(1.0)
        assert (
            repr(d)
            == f"UdpDriver(count=2, target=('127.0.0.1', {bridge.port}), listen={d.address})"
        )
    finally:
        d.close()
    seqs = []
    while True:
        try:
            msg, _ = bridge.next()
        except TimeoutError:
            break
        seqs.append(msg["seq"])
        last = msg
        bridge.sock.settimeout(0.2)
    assert all(r["vx"] == r["vy"] == 0.0 for r in last["robots"])
    assert seqs == sorted(seqs) and seqs[0] == sent + 1
    assert [e for e in d.events() if e.kind == "error"] == []  # the last zero left cleanly


def test_the_latest_command_is_sent_again_every_keepalive(bridge: Bridge) -> None:
    with UdpDriver(
        1, send_port=bridge.port, listen_port=0, require_poses=False, max_accel=1e6, keepalive=0.01
    ) as d:
        bridge.next()
        d.step(np.array([[0.2, 0.0]]), 0.02)
        seen = [bridge.next()[0] for _ in range(6)]
    again = [m for m in seen if m["robots"][0]["vx"] == 0.2]
    assert len(again) >= 4  # one step, many datagrams
    assert [m["seq"] for m in seen] == sorted(m["seq"] for m in seen)


def test_poses_sent_to_the_driver_are_its_measured_positions(bridge: Bridge) -> None:
    with UdpDriver(2, send_port=bridge.port, listen_port=0) as d:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            poses = {
                "type": "poses",
                "v": 1,
                "robots": [
                    {"id": 1, "x": 1.25, "y": 0.5, "theta": 1.0},
                    {"id": 2, "x": 2.0, "y": 1.0},
                ],
            }
            tx.sendto(json.dumps(poses).encode(), d.address)
            assert wait_for(lambda: d.health().ok)
        assert d.poses().tolist() == [[1.25, 0.5], [2.0, 1.0]]
        assert d.headings().tolist() == [1.0, 0.0]


def test_a_failing_send_takes_the_link_down_and_a_good_one_brings_it_back() -> None:
    with UdpDriver(1, send_port=1, listen_port=0, require_poses=False, keepalive=0.01) as d:
        d.events()
        d.target = ("127.0.0.1", 0)  # port 0: every sendto fails (EINVAL)
        assert wait_for(lambda: not d.health().link)
        assert d.health().reason == (
            "link lost: sending to 127.0.0.1:0 failed: [Errno 22] Invalid argument"
        )
        time.sleep(0.1)  # retried with backoff meanwhile: still down
        assert not d.health().link
        d.target = ("127.0.0.1", 9)
        assert wait_for(lambda: d.health().link)
        events = [(e.kind, e.message) for e in d.events()]
        assert [k for k, _ in events].count("link-lost") == 1
        assert ("link-restored", "udp link up: sending to 127.0.0.1:9") in events


def test_commands_go_to_the_documented_port_by_default() -> None:
    with UdpDriver(1, listen_port=0) as d:
        assert d.target == ("127.0.0.1", 9870)


def test_the_link_is_up_once_the_socket_is_bound() -> None:
    with UdpDriver(1, host="10.9.8.7", send_port=7000, listen_port=0, require_poses=False) as d:
        (up, *_) = d.events()
        assert up.kind == "link-restored"
        assert up.message == f"udp link up: sending to 10.9.8.7:7000 from 127.0.0.1:{d.address[1]}"
        assert math.isinf(d.health().pose_age[0])
