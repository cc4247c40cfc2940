"""The ``omni-serial`` driver's frames: wheel speeds out, poses in, over a byte stream.

:func:`encode` and :func:`decode` turn one frame into bytes and back, :class:`FrameDecoder`
reads frames from a serial stream, resynchronising after noise; each refusal says what was
expected. The driver that sends and reads them is server/drivers/omni_serial.py, which
re-exports these names.

The frame (little-endian; one per robot per command)::

    offset  size  field
    0       1     header 0xA5
    1       1     kind: 0x57 'W' wheel speeds (host -> robot), 0x50 'P' pose (robot -> host)
    2       1     robot id, 1..255
    3       1     m, the number of float32 values that follow (W: wheels; P: 3)
    4       4m    values, IEEE 754 float32 (W: rad/s per wheel, in wheel_angles' order;
                  P: x (m), y (m), heading (rad))
    4+4m    1     CRC-8 (polynomial 0x07, initial 0x00, not reflected) of bytes 1 .. 3+4m

A 3-wheel command is 17 bytes: six robots take 102 bytes, 8.9 ms at 115200 baud.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

HEADER = 0xA5
KIND_WHEELS = 0x57  # 'W'
KIND_POSE = 0x50  # 'P'
KINDS = (KIND_WHEELS, KIND_POSE)
#: Most float32 values one frame may carry (a decoder refuses longer length fields).
MAX_VALUES = 16
#: Bytes of a frame around its values: header, kind, id, m, CRC.
OVERHEAD = 5


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def crc8(data: bytes | bytearray | memoryview) -> int:
    """CRC-8 (polynomial 0x07, initial 0, not reflected; the SMBus PEC) of ``data``."""
    crc = 0
    for byte in bytes(data):
        crc = _CRC8[crc ^ byte]
    return crc


class FrameError(ValueError):
    """Bytes that are not a valid frame; the message says what was expected."""


@dataclass(frozen=True, slots=True)
class Frame:
    """A decoded frame: kind (``KIND_WHEELS`` or ``KIND_POSE``), robot id (1-based) and its
    float32 values (rad/s per wheel, or x m, y m, heading rad)."""

    kind: int
    robot: int
    values: tuple[float, ...]


def encode(kind: int, robot: int, values: Sequence[float]) -> bytes:
    """One frame; ValueError for an unknown kind, an id outside 1..255, more than
    ``MAX_VALUES`` values or a non-finite value."""
    if kind not in KINDS:
        raise ValueError(f"frame kind must be 0x57 (W) or 0x50 (P), got {kind:#04x}")
    if not 1 <= robot <= 255:
        raise ValueError(f"robot id must be 1..255, got {robot}")
    if not 1 <= len(values) <= MAX_VALUES:
        raise ValueError(f"a frame carries 1..{MAX_VALUES} values, got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"frame values must be finite, got {list(values)}")
    body = struct.pack(f"<BBB{len(values)}f", kind, robot, len(values), *values)
    return bytes((HEADER,)) + body + bytes((crc8(body),))


def encode_wheels(robot: int, speeds: Sequence[float]) -> bytes:
    """A 'W' frame: wheel angular velocities (rad/s) for robot ``robot`` (1-based)."""
    return encode(KIND_WHEELS, robot, speeds)


def encode_pose(robot: int, x: float, y: float, heading: float) -> bytes:
    """A 'P' frame: robot ``robot``'s pose, x and y (m), heading (rad)."""
    return encode(KIND_POSE, robot, (x, y, heading))


def decode(data: bytes | bytearray) -> Frame:
    """Exactly one frame from ``data``; FrameError saying what is wrong otherwise."""
    if len(data) < OVERHEAD + 4:
        raise FrameError(f"a frame has at least {OVERHEAD + 4} bytes, got {len(data)}")
    if data[0] != HEADER:
        raise FrameError(f"a frame starts with 0xa5, got {data[0]:#04x}")
    kind, robot, m = data[1], data[2], data[3]
    if kind not in KINDS:
        raise FrameError(f"frame kind must be 0x57 (W) or 0x50 (P), got {kind:#04x}")
    if not 1 <= m <= MAX_VALUES:
        raise FrameError(f"a frame carries 1..{MAX_VALUES} values, its length byte says {m}")
    if len(data) != OVERHEAD + 4 * m:
        raise FrameError(f"a frame with {m} values has {OVERHEAD + 4 * m} bytes, got {len(data)}")
    want = crc8(data[1:-1])
    if data[-1] != want:
        raise FrameError(f"bad checksum: expected {want:#04x}, got {data[-1]:#04x}")
    values = struct.unpack_from(f"<{m}f", data, 4)
    return Frame(kind, robot, tuple(float(v) for v in values))


class FrameDecoder:
    """Frames from a byte stream, resynchronising on the header after noise or a bad
    checksum. ``errors`` counts the frames refused."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.errors = 0

    def feed(self, data: bytes) -> list[Frame]:
        """Add bytes; return every complete valid frame they finish."""
        buf = self._buf
        buf.extend(data)
        out: list[Frame] = []
        while True:
            start = buf.find(HEADER)
            if start < 0:
                buf.clear()
                return out
            if start:
                del buf[:start]
            if len(buf) < 4:
                return out
            m = buf[3]
            if buf[1] not in KINDS or not 1 <= m <= MAX_VALUES:
                self.errors += 1
                del buf[:1]
                continue
            size = OVERHEAD + 4 * m
            if len(buf) < size:
                return out
            try:
                out.append(decode(bytes(buf[:size])))
            except FrameError:
                self.errors += 1
                del buf[:1]
                continue
            del buf[:size]
