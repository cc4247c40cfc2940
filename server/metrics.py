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
BoolArray = NDArray[np.bool_]

#: Commands slower than this (m/s) do not count for reversals (a hand at rest jitters).
REVERSAL_SPEED = 1e-3


class BatchMetrics:
    """Streaming trial measures of K trials at once, over rows with the trials on the
    last axis (what ``server.batchrun`` feeds from a ``BatchSimulation``). One
    implementation for both: ``Metrics`` is its K = 1 case.

    Parameters
    ----------
    layout : RowLayout or int
        The rows' layout, shared (an int n: ``RowLayout(n)``, rows without extras).
    q_r : array with shape (K, 2)
        Each trial's reference (m), for rows without the ``qr`` columns.
    tolerance : array with shape (K,), or a float for all
        Arrival tolerance (m).
    dt : float
        Tick period (s), shared; so are the tick times (the ``t`` column of trial 0 is
        read for all).
    rest : array with shape (K,), or a float for all
        When each reference comes to its final rest (s), ``Motion.rest``: arrival is
        measured from the first sample at or after it (0: a fixed reference).

    Rows are blocks (k, layout.width, K). Every measure of trial i is computed with the
    same operations as it would be alone, but for the order of the sums over time
    (floats agree to rounding, about 1e-15 relative); with K = 1 to the bit.
    """

    def __init__(
        self,
        layout: RowLayout | int,
        q_r: FloatArray,
        tolerance: float | FloatArray,
        dt: float,
        rest: float | FloatArray = 0.0,
    ) -> None:
        self.layout = rl = layout_of(layout)
        self.n = n = rl.n
        self.q_r = np.array(q_r, dtype=np.float64).reshape(-1, 2)
        self.K = K = len(self.q_r)
        self.tol = np.broadcast_to(np.asarray(tolerance, dtype=np.float64), (K,)).copy()
        self.dt = float(dt)
        self.rest = np.broadcast_to(np.asarray(rest, dtype=np.float64), (K,)).copy()
        # Per trial, NaN where the single trial has None.
        self._t_rest = np.full(K, math.nan)  # time of the first sample at rest
        self._track_sq = np.zeros(K)  # sum of |z - q_r|^2
        self.samples = 0
        self._t_first: float | None = None
        self._t_last = 0.0
        self._last_bad = np.full(K, math.nan)  # time of the last row outside tolerance
        self._last_bad_z = np.full(K, math.nan)
        self._bad_last_row = np.ones(K, dtype=bool)
        self._bad_last_row_z = np.ones(K, dtype=bool)
        self._final_error = np.full(K, math.nan)
        self._final_z_error = np.full(K, math.nan)
        self._prev: FloatArray | None = None  # last row seen, (width, K)
        self._last_dir = np.zeros((2, K))  # last significant command, where _has_dir
        self._has_dir = np.zeros(K, dtype=bool)
        self.input_integral = np.zeros(K)
        self.input_variation = np.zeros(K)
        self.input_reversals = np.zeros(K, dtype=np.int64)
        self.path = np.zeros((n, K))
        self._s0: FloatArray | None = None
        self.passivity_excess = np.full(K, -math.inf)

    def check_rows(self, rows: FloatArray) -> None:
        """A chunk of rows must be (k, layout.width, K): else ValueError saying so."""
        rl, K = self.layout, self.K
        if rows.ndim != 3 or rows.shape[1:] != (rl.width, K):
            raise ValueError(
                f"rows: expected shape (k, {rl.width}, {K}) for {self.n} robots and {K} "
                f"trials, got {rows.shape}"
            )

    def update(self, rows: FloatArray) -> None:
        """Take a chunk of sample rows (k, layout.width, K), in time order."""
        rl, K = self.layout, self.K
        self.check_rows(rows)
        k = len(rows)
        if k == 0:
            return
        t = rows[:, rl.t, 0]
        if self._t_first is None:
            self._t_first = float(t[0])
        need = np.isnan(self._t_rest) & (t[-1] >= self.rest - STEP_SLACK)
        if need.any():
            at = t[:, None] >= self.rest[need] - STEP_SLACK
            self._t_rest[need] = t[np.argmax(at, axis=0)]
        # Sums of two squares spelled out: numpy's reduction over an axis of length 2 is
        # x0 + x1 too (the same bits); and the max of square roots is the square root of
        # the max (sqrt is monotonic and correctly rounded).
        q = rl.q
        qx, qy = rows[:, q.start : q.stop : 2], rows[:, q.start + 1 : q.stop : 2]  # (k, n, K)
        qr_x: FloatArray
        qr_y: FloatArray
        if rl.qr is None:
            qr_x, qr_y = self.q_r[:, 0], self.q_r[:, 1]
        else:
            qr_x, qr_y = rows[:, rl.qr.start], rows[:, rl.qr.start + 1]
        dx, dy = qx - qr_x[..., None, :], qy - qr_y[..., None, :]
        err = np.sqrt((dx * dx + dy * dy).max(axis=1))  # (k, K)
        zx, zy = rows[:, rl.z.start] - qr_x, rows[:, rl.z.start + 1] - qr_y
        zsq = zx * zx + zy * zy
        self._track_sq += zsq.sum(axis=0)
        zerr = np.sqrt(zsq)
        for e, last, bad_last, final in (
            (err, self._last_bad, self._bad_last_row, self._final_error),
            (zerr, self._last_bad_z, self._bad_last_row_z, self._final_z_error),
        ):
            bad = e > self.tol
            some = bad.any(axis=0)
            if some.any():
                at_last = k - 1 - np.argmax(bad[::-1], axis=0)
                last[some] = t[at_last[some]]
            bad_last[:] = bad[-1]
            final[:] = e[-1]

        u0 = rl.u_h.start
        ux, uy = rows[:, u0], rows[:, u0 + 1]  # (k, K)
        speed = np.sqrt(ux * ux + uy * uy)
        self.input_integral += speed.sum(axis=0) * self.dt
        fux, fuy, fqx, fqy = ux, uy, qx, qy
        if self._prev is not None:  # the differences start from the last row seen
            p = self._prev
            fux, fuy = np.vstack([p[u0][None], ux]), np.vstack([p[u0 + 1][None], uy])
            fqx = np.concatenate([p[None, q.start : q.stop : 2], qx])
            fqy = np.concatenate([p[None, q.start + 1 : q.stop : 2], qy])
        dux, duy = fux[1:] - fux[:-1], fuy[1:] - fuy[:-1]
        self.input_variation += np.sqrt(dux * dux + duy * duy).sum(axis=0)
        dqx, dqy = fqx[1:] - fqx[:-1], fqy[1:] - fqy[:-1]
        step = np.ascontiguousarray(np.sqrt(dqx * dqx + dqy * dqy))  # (k, n, K)
        # Summed as one C-ordered (k, n K) block, whatever the rows' strides: a single
        # trial's sums then run in the order they always have, to the bit.
        self.path += step.reshape(len(step), self.n * K).sum(axis=0).reshape(self.n, K)

        self._reversals(ux, uy, speed > REVERSAL_SPEED)

        s = rows[:, rl.S_rob] + rows[:, rl.S_ch]
        if self._s0 is None:
            self._s0 = s[0].copy()
        # fmax: a chunk whose excess is NaN (a run that blew up) leaves it, as max() did.
        excess = (s - self._s0 - rows[:, rl.W]).max(axis=0)
        self.passivity_excess = np.fmax(self.passivity_excess, excess)
        self._prev = rows[-1].copy()
        self._t_last = float(t[-1])
        self.samples += k

    def _reversals(self, ux: FloatArray, uy: FloatArray, fast: BoolArray) -> None:
        """Count the commands, among those faster than REVERSAL_SPEED, that point more
        than 90 degrees from the one before them (in each trial's own sequence)."""
        if not fast.any():
            return
        k = len(ux)
        # The last fast row before each row, per trial (-1: none in this chunk).
        seen = np.maximum.accumulate(np.where(fast, np.arange(k)[:, None], -1), axis=0)
        before = np.vstack([np.full((1, self.K), -1), seen[:-1]])
        inside = before >= 0
        at = np.maximum(before, 0)
        px = np.where(inside, np.take_along_axis(ux, at, axis=0), self._last_dir[0])
        py = np.where(inside, np.take_along_axis(uy, at, axis=0), self._last_dir[1])
        dots = ux * px + uy * py
        counted = fast & (inside | self._has_dir)
        self.input_reversals += (counted & (dots < 0)).sum(axis=0)
        some = seen[-1] >= 0
        cols = np.flatnonzero(some)
        self._last_dir[0, cols] = ux[seen[-1, cols], cols]
        self._last_dir[1, cols] = uy[seen[-1, cols], cols]
        self._has_dir |= some

    def _arrival(self, i: int, last_bad: FloatArray, bad_last_row: FloatArray) -> float | None:
        t_rest = float(self._t_rest[i])
        if self.samples == 0 or bad_last_row[i] or math.isnan(t_rest):
            return None
        bad = float(last_bad[i])
        since = self._t_first if math.isnan(bad) else bad + self.dt
        assert since is not None  # samples > 0
        return since if since >= t_rest else t_rest

    def result(self, i: int) -> dict[str, Any]:
        """The measures of trial i so far, JSON-ready (None where undefined)."""
        n = self.samples
        return {
            "samples": n,
            "duration": self._t_last - (self._t_first or 0.0) + self.dt if n else 0.0,
            "arrival_time": self._arrival(i, self._last_bad, self._bad_last_row),
            "z_arrival_time": self._arrival(i, self._last_bad_z, self._bad_last_row_z),
            "final_max_error": _finite_or_none(float(self._final_error[i])),
            "final_z_error": _finite_or_none(float(self._final_z_error[i])),
            "input_integral": float(self.input_integral[i]),
            "input_variation": float(self.input_variation[i]),
            "input_reversals": int(self.input_reversals[i]),
            "path_length": self.path[:, i].tolist(),
            "passivity_excess": _finite_or_none(float(self.passivity_excess[i])),
            "tracking_rms": math.sqrt(float(self._track_sq[i]) / n) if n else None,
        }

    def results(self) -> list[dict[str, Any]]:
        """``result(i)`` of every trial, in order."""
        return [self.result(i) for i in range(self.K)]


class Metrics:
    """Streaming trial measures over sample rows (one trial: ``BatchMetrics`` with K = 1).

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
        q = np.asarray(q_r, dtype=np.float64)[None]
        self._batch = BatchMetrics(layout, q, tolerance, dt, rest)
        self._i = 0
        self.layout = self._batch.layout

    @classmethod
    def trial(cls, batch: BatchMetrics, i: int) -> Metrics:
        """Trial i of a batch's measures, for what reads a ``Metrics`` (``result()``, as
        ``headless.summarize`` does); its rows go to the batch."""
        if not 0 <= i < batch.K:
            raise IndexError(f"Metrics.trial: i must be in [0, {batch.K}), got {i}")
        out = cls.__new__(cls)
        out._batch, out._i, out.layout = batch, i, batch.layout
        return out

    def update(self, rows: FloatArray) -> None:
        """Take a chunk of sample rows (k, layout.width), in time order."""
        if self._batch.K != 1:
            raise ValueError(
                f"Metrics.update: trial {self._i} of a batch of {self._batch.K} takes its "
                "rows through BatchMetrics.update"
            )
        self.layout.check(rows)
        self._batch.update(rows[:, :, None])

    def result(self) -> dict[str, Any]:
        """The measures so far, JSON-ready (None where undefined)."""
        return self._batch.result(self._i)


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
