"""The ``omni-serial`` driver (server.drivers.omni_serial), in process: the wheel kinematics,
every refusal, and the driver on pyserial's ``loop://`` port (what it writes comes back to
it) or with poses by UDP; every wait bounded, a fraction of a second. Its frames byte for
byte are tests/test_omniframes.py; tests/test_drivers.py runs it against the serial peer on
a pseudo-terminal."""

from __future__ import annotations

import json
import math
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from server.drivers.omni_serial import (
    DEFAULT_WHEEL_ANGLES,
    KIND_POSE,
    KIND_WHEELS,
    READ_TIMEOUT,
    WRITE_TIMEOUT,
    FrameDecoder,
    OmniSerialDriver,
    encode,
    encode_pose,
    encode_wheels,
    forward,
    inverse,
    inverse_many,
    wheel_matrix,
)

THREE = DEFAULT_WHEEL_ANGLES


def wait_for(condition: Callable[[], bool], timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.002)
    return condition()


# -- kinematics ---------------------------------------------------------------------------------


def test_the_wheel_matrix_rows_are_minus_sine_cosine_and_the_base_radius() -> None:
    j = wheel_matrix((0.0, math.pi / 2, math.pi, 3 * math.pi / 2), 0.5, 0.25)
    np.testing.assert_allclose(
        j, [[0, 2, 0.5], [-2, 0, 0.5], [0, -2, 0.5], [2, 0, 0.5]], atol=1e-15
    )
    assert j.shape == (4, 3) and j.dtype == np.float64


@pytest.mark.parametrize(
    ("angles", "r", "big_r", "message"),
    [
        ((0.0, 1.0), 0.02, 0.05, "wheel_angles: 3 or 4 angles (rad), got [0.0, 1.0]"),
        (
            (0.0,) * 5,
            0.02,
            0.05,
            "wheel_angles: 3 or 4 angles (rad), got [0.0, 0.0, 0.0, 0.0, 0.0]",
        ),
        (((0.0, 1.0, 2.0),), 0.02, 0.05, "wheel_angles: 3 or 4 angles (rad), got [0.0, 1.0, 2.0]"),
        (THREE, 0.0, 0.05, "wheel_radius and base_radius must be > 0 (m), got 0.0, 0.05"),
        (THREE, 0.02, -1.0, "wheel_radius and base_radius must be > 0 (m), got 0.02, -1.0"),
        (THREE, 0.02, 0.0, "wheel_radius and base_radius must be > 0 (m), got 0.02, 0.0"),
        (
            (0.1, 0.1 + math.pi, 0.1 + 2 * math.pi),
            0.02,
            0.05,
            "wheels at [5.73, 185.73, 365.73] degrees cannot move the base in every direction "
            "(the wheel matrix has rank < 3)",
        ),
        (
            (0.0, math.pi, 2 * math.pi),
            0.02,
            0.05,
            "wheels at [0.0, 180.0, 360.0] degrees cannot move the base in every direction "
            "(the wheel matrix has rank < 3)",
        ),
    ],
)
def test_a_bad_wheel_layout_is_refused_saying_why(
    angles: tuple[float, ...], r: float, big_r: float, message: str
) -> None:
    with pytest.raises(ValueError) as err:
        wheel_matrix(angles, r, big_r)  # type: ignore[arg-type]
    assert str(err.value) == message


def test_a_turning_base_adds_r_omega_to_every_wheel() -> None:
    w = inverse(np.array([0.1, 0.0]), 0.5, 0.0, THREE, 0.02, 0.1)
    still = inverse(np.array([0.1, 0.0]), 0.0, 0.0, THREE, 0.02, 0.1)
    np.testing.assert_allclose(w - still, 0.5 * 0.1 / 0.02)


def test_forward_of_four_wheels_is_the_least_squares_motion() -> None:
    four = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)
    w = np.array([1.0, 2.0, 3.0, 4.0])  # not a rigid motion: the nearest one
    v, omega = forward(w, 0.0, four, 0.5, 0.25)
    j = wheel_matrix(four, 0.5, 0.25)
    best = np.linalg.lstsq(j, w, rcond=None)[0]
    np.testing.assert_allclose([*v, omega], best, atol=1e-12)
    assert isinstance(omega, float)
    v2, _ = forward(w, math.pi / 2, four, 0.5, 0.25)  # turned a quarter: v turned with it
    np.testing.assert_allclose(v2, [-v[1], v[0]], atol=1e-12)


def test_forward_refuses_a_wheel_count_that_is_not_the_bases() -> None:
    with pytest.raises(ValueError) as err:
        forward(np.zeros(4), 0.0, THREE, 0.02, 0.05)
    assert str(err.value) == "wheel_speeds: expected shape (3,) (rad/s), got (4,)"


def test_inverse_many_rotates_each_robot_by_its_own_heading() -> None:
    j = wheel_matrix(THREE, 0.02, 0.05)
    v = np.array([[0.1, 0.0], [0.1, 0.0]])
    out = inverse_many(v, np.array([0.0, math.pi / 2]), j)
    np.testing.assert_allclose(out[0], inverse(v[0], 0.0, 0.0, THREE, 0.02, 0.05), atol=1e-12)
    np.testing.assert_allclose(
        out[1], inverse(np.array([0.0, -0.1]), 0.0, 0.0, THREE, 0.02, 0.05), atol=1e-12
    )


# -- the driver on loop:// ------------------------------------------------------------------------


def test_settings_that_a_frame_cannot_carry_are_refused() -> None:
    with pytest.raises(ValueError) as err:
        OmniSerialDriver(1, "loop://", pose_source="camera")
    assert str(err.value) == "pose_source must be 'serial', 'udp' or 'none', got 'camera'"
    with pytest.raises(ValueError) as err:
        OmniSerialDriver(256, "loop://")
    assert str(err.value) == "omni-serial frames carry robot ids 1..255, got 256 robots"
    OmniSerialDriver(255, "loop://", require_poses=False).close()


def _frames_written(d: OmniSerialDriver) -> list[tuple[int, tuple[float, ...]]]:
    ser = d._ser
    assert ser is not None
    dec = FrameDecoder()
    return [
        (f.robot, f.values) for f in dec.feed(ser.read(ser.in_waiting)) if f.kind == KIND_WHEELS
    ]


def test_the_driver_writes_zero_first_then_each_command_as_wheel_speeds() -> None:
    with OmniSerialDriver(
        2,
        "loop://",
        pose_source="none",
        require_poses=False,
        max_accel=1e6,
        keepalive=10.0,
        wheel_radius=0.5,
        base_radius=0.25,
        baud=57600,
    ) as d:
        assert wait_for(lambda: d.health().link)
        (up,) = [e for e in d.events() if e.kind == "link-restored"]
        assert up.message == "omni-serial link up: loop:// open at 57600 baud"
        assert wait_for(lambda: d._ser is not None and d._ser.in_waiting >= 2 * 17)
        zeros = _frames_written(d)  # the port opens with zero for every robot
        assert zeros[:2] == [(1, (0.0, 0.0, 0.0)), (2, (0.0, 0.0, 0.0))]
        assert all(values == (0.0, 0.0, 0.0) for _, values in zeros)
        v = np.array([[0.25, 0.0], [0.0, -0.125]])
        d.step(v, 0.02)
        assert d.flush(1.0)
        written = _frames_written(d)
        want = inverse_many(v, np.zeros(2), d.j)
        assert [r for r, _ in written] == [1, 2]
        for (_, got), row in zip(written, want, strict=True):
            np.testing.assert_allclose(got, row, rtol=1e-7)
        assert d.frames(v) == b"".join(
            encode_wheels(i + 1, row) for i, row in enumerate(want.tolist())
        )
        assert repr(d) == "OmniSerialDriver(count=2, port='loop://', baud=57600)"
        ser = d._ser
        assert ser is not None and ser.baudrate == 57600
        assert (ser.timeout, ser.write_timeout) == (READ_TIMEOUT, WRITE_TIMEOUT)
        assert d.bad_frames == 0
        assert d.pose_address is None
        assert d.wheel_angles == THREE and d.pose_source == "none"


def test_pose_frames_on_the_port_are_the_measured_poses_and_headings() -> None:
    with OmniSerialDriver(2, "loop://", max_accel=1e6) as d:
        assert wait_for(lambda: d._ser is not None)
        ser = d._ser
        assert ser is not None
        ser.write(
            b"\x00junk"
            + encode_pose(2, 1.5, 0.75, 0.5)
            + encode(KIND_POSE, 1, (9.0, 9.0))  # two values: not a pose
            + encode_pose(9, 1.0, 1.0, 0.0)  # no such robot
            + encode_pose(1, 1.0, 2.0, -0.25)
        )
        assert wait_for(lambda: d.health().ok)
        np.testing.assert_allclose(d.poses(), [[1.0, 2.0], [1.5, 0.75]], rtol=1e-7)
        np.testing.assert_allclose(d.headings(), [-0.25, 0.5], rtol=1e-7)
        bad = bytearray(encode_pose(1, 0.0, 0.0, 0.0))
        bad[-1] ^= 1
        ser.write(bytes(bad))
        assert wait_for(lambda: d.bad_frames == 1)
        # Commands are turned by the measured headings.
        v = np.array([[0.1, 0.0], [0.0, 0.1]])
        assert d.frames(v) == b"".join(
            encode_wheels(i + 1, row)
            for i, row in enumerate(inverse_many(v, d.headings(), d.j).tolist())
        )


def test_poses_can_come_by_udp_from_a_tracker() -> None:
    with OmniSerialDriver(1, "loop://", pose_source="udp") as d:
        addr = d.pose_address
        assert addr is not None and addr[0] == "127.0.0.1"
        assert addr[1] >= 1024  # by default any free port
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            poses = {
                "type": "poses",
                "v": 1,
                "robots": [{"id": 1, "x": 2.0, "y": 1.0, "theta": 0.5}],
            }
            tx.sendto(json.dumps(poses).encode(), addr)
            assert wait_for(lambda: d.health().ok)
        assert d.poses().tolist() == [[2.0, 1.0]] and d.headings().tolist() == [0.5]
    assert d._listener is not None and d._listener.sock.fileno() == -1  # released


@pytest.mark.parametrize(
    ("port", "starts"),
    [
        ("/nonexistent/rfcomm9", "link lost: [Errno 2] could not open port /nonexistent/rfcomm9"),
        ("bogus://x", "link lost: bogus://x: "),
    ],
)
def test_a_port_that_will_not_open_is_a_lost_link_naming_it(port: str, starts: str) -> None:
    with OmniSerialDriver(1, port, require_poses=False) as d:
        assert wait_for(lambda: d.health().reason != "link lost: not connected yet")
        assert d.health().reason.startswith(starts), d.health().reason


def test_a_port_that_fails_is_dropped_and_opened_again() -> None:
    with OmniSerialDriver(
        1, "loop://", pose_source="none", require_poses=False, keepalive=0.01
    ) as d:
        assert wait_for(lambda: d.health().link)
        d.events()
        first = d._ser
        assert first is not None
        first.close()  # the link vanishes under the writer
        assert wait_for(lambda: d._ser is not None and d._ser is not first and d.health().link)
        events = [(e.kind, e.message) for e in d.events()]
        lost = [m for k, m in events if k == "link-lost"]
        assert lost and lost[0].startswith("omni-serial link lost: write to loop:// failed: ")
        assert ("link-restored", "omni-serial link up: loop:// open at 115200 baud") in events


def test_close_writes_zero_last_and_closes_the_port() -> None:
    with OmniSerialDriver(
        1, "loop://", pose_source="none", require_poses=False, max_accel=1e6
    ) as d:
        assert wait_for(lambda: d.health().link)
        d.step(np.array([[0.2, 0.0]]), 0.02)
        assert d.flush(1.0)
        ser = d._ser
        assert ser is not None
    assert d._ser is None and not ser.is_open
