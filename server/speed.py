"""The speed cap: a velocity faster than a limit is scaled down to it, its direction kept.

One rule for every layer: the participant's commands and the operator models are capped at
``operator.vmax`` (:func:`cap`, one vector), every robot's velocity at ``robots.max_speed``
(:func:`cap_rows`, one vector per robot, by the simulation and by the pymunk plant). The
speed is the Euclidean norm, so a diagonal command (vx = vy) is capped at the same speed as
an axis-aligned one, not at vmax in each component. (The participant page caps its drag for
display with the same rule, in ``web/js/input.js``; the server's cap is the one applied.)
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def cap(vx: float, vy: float, vmax: float) -> tuple[float, float]:
    """(vx, vy) (m/s) with its speed capped at vmax (m/s), its direction kept."""
    speed = math.hypot(vx, vy)
    if speed > vmax:
        f = vmax / speed
        return vx * f, vy * f
    return vx, vy


def cap_rows(u: FloatArray, vmax: float) -> FloatArray:
    """The velocities u (array with shape (n, 2), m/s) with each row's speed capped at
    vmax (m/s): ``u`` itself when none is over, else a copy."""
    speed = np.sqrt(np.einsum("ij,ij->i", u, u))
    over = speed > vmax
    if not over.any():
        return u
    out = np.array(u, dtype=np.float64)
    out[over] *= (vmax / speed[over])[:, None]
    return out
