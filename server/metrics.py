"""Per-trial measures, computed from sample rows, in chunks as they arrive.

The paper compares trials by arrival time (the delay made it about 70 s later) and by how
much the operator's input fluctuates; the energy balance tells whether the network stayed
passive. All of it comes from the rows of ``samples.csv`` (see ``simulation.columns``), so a
headless run, a live trial and a recorded one give the same numbers.

Definitions (docs/model.md, "Measures"); q_r is q_r(t), the rows' ``qr`` columns when they
have them (a moving reference), else the constant:
- ``arrival_time``: the first sample time at or after the reference's final rest
  (``Motion.rest``: 0 for a fixed reference) from which every robot stays within the
  tolerance of q_r until the end; null if the last sample is outside, or no sample is at
  rest (always for a multisine).
- ``z_arrival_time``: the same for z.
- ``tracking_rms``: sqrt(mean over samples of |z - q_r|^2) (m).
- ``input_integral``: sum of |u_h| h (m); ``input_variation``: sum of |u_h[k] - u_h[k-1]|
  (m/s); ``input_reversals``: times a command points more than 90 degrees away from the
  last command faster than ``REVERSAL_SPEED``.
- ``path_length``: per robot, sum of |q_i[k+1] - q_i[k]| (m).
- ``passivity_excess``: max over k of S[k] - S[0] - W[k]; at most O(h) for ``scattering``
  without contact (paper eq. totalstrfunc).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.reference import STEP_SLACK
from server.rows import RowLayout, layout_of

FloatArray = NDArray[np.float64]

#: Commands slower than this (m/s) do not count for reversals (a hand at rest jitters).
REVERSAL_SPEED = 1e-3


class Metrics:
    """Streaming trial measures over sample rows.

    Parameters
    ----------
    layout : RowLayout or int
        The rows' layout (an int n: ``RowLayout(n)``, rows without extras).
    q_r : array with shape (2,)
        Reference (m), for rows without the ``qr`` columns (a fixed reference).
    tolerance : float
        Arrival tolerance (m).
    dt : float
        Tick period (s).
    rest : float
        When the reference comes to its final rest (s), ``Motion.rest``: arrival is
        measured from the first sample at or after it (0: a fixed reference).
    """

    def __init__(
        self,
        layout: RowLayout | int,
        q_r: FloatArray,
        tolerance: float,
        dt: float,
        rest: float = 0.0,
    ) -> None:
        self.layout = rl = layout_of(layout)
        self.n = n = rl.n
        self.q_r = np.asarray(q_r, dtype=np.float64)
        self.tol = float(tolerance)
        self.dt = float(dt)
        self.rest = float(rest)
        self._t_rest: float | None = None  # time of the first sample at rest
        self._track_sq = 0.0  # sum of |z - q_r|^2
        self.samples = 0
        self._t_first: float | None = None
        self._t_last = 0.0
        self._last_bad: float | None = None  # time of the last row outside tolerance
        self._last_bad_z: float | None = None
        self._bad_last_row = True
        self._bad_last_row_z = True
        self._final_error = math.nan
        self._final_z_error = math.nan
        self._prev: FloatArray | None = None  # last row seen
        self._last_dir: FloatArray | None = None  # last significant command
        self.input_integral = 0.0
        self.input_variation = 0.0
        self.input_reversals = 0
        self.path = np.zeros(n)
        self._s0: float | None = None
        self.passivity_excess = -math.inf

    def update(self, rows: FloatArray) -> None:
        """Take a chunk of sample rows (k, layout.width), in time order (any strides: rows
        that lie column by column, as ``server.batchrun`` hands them, are read in place)."""
        rl = self.layout
        rl.check(rows)
        if len(rows) == 0:
            return
        # Column by column, each contiguous: the passes below then run on contiguous
        # memory, several times faster than on a row's strided fields.
        c = rows.T if rows.strides[0] == rows.itemsize else np.ascontiguousarray(rows.T)
        t = c[rl.t]
        if self._t_first is None:
            self._t_first = float(t[0])
        if self._t_rest is None and t[-1] >= self.rest - STEP_SLACK:
            self._t_rest = float(t[np.argmax(t >= self.rest - STEP_SLACK)])
        # Sums of two squares spelled out: numpy's reduction over an axis of length 2 is
        # x0 + x1 too (the same bits); and the max of square roots is the square root of
        # the max (sqrt is monotonic and correctly rounded).
        qx, qy = c[rl.q][0::2], c[rl.q][1::2]  # (n, k)
        if rl.qr is None:
            qr_x, qr_y = self.q_r[0], self.q_r[1]
        else:
            qr_x, qr_y = c[rl.qr.start], c[rl.qr.start + 1]
        dx, dy = qx - qr_x, qy - qr_y
        err = np.sqrt((dx * dx + dy * dy).max(axis=0))
        zx, zy = c[rl.z.start] - qr_x, c[rl.z.start + 1] - qr_y
        zsq = zx * zx + zy * zy
        self._track_sq += float(zsq.sum())
        zerr = np.sqrt(zsq)
        bad = np.flatnonzero(err > self.tol)
        if len(bad):
            self._last_bad = float(t[bad[-1]])
        badz = np.flatnonzero(zerr > self.tol)
        if len(badz):
            self._last_bad_z = float(t[badz[-1]])
        self._bad_last_row = bool(err[-1] > self.tol)
        self._bad_last_row_z = bool(zerr[-1] > self.tol)
        self._final_error = float(err[-1])
        self._final_z_error = float(zerr[-1])

        ux, uy = c[rl.u_h.start], c[rl.u_h.start + 1]
        speed = np.sqrt(ux * ux + uy * uy)
        self.input_integral += float(speed.sum()) * self.dt
        fu, fq = c[rl.u_h], c[rl.q]
        if self._prev is not None:  # the differences start from the last row seen
            fu = np.concatenate([self._prev[rl.u_h, None], fu], axis=1)
            fq = np.concatenate([self._prev[rl.q, None], fq], axis=1)
        du = fu[:, 1:] - fu[:, :-1]
        self.input_variation += float(np.sqrt(du[0] * du[0] + du[1] * du[1]).sum())
        dq = fq[:, 1:] - fq[:, :-1]
        step = np.sqrt(dq[0::2] * dq[0::2] + dq[1::2] * dq[1::2])  # (n, k)
        # Summed as the (k, n) block it used to be, so that every bit stays as it was.
        self.path += np.ascontiguousarray(step.T).sum(axis=0)

        fast = speed > REVERSAL_SPEED
        if fast.any():
            sx, sy = ux[fast], uy[fast]
            if self._last_dir is not None:
                sx = np.concatenate([self._last_dir[:1], sx])
                sy = np.concatenate([self._last_dir[1:], sy])
            dots = sx[1:] * sx[:-1] + sy[1:] * sy[:-1]
            self.input_reversals += int((dots < 0).sum())
            self._last_dir = np.array([sx[-1], sy[-1]])

        s = c[rl.S_rob] + c[rl.S_ch]
        if self._s0 is None:
            self._s0 = float(s[0])
        self.passivity_excess = max(self.passivity_excess, float((s - self._s0 - c[rl.W]).max()))
        self._prev = rows[-1].copy()
        self._t_last = float(t[-1])
        self.samples += len(rows)

    def _arrival(self, last_bad: float | None, bad_last_row: bool) -> float | None:
        if self.samples == 0 or bad_last_row or self._t_rest is None:
            return None
        since = self._t_first if last_bad is None else last_bad + self.dt
        assert since is not None  # samples > 0
        return since if since >= self._t_rest else self._t_rest

    def result(self) -> dict[str, Any]:
        """The measures so far, JSON-ready (None where undefined)."""
        return {
            "samples": self.samples,
            "duration": self._t_last - (self._t_first or 0.0) + self.dt if self.samples else 0.0,
            "arrival_time": self._arrival(self._last_bad, self._bad_last_row),
            "z_arrival_time": self._arrival(self._last_bad_z, self._bad_last_row_z),
            "final_max_error": _finite_or_none(self._final_error),
            "final_z_error": _finite_or_none(self._final_z_error),
            "input_integral": self.input_integral,
            "input_variation": self.input_variation,
            "input_reversals": self.input_reversals,
            "path_length": self.path.tolist(),
            "passivity_excess": _finite_or_none(self.passivity_excess),
            "tracking_rms": math.sqrt(self._track_sq / self.samples) if self.samples else None,
        }


def from_rows(
    rows: FloatArray,
    layout: RowLayout | int,
    q_r: FloatArray,
    tolerance: float,
    dt: float,
    rest: float = 0.0,
) -> dict[str, Any]:
    """The measures of a whole recorded trial (rows of ``layout``; an int n: no extras)."""
    m = Metrics(layout, q_r, tolerance, dt, rest)
    m.update(rows)
    return m.result()


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None
