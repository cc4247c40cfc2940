"""The ``omni-serial`` driver's frames (server.drivers.omniframes) byte for byte: the CRC,
the layout, every refusal of the encoder and the decoder, and the stream decoder's
resynchronising. tests/test_omni_serial.py runs the driver that writes and reads them."""

from __future__ import annotations

import math
import struct

import pytest

from server.drivers.omniframes import (
    KIND_POSE,
    KIND_WHEELS,
    FrameDecoder,
    FrameError,
    crc8,
    decode,
    encode,
    encode_pose,
    encode_wheels,
)


def test_crc8_is_the_smbus_crc() -> None:
    assert crc8(b"") == 0
    assert crc8(b"\x01") == 0x07  # the polynomial itself
    assert crc8(b"\x80") == 0x89
    assert crc8(bytearray(b"123456789")) == crc8(memoryview(b"123456789")) == 0xF4


def test_a_frame_is_header_kind_id_count_floats_and_crc() -> None:
    f = encode_wheels(3, [1.0, -2.0])
    body = bytes([0x57, 3, 2]) + struct.pack("<2f", 1.0, -2.0)
    assert f == b"\xa5" + body + bytes([crc8(body)])
    assert encode_pose(7, 1.5, -0.5, 0.25) == encode(KIND_POSE, 7, (1.5, -0.5, 0.25))
    assert encode(KIND_WHEELS, 255, [0.0] * 16)[3] == 16


@pytest.mark.parametrize(
    ("kind", "robot", "values", "message"),
    [
        (0x41, 1, [1.0], "frame kind must be 0x57 (W) or 0x50 (P), got 0x41"),
        (KIND_WHEELS, 0, [1.0], "robot id must be 1..255, got 0"),
        (KIND_WHEELS, 256, [1.0], "robot id must be 1..255, got 256"),
        (KIND_WHEELS, 1, [], "a frame carries 1..16 values, got 0"),
        (KIND_WHEELS, 1, [0.0] * 17, "a frame carries 1..16 values, got 17"),
        (KIND_POSE, 1, [1.0, math.inf], "frame values must be finite, got [1.0, inf]"),
    ],
)
def test_encode_refuses_what_a_frame_cannot_carry_saying_why(
    kind: int, robot: int, values: list[float], message: str
) -> None:
    with pytest.raises(ValueError) as err:
        encode(kind, robot, values)
    assert str(err.value) == message


def _frame(kind: int, robot: int, m: int, values: bytes) -> bytes:
    body = bytes([kind, robot, m]) + values
    return b"\xa5" + body + bytes([crc8(body)])


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\xa5\x57", "a frame has at least 9 bytes, got 2"),
        (b"\x00" + encode_wheels(1, [1.0])[1:], "a frame starts with 0xa5, got 0x00"),
        (_frame(0x41, 1, 1, bytes(4)), "frame kind must be 0x57 (W) or 0x50 (P), got 0x41"),
        (_frame(0x57, 1, 0, bytes(4)), "a frame carries 1..16 values, its length byte says 0"),
        (_frame(0x57, 1, 17, bytes(4)), "a frame carries 1..16 values, its length byte says 17"),
        (encode_wheels(1, [1.0, 2.0])[:-1], "a frame with 2 values has 13 bytes, got 12"),
        (encode_wheels(1, [1.0]) + b"\x00", "a frame with 1 values has 9 bytes, got 10"),
    ],
)
def test_decode_refuses_what_is_not_one_frame_saying_why(data: bytes, message: str) -> None:
    with pytest.raises(FrameError) as err:
        decode(data)
    assert str(err.value) == message


def test_decode_checks_the_crc_naming_both() -> None:
    f = bytearray(encode_pose(2, 1.0, 2.0, 3.0))
    want = f[-1]
    f[-1] ^= 0x5A
    with pytest.raises(FrameError) as err:
        decode(bytes(f))
    assert str(err.value) == f"bad checksum: expected {want:#04x}, got {f[-1]:#04x}"
    full = decode(encode(KIND_WHEELS, 9, [float(k) for k in range(16)]))
    assert full.values == tuple(float(k) for k in range(16))  # MAX_VALUES values fit
    frame = decode(encode_wheels(255, [0.5, -0.25, 16.0]))
    assert (frame.kind, frame.robot, frame.values) == (KIND_WHEELS, 255, (0.5, -0.25, 16.0))
    assert all(type(v) is float for v in frame.values)


def test_the_stream_decoder_keeps_a_frame_split_over_reads() -> None:
    d = FrameDecoder()
    f = encode_pose(4, 1.0, 2.0, 0.5)
    assert d.feed(f[:3]) == [] and d.feed(f[3:10]) == []
    (frame,) = d.feed(f[10:] + f[:1])
    assert frame.robot == 4 and frame.values == (1.0, 2.0, 0.5)
    (again,) = d.feed(f[1:])
    assert again == frame and d.errors == 0


def test_the_stream_decoder_takes_the_longest_frame() -> None:
    d = FrameDecoder()
    (frame,) = d.feed(encode(KIND_POSE, 2, [0.5] * 16))
    assert len(frame.values) == 16 and d.errors == 0


def test_a_header_with_a_bad_kind_does_not_hold_back_the_next_frame() -> None:
    d = FrameDecoder()
    # 0xa5, an unknown kind, and a length byte that would mean 5 values (25 bytes): not a
    # frame, so the valid frame right after it comes out at once.
    frames = d.feed(b"\xa5\x41\x01\x05" + encode_wheels(3, [1.0]))
    assert [f.robot for f in frames] == [3] and d.errors == 1


def test_the_stream_decoder_drops_noise_and_counts_each_refused_frame() -> None:
    d = FrameDecoder()
    assert d.feed(b"\x00\x01\x02") == [] and d.errors == 0  # noise without a header
    good = encode_wheels(1, [1.0])
    bad_kind = _frame(0x41, 1, 1, bytes(4))
    bad_count = _frame(0x57, 1, 0, b"")
    bad_crc = bytearray(encode_wheels(2, [2.0]))
    bad_crc[-1] ^= 1
    frames = d.feed(bad_kind + bad_count + bytes(bad_crc) + good)
    assert [f.robot for f in frames] == [1]
    assert d.errors == 3


def test_the_crc_table_gives_the_published_check_value() -> None:
    # The table is built at import; build it again here, where a test can see it, and run
    # CRC-8/SMBUS's published check ("123456789" -> 0xF4) and its first entries through it.
    from server.drivers.omniframes import _crc8_table

    table = _crc8_table()
    assert len(table) == 256 and all(0 <= v <= 0xFF for v in table)
    crc = 0
    for byte in b"123456789":
        crc = table[crc ^ byte]
    assert crc == 0xF4
    assert table[:4] == (0x00, 0x07, 0x0E, 0x09) and table[0x80] == 0x89 and table[0xFF] == 0xF3
