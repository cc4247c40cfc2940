"""Drivers: kinematics, framing, safety, and each driver against a real protocol peer.

The peers (tests/peers) listen on 127.0.0.1 only and simulate the robots behind them; every
wait below is bounded, and every rig is closed by a context manager.
"""

from __future__ import annotations

import json
import math
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from server.drivers import MirrorPlant, make_plant_for
from server.drivers.base import Driver, Health, SafetyFilter
from server.drivers.omni_serial import (
    KIND_POSE,
    KIND_WHEELS,
    FrameDecoder,
    FrameError,
    OmniSerialDriver,
    crc8,
    decode,
    encode,
    encode_pose,
    encode_wheels,
    forward,
    inverse,
    inverse_many,
    wheel_matrix,
)
from server.drivers.rosbridge import parse_pose, yaw
from server.drivers.udp import UdpDriver, decode_poses, encode_commands
from server.operator import Proportional
from server.plant import FloatArray, KinematicPlant, Plant
from server.scenario import Scenario, ScenarioError
from server.simulation import Simulation
from tests.peers.plants import KINDS, WHEELS, Rig, rig

THREE = (math.radians(90), math.radians(210), math.radians(330))
FOUR = (math.radians(45), math.radians(135), math.radians(225), math.radians(315))
HEADINGS = np.linspace(-math.pi, math.pi, 73)  # every 5 degrees, both ends
INITIAL2 = np.array([[1.0, 1.0], [1.5, 1.2]])


def wait_for(condition: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll ``condition`` every 5 ms for at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


# -- kinematics ----------------------------------------------------------------------------


@pytest.mark.parametrize("angles", [THREE, FOUR], ids=["3-wheels", "4-wheels"])
def test_forward_inverts_inverse_for_every_heading(angles: tuple[float, ...]) -> None:
    rng = np.random.default_rng(5)
    for heading in HEADINGS:
        for v, omega in [
            ((0.2, -0.1), 0.0),
            ((0.0, 0.0), 1.5),
            *[(tuple(rng.uniform(-0.5, 0.5, 2)), float(rng.uniform(-2, 2))) for _ in range(3)],
        ]:
            w = inverse(np.array(v), omega, float(heading), angles, 0.024, 0.06)
            assert w.shape == (len(angles),)
            back, om = forward(w, float(heading), angles, 0.024, 0.06)
            np.testing.assert_allclose(back, v, rtol=0, atol=1e-12)
            assert om == pytest.approx(omega, abs=1e-12)


def test_inverse_by_hand() -> None:
    r, big_r = 0.02, 0.1
    # Heading 0, wheel at 90 degrees drives along -x: w = -vx / r.
    w = inverse(np.array([0.1, 0.0]), 0.0, 0.0, THREE, r, big_r)
    assert w[0] == pytest.approx(-0.1 / r)
    # Pure rotation: every wheel turns at R omega / r.
    np.testing.assert_allclose(inverse(np.zeros(2), 2.0, 0.7, FOUR, r, big_r), 2.0 * big_r / r)
    # A robot facing +y (heading pi/2) moving along world +y moves along its own x.
    np.testing.assert_allclose(
        inverse(np.array([0.0, 0.1]), 0.0, math.pi / 2, THREE, r, big_r),
        inverse(np.array([0.1, 0.0]), 0.0, 0.0, THREE, r, big_r),
        atol=1e-12,
    )


def test_inverse_many_matches_inverse() -> None:
    rng = np.random.default_rng(1)
    v, h = rng.uniform(-0.3, 0.3, (6, 2)), rng.uniform(-3, 3, 6)
    many = inverse_many(v, h, wheel_matrix(FOUR, 0.03, 0.08))
    for i in range(6):
        np.testing.assert_allclose(many[i], inverse(v[i], 0.0, h[i], FOUR, 0.03, 0.08))


@pytest.mark.parametrize(
    ("angles", "words"),
    [((0.0, 1.0), "3 or 4"), ((0.0, math.pi, 2 * math.pi), "every direction")],
)
def test_bad_wheel_layouts_are_refused(angles: tuple[float, ...], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        wheel_matrix(angles, 0.02, 0.05)


# -- framing -------------------------------------------------------------------------------


def test_frames_round_trip() -> None:
    f = encode_wheels(3, [1.0, -2.5, 12.25])
    assert len(f) == 17 and f[0] == 0xA5 and f[1] == KIND_WHEELS and f[2] == 3 and f[3] == 3
    assert f[-1] == crc8(f[1:-1])
    frame = decode(f)
    assert (frame.kind, frame.robot, frame.values) == (KIND_WHEELS, 3, (1.0, -2.5, 12.25))
    p = decode(encode_pose(255, 1.5, -0.25, 3.0))
    assert p.kind == KIND_POSE and p.robot == 255
    np.testing.assert_allclose(p.values, (1.5, -0.25, 3.0), rtol=1e-7)


def test_crc8_check_value() -> None:
    assert crc8(b"123456789") == 0xF4  # CRC-8/SMBUS's published check value


def test_bad_checksum_is_refused_saying_both() -> None:
    f = bytearray(encode_wheels(1, [1.0, 2.0, 3.0]))
    f[5] ^= 0x01
    with pytest.raises(FrameError, match=r"bad checksum: expected 0x[0-9a-f]{2}, got 0x"):
        decode(bytes(f))


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"\xa5\x57", "at least 9 bytes"),
        (b"\x00" + encode_wheels(1, [1.0])[1:], "starts with 0xa5"),
        (b"\xa5\x41\x01\x01" + bytes(5), "kind must be"),
        (encode_wheels(1, [1.0, 2.0])[:-1], "has 13 bytes"),
    ],
)
def test_malformed_frames_say_what_is_wrong(data: bytes, words: str) -> None:
    with pytest.raises(FrameError, match=words):
        decode(data)


@pytest.mark.parametrize(
    ("robot", "values"), [(0, [1.0]), (256, [1.0]), (1, [math.nan]), (1, []), (1, [0.0] * 17)]
)
def test_encode_refuses_what_a_frame_cannot_carry(robot: int, values: list[float]) -> None:
    with pytest.raises(ValueError):
        encode(KIND_WHEELS, robot, values)


def test_stream_decoder_resynchronises() -> None:
    good = [encode_wheels(i, [float(i), -float(i), 0.5]) for i in (1, 2, 3)]
    bad = bytearray(good[1])
    bad[-1] ^= 0xFF
    stream = b"\x00\xa5\xff" + good[0] + bytes(bad) + b"\xa5" + good[2]
    d = FrameDecoder()
    frames = []
    for k in range(0, len(stream), 5):  # in awkward pieces
        frames += d.feed(stream[k : k + 5])
    assert [f.robot for f in frames] == [1, 3]
    assert d.errors >= 2


# -- safety filter -------------------------------------------------------------------------


def test_speed_cap_keeps_direction() -> None:
    f = SafetyFilter(2, max_speed=0.2, max_accel=1e9)
    out = f.apply(np.array([[0.3, 0.4], [0.1, 0.0]]), 0.01)
    np.testing.assert_allclose(out, [[0.12, 0.16], [0.1, 0.0]])


def test_acceleration_limit_per_robot() -> None:
    f = SafetyFilter(2, max_speed=1.0, max_accel=2.0)  # 0.02 m/s per 10 ms tick
    target = np.array([[0.5, 0.0], [0.0, 0.01]])
    out = f.apply(target, 0.01)
    np.testing.assert_allclose(out, [[0.02, 0.0], [0.0, 0.01]])
    speeds = [np.hypot(*f.apply(target, 0.01)[0]) for _ in range(30)]
    assert np.diff([0.02, *speeds]).max() <= 0.02 + 1e-12
    assert speeds[-1] == pytest.approx(0.5)
    f.reset()
    np.testing.assert_allclose(f.apply(target, 0.01)[0], [0.02, 0.0])


def test_filter_output_never_exceeds_either_limit() -> None:
    rng = np.random.default_rng(2)
    f = SafetyFilter(6, max_speed=0.3, max_accel=1.5)
    prev = np.zeros((6, 2))
    for _ in range(500):
        dt = float(rng.uniform(0.001, 0.05))
        out = f.apply(rng.uniform(-2, 2, (6, 2)), dt)
        assert np.hypot(out[:, 0], out[:, 1]).max() <= 0.3 + 1e-12
        assert np.hypot(*(out - prev).T).max() <= 1.5 * dt + 1e-12
        prev = out


@pytest.mark.parametrize(("speed", "accel"), [(0.0, 1.0), (1.0, -1.0), (math.inf, 1.0)])
def test_filter_refuses_bad_limits(speed: float, accel: float) -> None:
    with pytest.raises(ValueError, match="must be a finite number > 0"):
        SafetyFilter(1, speed, accel)


# -- the driver base, with an in-memory link -------------------------------------------------


class Clock:
    """A settable clock (s) for staleness and dead-man tests."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class MemoryDriver(Driver):
    """A driver whose link is a list: its I/O thread records every command it sends."""

    kind = "memory"

    def __init__(self, count: int, **kw: Any) -> None:
        super().__init__(count, **kw)
        self.sent: list[FloatArray] = []
        self.sent_lock = threading.Lock()
        self._link_up("memory")
        self._start(self._loop)

    def _loop(self) -> None:
        seq = -1
        while not self._stopping.is_set():
            seq, cmd = self._wait_command(0.05, seq)
            with self.sent_lock:
                self.sent.append(cmd)
            self._mark_sent(seq)

    def last(self) -> FloatArray:
        with self.sent_lock:
            return self.sent[-1].copy()

    def _release(self) -> None:
        pass


@pytest.fixture
def memory() -> Iterator[tuple[MemoryDriver, Clock]]:
    clock = Clock()
    d = MemoryDriver(3, max_speed=0.5, max_accel=1000.0, clock=clock, keepalive=0.02)
    for i in range(3):
        d._store_pose(i, float(i), 0.0, 0.0)
    yield d, clock
    d.close()


V3 = np.array([[0.1, 0.0], [0.0, 0.1], [-0.1, 0.05]])


def test_step_returns_measured_poses_and_queues_the_command(
    memory: tuple[MemoryDriver, Clock],
) -> None:
    d, _ = memory
    eta = d.step(V3, 0.01)
    np.testing.assert_array_equal(eta, [[0, 0], [1, 0], [2, 0]])
    assert d.flush(1.0)
    np.testing.assert_allclose(d.last(), V3)
    assert isinstance(d, Plant)


def test_halt_sends_zero(memory: tuple[MemoryDriver, Clock]) -> None:
    d, _ = memory
    d.step(V3, 0.01)
    d.halt()
    assert d.flush(1.0)
    assert not d.last().any()
    np.testing.assert_array_equal(d.filter.last, 0.0)


def test_close_sends_zero_last_and_refuses_more(memory: tuple[MemoryDriver, Clock]) -> None:
    d, _ = memory
    d.step(V3, 0.01)
    d.close()
    assert not d.last().any()
    d.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        d.step(V3, 0.01)


@pytest.mark.parametrize(
    "bad",
    [np.full((3, 2), math.nan), np.zeros((2, 2)), [[0.1, 0.0]] * 3],
    ids=["nan", "wrong-shape", "a-list"],
)
def test_an_exception_in_step_zeroes_the_robots_first(
    memory: tuple[MemoryDriver, Clock], bad: Any
) -> None:
    d, _ = memory
    d.step(V3, 0.01)
    assert d.flush(1.0) and d.last().any()
    with pytest.raises((ValueError, TypeError)):
        d.step(bad, 0.01)
    assert d.flush(1.0)
    assert not d.last().any()


def test_stale_pose_stops_the_robots_and_says_which(memory: tuple[MemoryDriver, Clock]) -> None:
    d, clock = memory
    assert d.health().ok
    clock.t += 0.15
    d._store_pose(0, 0.0, 0.0, 0.0)
    d._store_pose(2, 2.0, 0.0, 0.0)
    clock.t += 0.26  # robot 2's pose is now 0.41 s old
    h = d.health()
    assert not h.ok and h.link
    assert h.reason == "pose from robot 2 is 0.41 s old (limit 0.2 s)"
    assert h.pose_age[1] == pytest.approx(0.41)
    sent = d.step(V3, 0.01)  # the tick goes on; the robots get zero
    assert d.flush(1.0)
    assert not d.last().any()
    assert sent.shape == (3, 2)
    for i in range(3):
        d._store_pose(i, 0.0, 0.0, 0.0)
    assert d.health().ok
    d.step(V3, 0.01)
    assert d.flush(1.0) and d.last().any()
    kinds = [e.kind for e in d.events()]
    assert "unhealthy" in kinds and kinds[-1] == "healthy"


def test_no_pose_yet_is_a_reason() -> None:
    with MemoryDriver(2) as d:
        h = d.health()
        assert not h.ok and h.reason == "no pose yet from robot 1"
        assert h.as_dict()["pose_age"] == [None, None]


def test_lost_link_zeroes_and_says_so(memory: tuple[MemoryDriver, Clock]) -> None:
    d, _ = memory
    d.step(V3, 0.01)
    d._link_down("cable pulled")
    h = d.health()
    assert not h.ok and not h.link and h.reason == "link lost: cable pulled"
    assert not d.send(V3).any()
    events = d.events()
    assert any(e.kind == "link-lost" and "cable pulled" in e.message for e in events)


def test_dead_man_zeroes_when_the_ticks_stop(memory: tuple[MemoryDriver, Clock]) -> None:
    d, clock = memory
    d.step(V3, 0.01)
    assert d.flush(1.0) and d.last().any()
    for i in range(3):
        d._store_pose(i, 0.0, 0.0, 0.0)
    clock.t += 0.1
    for i in range(3):
        d._store_pose(i, 0.0, 0.0, 0.0)
    clock.t += 0.45  # 0.55 s since the last command; poses 0.45 s old
    assert wait_for(lambda: not d.last().any(), 1.0)


def test_poses_before_any_measurement_are_the_initial_ones() -> None:
    with MemoryDriver(2, initial=INITIAL2) as d:
        np.testing.assert_array_equal(d.poses(), INITIAL2)


# -- mirror mode -----------------------------------------------------------------------------


def test_mirror_steps_the_simulation_and_sends_the_same_velocities() -> None:
    with MemoryDriver(3, max_speed=0.5, max_accel=1000.0, require_poses=False) as d:
        mirror = MirrorPlant(KinematicPlant(np.zeros((3, 2))), d)
        assert isinstance(mirror, Plant)
        big = V3 * 10  # 1 m/s: capped to 0.5 m/s for the robots and the simulation alike
        eta = mirror.step(big, 0.1)
        assert d.flush(1.0)
        np.testing.assert_allclose(d.last(), d.filter.last)
        np.testing.assert_allclose(eta, 0.1 * d.last())
        with pytest.raises(ValueError, match="finite"):
            mirror.step(np.full((3, 2), math.nan), 0.1)
        assert d.flush(1.0) and not d.last().any()
        mirror.close()
        mirror.close()


def test_mirror_refuses_mismatched_counts() -> None:
    with MemoryDriver(2) as d, pytest.raises(ValueError, match="must match"):
        MirrorPlant(KinematicPlant(np.zeros((3, 2))), d)


# -- scenario and factory --------------------------------------------------------------------


def _scenario(driver: dict[str, Any] | None, **extra: Any) -> Scenario:
    data: dict[str, Any] = {"sim": {"plant": "kinematic"}, **extra}
    if driver is not None:
        data["driver"] = driver
    return Scenario.parse(data)


def test_make_plant_for_picks_sim_mirror_or_closed() -> None:
    assert isinstance(make_plant_for(_scenario(None)), KinematicPlant)
    mirror = make_plant_for(_scenario({"kind": "udp", "mode": "mirror", "listen_port": 0}))
    closed = make_plant_for(_scenario({"kind": "udp", "mode": "closed", "listen_port": 0}))
    try:
        assert isinstance(mirror, MirrorPlant) and isinstance(mirror.sim, KinematicPlant)
        assert not mirror.driver.require_poses  # world-frame UDP needs no poses to mirror
        assert isinstance(closed, UdpDriver) and closed.require_poses
        assert closed.count == 6 and closed.filter.max_speed == 0.3
        h = closed.health()
        assert not h.ok and h.reason == "no pose yet from robot 1"
    finally:
        mirror.close()
        closed.close()


@pytest.mark.parametrize(
    ("driver", "field", "words"),
    [
        ({"kind": "ros"}, "driver.kind", "must be one of"),
        ({"kind": "udp", "url": "ws://x:1"}, "driver.url", "not used by kind 'udp'"),
        ({"kind": "rosbridge", "cmd_topic": "/cmd_vel"}, "driver.cmd_topic", "one topic each"),
        ({"kind": "rosbridge", "pose_topic": "/r{k}"}, "driver.pose_topic", "only placeholder"),
        ({"kind": "rosbridge", "url": "http://x"}, "driver.url", "ws://"),
        ({"kind": "rosbridge", "mode": "closed", "pose_topic": None}, "driver.pose_topic", "needs"),
        ({"kind": "omni-serial", "wheel_angles": [0, 90]}, "driver.wheel_angles", "3 or 4"),
        (
            {"kind": "omni-serial", "mode": "closed", "pose_source": "none"},
            "driver.pose_source",
            "needs poses",
        ),
        ({"kind": "udp", "max_accel": 0}, "driver.max_accel", "> 0"),
        ({"kind": "udp", "send_port": 70000}, "driver.send_port", "<= 65535"),
    ],
)
def test_driver_table_errors_name_field_value_and_what_is_allowed(
    driver: dict[str, Any], field: str, words: str
) -> None:
    with pytest.raises(ScenarioError) as err:
        _scenario(driver)
    problems = {p.field: p for p in err.value.problems}
    assert field in problems, err.value
    assert words in problems[field].message, problems[field]


def test_driver_table_round_trips_through_toml() -> None:
    from server.scenario import loads

    s = _scenario({"kind": "omni-serial", "mode": "closed", "port": "/dev/rfcomm3"})
    assert loads(s.to_toml()).driver == s.driver


# -- rosbridge -------------------------------------------------------------------------------


def test_pose_parsing() -> None:
    assert yaw(0.0, 0.0, math.sin(0.35), math.cos(0.35)) == pytest.approx(0.7)
    msg = {
        "header": {},
        "pose": {
            "position": {"x": 1, "y": 2, "z": 0},
            "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
        },
    }
    assert parse_pose(msg) == (1.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="expected a geometry_msgs/PoseStamped"):
        parse_pose({"pose": {"position": {"x": 1}}})


def test_rosbridge_ops_advertise_subscribe_publish_and_undo() -> None:
    with rig("rosbridge", INITIAL2, max_speed=0.5, max_accel=1000.0) as r:
        peer = r.peer
        ops = peer.received()
        assert [m["op"] for m in ops[:4]] == ["advertise", "advertise", "subscribe", "subscribe"]
        assert [(m["topic"], m["type"]) for m in ops[:2]] == [
            ("/robot1/cmd_vel", "geometry_msgs/Twist"),
            ("/robot2/cmd_vel", "geometry_msgs/Twist"),
        ]
        assert [(m["topic"], m["type"]) for m in ops[2:4]] == [
            ("/robot1/pose", "geometry_msgs/PoseStamped"),
            ("/robot2/pose", "geometry_msgs/PoseStamped"),
        ]
        first = ops[4:6]  # a new connection zeroes every robot first
        assert all(
            m["op"] == "publish" and m["msg"]["linear"] == {"x": 0, "y": 0, "z": 0} for m in first
        )
        np.testing.assert_allclose(r.driver.poses(), INITIAL2, atol=1e-9)
        np.testing.assert_allclose(r.driver.headings(), [0.3, -1.2], atol=1e-9)
        r.driver.step(np.array([[0.1, 0.0], [0.0, 0.2]]), 0.01)
        assert r.driver.flush(1.0)
        assert wait_for(lambda: r.robots.state()[2][1, 1] == pytest.approx(0.2))
        last = {m["topic"]: m["msg"] for m in peer.received("publish")}
        # Body frame: the world command rotated by minus each robot's heading.
        lin1, lin2 = last["/robot1/cmd_vel"]["linear"], last["/robot2/cmd_vel"]["linear"]
        assert (lin1["x"], lin1["y"]) == pytest.approx((0.1 * math.cos(0.3), -0.1 * math.sin(0.3)))
        assert (lin2["x"], lin2["y"]) == pytest.approx((0.2 * math.sin(-1.2), 0.2 * math.cos(-1.2)))
        r.driver.close()
        assert wait_for(lambda: len(peer.received("unadvertise")) == 2)
        ops = peer.received()
        assert [m["op"] for m in ops[-6:]] == [
            "publish",
            "publish",
            "unsubscribe",
            "unsubscribe",
            "unadvertise",
            "unadvertise",
        ]
        assert all(m["msg"]["linear"]["x"] == 0 for m in ops[-6:-4])


def _last_commands(r: Rig) -> FloatArray:
    """The velocities (world frame, m/s) the peer's robots are moving at."""
    return r.robots.state()[2]


@pytest.mark.parametrize("kind", KINDS)
def test_peer_that_drops_zeroes_pauses_and_resumes(kind: str) -> None:
    with rig(kind, INITIAL2, max_speed=0.5, max_accel=1000.0) as r:
        d = r.driver
        v = np.array([[0.05, 0.0], [0.0, 0.05]])
        d.step(v, 0.01)
        assert wait_for(lambda: _last_commands(r).any())
        d.events()
        r.peer.drop(0.6)
        # Link gone (rosbridge, serial) or poses gone (udp): unhealthy within the pose timeout.
        assert wait_for(lambda: not d.health().ok, 1.0)
        reason = d.health().reason
        assert reason.startswith("link lost: ") or reason.startswith("pose from robot"), reason
        t_down = time.monotonic()
        while time.monotonic() - t_down < 0.3:  # the trial's ticks go on meanwhile: zeroes
            assert not d.send(d.limit(v, 0.01)).any()
            time.sleep(0.01)
        assert not _last_commands(r).any()
        health = d.wait_ready(5.0)
        assert health.ok, health.reason
        since = time.monotonic()
        d.step(v, 0.01)
        assert wait_for(lambda: r.robots.state()[2][0, 0] == pytest.approx(0.05, abs=1e-6))
        assert r.robots.received(since)  # commands flow again
        kinds = [e.kind for e in d.events()]
        assert "unhealthy" in kinds and "healthy" in kinds
        if kind != "udp":
            assert "link-lost" in kinds and "link-restored" in kinds


@pytest.mark.parametrize("kind", KINDS)
def test_stale_poses_on_a_live_link_send_zero(kind: str) -> None:
    with rig(kind, INITIAL2, max_speed=0.5, max_accel=1000.0, pose_timeout=0.1) as r:
        d = r.driver
        v = np.array([[0.05, 0.0], [0.0, 0.05]])
        d.step(v, 0.01)
        assert wait_for(lambda: _last_commands(r).any())
        r.peer.publishing = False  # the motion capture stops; the link stays
        assert wait_for(lambda: not d.health().ok, 1.0)
        assert "s old (limit 0.1 s)" in d.health().reason
        # Without a tick the repeated command turns to zero; with ticks they are zero too.
        assert wait_for(lambda: not _last_commands(r).any(), 1.0)
        d.step(v, 0.01)
        time.sleep(0.05)
        assert not _last_commands(r).any()


# -- UDP -------------------------------------------------------------------------------------


def test_udp_datagrams() -> None:
    (one,) = encode_commands(np.array([[0.1, -0.2]]), 7, 1.5)
    assert json.loads(one) == {
        "type": "cmd",
        "v": 1,
        "seq": 7,
        "t": 1.5,
        "frame": "world",
        "robots": [{"id": 1, "vx": 0.1, "vy": -0.2}],
    }
    assert len(encode_commands(np.zeros((1200, 2)), 1, 0.0)) == 3
    poses = b'{"type": "poses", "v": 1, "robots": [{"id": 2, "x": 1, "y": 2}]}'
    assert decode_poses(poses, 2) == [(1, 1.0, 2.0, None)]
    with pytest.raises(ValueError, match=r"ids are 1\.\.2"):
        decode_poses(poses.replace(b'"id": 2', b'"id": 3'), 2)
    with pytest.raises(ValueError, match="expected"):
        decode_poses(b'{"type": "cmd"}', 2)


def test_udp_commands_reach_the_bridge() -> None:
    with rig("udp", INITIAL2, max_speed=0.5, max_accel=1000.0) as r:
        r.driver.step(np.array([[0.1, 0.0], [0.0, -0.1]]), 0.01)
        assert wait_for(lambda: r.robots.state()[2][1, 1] == pytest.approx(-0.1))
        last = r.peer.received()[-1]
        assert last["type"] == "cmd" and last["frame"] == "world"
        assert [x["id"] for x in last["robots"]] == [1, 2]
        assert isinstance(r.driver, UdpDriver)
        assert r.driver.address[0] == "127.0.0.1"


def test_udp_listen_port_in_use_names_it() -> None:
    with rig("udp", INITIAL2) as r:
        port = r.driver.address[1]
        with pytest.raises(OSError, match=f"127.0.0.1:{port}"):
            UdpDriver(2, listen_port=port)


# -- serial ----------------------------------------------------------------------------------


def test_serial_frames_carry_the_inverse_kinematics() -> None:
    with rig("omni-serial", INITIAL2, max_speed=0.5, max_accel=1000.0) as r:
        v = np.array([[0.1, 0.05], [-0.02, 0.0]])
        r.driver.step(v, 0.01)
        assert r.driver.flush(1.0)
        assert wait_for(lambda: r.robots.state()[2][0, 0] == pytest.approx(0.1, abs=1e-6))
        frames = [f for f in r.peer.received() if f.kind == KIND_WHEELS]
        last = {f.robot: f.values for f in frames}
        angles, wr, br = WHEELS
        for i, heading in enumerate((0.3, -1.2)):
            want = inverse(v[i], 0.0, heading, angles, wr, br)
            np.testing.assert_allclose(last[i + 1], want, rtol=1e-6)
        np.testing.assert_allclose(r.robots.state()[2], v, atol=1e-6)


def test_serial_port_missing_says_so() -> None:
    with OmniSerialDriver(2, "/nonexistent/rfcomm9", require_poses=False) as d:
        assert wait_for(lambda: "rfcomm9" in d.health().reason, 2.0)
        assert d.health().reason.startswith("link lost: ")


# -- latency and closed-mode trials ----------------------------------------------------------

#: The longest wait for one command to reach a peer (s): a bound for a loaded machine (a
#: serial peer behind a pty, at nice 19 beside other suites, once took more than 1 s), not a
#: latency target; the latency is measured and recorded, never asserted (no timed tests).
RECEIPT_WAIT = 10.0


def _first_receipt(r: Rig, robot: int, vx: float, since: float) -> tuple[float, ...]:
    """The first command the peer's robot index ``robot`` received after ``since`` with
    world-frame vx = ``vx`` (m/s); waits at most RECEIPT_WAIT s."""

    def found() -> list[tuple[float, int, float, float]]:
        return [e for e in r.robots.received(since) if e[1] == robot and abs(e[2] - vx) < 1e-5]

    assert wait_for(lambda: bool(found()), RECEIPT_WAIT), f"no command vx = {vx} at robot {robot}"
    return found()[0]


@pytest.mark.parametrize("kind", KINDS)
def test_every_command_reaches_the_peer_and_its_latency_is_recorded(
    kind: str, record_property: Callable[[str, object], None]
) -> None:
    """Each of 60 commands reaches the peer's robot with its own value (_first_receipt
    fails otherwise); the latency and step() cost are recorded (benchmarks judge them)."""
    with rig(kind, INITIAL2, max_speed=0.5, max_accel=1000.0) as r:
        latencies, costs = [], []
        for k in range(60):
            v = np.array([[0.01 + 0.001 * k, 0.0], [0.0, 0.0]])
            t0 = time.monotonic()
            r.driver.step(v, 0.01)
            costs.append(time.monotonic() - t0)
            hit = _first_receipt(r, 0, float(v[0, 0]), t0)
            latencies.append(hit[0] - t0)
            time.sleep(0.005)
        median = statistics.median(latencies)
        record_property("latency_median_ms", round(median * 1e3, 3))
        record_property("step_median_us", round(statistics.median(costs) * 1e6, 1))
        print(
            f"{kind}: command-to-peer latency median {median * 1e3:.2f} ms, "
            f"p90 {np.percentile(latencies, 90) * 1e3:.2f} ms; "
            f"step() median {statistics.median(costs) * 1e6:.0f} us"
        )


def _closed_scenario(kind: str) -> Scenario:
    return Scenario.parse(
        {
            "name": "closed-loop-test",
            "robots": {
                "count": 3,
                "initial": [1.0, 1.0],
                "accessible": [2],
                "offsets": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]],
            },
            "graph": {"a": 3.0, "b": 1.0},
            "channel": {"kind": "scattering", "delay": 0.1},
            "reference": {"position": [0.75, 0.8], "tolerance": 0.05},
            "sim": {"dt": 0.02, "plant": "kinematic"},
            "operator": {"gain": 1.5, "vmax": 0.3},
            "driver": {"kind": kind, "mode": "closed"},
        }
    )


#: Most separate unhealthy runs (stalls of the peer's thread) a closed trial may see.
STALLS = 3


def _episodes(ok: list[bool]) -> int:
    """The number of runs of consecutive unhealthy ticks in ``ok``."""
    return sum(1 for i, x in enumerate(ok) if not x and (i == 0 or ok[i - 1]))


def test_episodes_counts_runs_of_unhealthy_ticks() -> None:
    assert _episodes([True, True]) == 0
    assert _episodes([False, False, True, False, True, True, False]) == 3
    assert _episodes([True, False, False, False]) == 1


@pytest.mark.parametrize("kind", KINDS)
def test_closed_trial_reaches_the_reference_with_the_peers_robots(kind: str) -> None:
    s = _closed_scenario(kind)
    assert s.driver is not None
    eta0 = np.array(s.initial_list()) + np.array(s.offset_list())
    d = s.driver
    with rig(
        kind, eta0, max_speed=d.max_speed, max_accel=d.max_accel, pose_timeout=d.pose_timeout
    ) as r:
        sim = Simulation(s, plant=r.driver)
        op = Proportional(s.operator.gain, s.operator.vmax, s.sim.dt)
        q_r = np.array(s.reference.position)
        h = s.sim.dt
        deadline = time.monotonic()
        inside_since: float | None = None
        health: list[Health] = []
        for _ in range(int(15.0 / h)):
            sim.step(op.command(sim.t, sim.z_view, q_r))
            health.append(r.driver.health())
            far = np.linalg.norm(sim.q - q_r, axis=1).max()
            if far < s.reference.tolerance:
                inside_since = sim.t if inside_since is None else inside_since
                if sim.t - inside_since > 0.5:
                    break
            else:
                inside_since = None
            deadline += h
            time.sleep(max(0.0, deadline - time.monotonic()))
        assert inside_since is not None and sim.t - inside_since > 0.5, (
            f"{kind}: q still {np.linalg.norm(sim.q - q_r, axis=1).max():.3f} m from q_r "
            f"after {sim.t:.1f} s"
        )
        true_q = r.robots.state()[0] - np.array(s.offset_list())
        assert np.linalg.norm(true_q - q_r, axis=1).max() < 2 * s.reference.tolerance
        # A loaded machine (CI) can stall the peer's thread for longer than the pose timeout:
        # that is the pose-age rule doing its job (tests/test_base.py checks it on a clock),
        # not a broken link. What must hold: no other reason, few stalls, healthy at the end.
        bad = [x.reason for x in health if not x.ok]
        assert all(" s old (limit " in why for why in bad), bad
        assert _episodes([x.ok for x in health]) <= STALLS, bad
        assert health[-1].ok, bad
        print(f"{kind}: closed trial reached q_r at t = {inside_since:.2f} s")


# -- the factory (server.drivers.make_driver): what each [driver] table builds ----------------


class Built:
    """Stands in for a driver class: records what the factory passed it."""

    def __init__(self, count: int, *args: Any, **kwargs: Any) -> None:
        self.count, self.args, self.kwargs = count, args, kwargs


def _built(monkeypatch: pytest.MonkeyPatch, table: dict[str, Any], **extra: Any) -> Built:
    from server.drivers import make_driver, omni_serial, rosbridge, udp

    for module, name in (
        (rosbridge, "RosbridgeDriver"),
        (udp, "UdpDriver"),
        (omni_serial, "OmniSerialDriver"),
    ):
        monkeypatch.setattr(module, name, Built)
    built = make_driver(_scenario(table, **extra))
    assert isinstance(built, Built)
    return built


LIMITS = {"max_speed": 0.25, "max_accel": 0.75, "pose_timeout": 0.3, "command_timeout": 0.4}
ROBOTS3 = {
    "count": 3,
    "initial": [1.0, 1.0],
    "accessible": [1],
    "offsets": [[0.2, 0.0], [0.0, 0.2], [-0.2, 0.0]],
}
ETA3 = [[1.2, 1.0], [1.0, 1.2], [0.8, 1.0]]


@pytest.mark.parametrize(
    ("table", "require"),
    [
        ({"mode": "closed", "cmd_frame": "world"}, True),
        ({"mode": "mirror", "cmd_frame": "body"}, True),  # headings come from the poses
        ({"mode": "mirror", "cmd_frame": "world", "pose_topic": None}, False),
    ],
)
def test_make_driver_builds_a_rosbridge_driver_from_its_table(
    monkeypatch: pytest.MonkeyPatch, table: dict[str, Any], require: bool
) -> None:
    full = {
        "kind": "rosbridge",
        "url": "ws://10.0.0.2:9090",
        "cmd_topic": "/r{i}/cmd",
        **LIMITS,
        **table,
    }
    b = _built(
        monkeypatch,
        full,
        robots=ROBOTS3,
        obstacles=[{"kind": "circle", "center": [3.0, 2.0], "radius": 0.1}],
    )
    initial = b.kwargs.pop("initial")
    np.testing.assert_array_equal(initial, ETA3)
    assert initial.dtype == np.float64
    assert (b.count, b.args) == (3, ())
    assert b.kwargs == {
        "url": "ws://10.0.0.2:9090",
        "cmd_topic": "/r{i}/cmd",
        "pose_topic": table.get("pose_topic", "/robot{i}/pose"),
        "cmd_frame": table["cmd_frame"],
        "require_poses": require,
        "n_obstacles": 1,
        **LIMITS,
    }


@pytest.mark.parametrize(("mode", "require"), [("closed", True), ("mirror", False)])
def test_make_driver_builds_a_udp_driver_from_its_table(
    monkeypatch: pytest.MonkeyPatch, mode: str, require: bool
) -> None:
    table = {
        "kind": "udp",
        "mode": mode,
        "host": "10.0.0.5",
        "send_port": 7000,
        "listen_host": "0.0.0.0",
        "listen_port": 7001,
        **LIMITS,
    }
    b = _built(monkeypatch, table, robots=ROBOTS3)
    assert (b.count, b.args) == (3, ())
    np.testing.assert_array_equal(b.kwargs.pop("initial"), ETA3)
    assert b.kwargs == {
        "host": "10.0.0.5",
        "send_port": 7000,
        "listen_host": "0.0.0.0",
        "listen_port": 7001,
        "require_poses": require,
        "n_obstacles": 0,
        **LIMITS,
    }


@pytest.mark.parametrize(
    ("mode", "source", "require"),
    [("closed", "serial", True), ("mirror", "udp", True), ("mirror", "none", False)],
)
def test_make_driver_builds_an_omni_serial_driver_from_its_table(
    monkeypatch: pytest.MonkeyPatch, mode: str, source: str, require: bool
) -> None:
    table = {
        "kind": "omni-serial",
        "mode": mode,
        "pose_source": source,
        "port": "/dev/rfcomm3",
        "baud": 57600,
        "wheel_angles": [0.0, 90.0, 180.0, 270.0],
        "wheel_radius": 0.03,
        "base_radius": 0.08,
        "listen_host": "0.0.0.0",
        "listen_port": 7002,
        **LIMITS,
    }
    b = _built(monkeypatch, table, robots=ROBOTS3)
    assert (b.count, b.args) == (3, ())
    np.testing.assert_array_equal(b.kwargs.pop("initial"), ETA3)
    angles = b.kwargs.pop("wheel_angles")
    np.testing.assert_allclose(angles, [0.0, math.pi / 2, math.pi, 3 * math.pi / 2], rtol=1e-15)
    assert b.kwargs == {
        "port": "/dev/rfcomm3",
        "baud": 57600,
        "wheel_radius": 0.03,
        "base_radius": 0.08,
        "pose_source": source,
        "listen_host": "0.0.0.0",
        "listen_port": 7002,
        "require_poses": require,
        "n_obstacles": 0,
        **LIMITS,
    }


def test_make_driver_needs_a_driver_table() -> None:
    from server.drivers import make_driver

    with pytest.raises(
        ValueError, match=r"^the scenario has no \[driver\] table: add one, e.g. kind = 'udp'$"
    ):
        make_driver(_scenario(None))


def test_initial_poses_are_the_start_plus_the_offsets() -> None:
    from server.drivers import initial_poses

    s = _scenario(
        None,
        robots={
            "count": 2,
            "initial": [[1.0, 2.0], [3.0, 1.5]],
            "accessible": [1],
            "offsets": [[0.25, 0.0], [0.0, -0.5]],
        },
    )
    eta = initial_poses(s)
    assert eta.dtype == np.float64
    assert eta.tolist() == [[1.25, 2.0], [3.0, 1.0]]


def test_a_mirror_whose_driver_fails_to_start_closes_its_simulation(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import server.drivers as drivers
    import server.simulation as simulation

    closed: list[str] = []

    class Sim(KinematicPlant):
        def close(self) -> None:
            closed.append("sim")

    def no_driver(s: Scenario) -> Driver:
        raise OSError("udp listen port 9871 is in use")

    monkeypatch.setattr(simulation, "make_plant", lambda s: Sim(np.zeros((6, 2))))
    monkeypatch.setattr(drivers, "make_driver", no_driver)
    with pytest.raises(OSError, match="in use"):
        make_plant_for(_scenario({"kind": "udp", "mode": "mirror"}))
    assert closed == ["sim"]
