"""Helpers of the browser tests: screenshot pixels, the field's metres-to-pixels map."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.image import imread

#: Colours of web/js/field.js.
RED = "#d62728"
BLUE = "#1f4fd1"
ROBOT = "#5f6b7a"


def image(png: bytes) -> np.ndarray:
    """A screenshot as an array of shape (height, width, 3), values 0-255."""
    img: np.ndarray = (imread(io.BytesIO(png), format="png")[..., :3] * 255).round()
    return img.astype(int)


def pixel(png: bytes, x: float, y: float) -> tuple[int, int, int]:
    """The RGB colour of a screenshot's pixel (x right, y down, CSS px at scale 1)."""
    r, g, b = image(png)[round(y), round(x)]
    return int(r), int(g), int(b)


def near(colour: tuple[int, int, int], target: str, tol: int = 30) -> bool:
    """Whether an RGB colour is within ``tol`` per channel of a ``#rrggbb`` one."""
    t = tuple(int(target[i : i + 2], 16) for i in (1, 3, 5))
    return all(abs(a - b) <= tol for a, b in zip(colour, t, strict=True))


def count_near(png: bytes, target: str, tol: int = 12) -> int:
    """How many pixels of a screenshot are within ``tol`` per channel of a colour."""
    t = np.array([int(target[i : i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(image(png) - t) <= tol).all(axis=2).sum())


def field_pixel(
    box: tuple[float, float, float, float],
    field: tuple[float, float],
    margin: float,
    p: tuple[float, float],
) -> tuple[float, float]:
    """Where the page must draw the point p (m), computed here independently of the page:
    the field [0, w] x [0, h] fitted with ``margin`` px into the box (x, y, width, height),
    centred, aspect kept, y up."""
    bx, by, bw, bh = box
    w, h = field
    scale = min((bw - 2 * margin) / w, (bh - 2 * margin) / h)
    x0 = bx + (bw - w * scale) / 2
    y0 = by + (bh + h * scale) / 2
    return x0 + p[0] * scale, y0 - p[1] * scale
