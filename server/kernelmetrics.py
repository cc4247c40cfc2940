"""``BatchMetrics`` by one compiled loop over a chunk (``kernel="numba"`` in ``run_many``).

``CompiledMetrics.update`` computes what ``BatchMetrics.update`` does (server/metrics.py,
whose definitions these are) in one pass over a chunk of rows (ticks, width, K), instead
of about 60 numpy calls each a pass over the chunk. It keeps ``BatchMetrics``' state, so
``result(i)`` and ``Metrics.trial`` read it unchanged, and it does every operation of
``BatchMetrics.update`` in the same order (the sums over a chunk's ticks one after the
other, then added to the totals, as numpy's sums over the ticks' axis go), so the two agree
to rounding (tests: to 1e-12), each trial by its own arithmetic whatever K.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server import batchkernel
from server.metrics import REVERSAL_SPEED, BatchMetrics
from server.reference import STEP_SLACK

FloatArray = NDArray[np.float64]

__all__ = ["CompiledMetrics"]


@cache
def _chunk_loop() -> Callable[..., Any]:
    return batchkernel.compile_loop(metrics_chunk)


class CompiledMetrics(BatchMetrics):
    """``BatchMetrics`` whose ``update`` is the compiled ``metrics_chunk`` (needs numba)."""

    def update(self, rows: FloatArray) -> None:
        """Take a chunk of sample rows (k, layout.width, K), in time order."""
        rl, K = self.layout, self.K
        self.check_rows(rows)
        k = len(rows)
        if k == 0:
            return
        t = np.ascontiguousarray(rows[:, rl.t, 0])
        if self._t_first is None:
            self._t_first = float(t[0])
        need = np.isnan(self._t_rest) & (t[-1] >= self.rest - STEP_SLACK)
        if need.any():
            at = t[:, None] >= self.rest[need] - STEP_SLACK
            self._t_rest[need] = t[np.argmax(at, axis=0)]
        first = self._s0 is None
        if self._s0 is None:
            self._s0 = np.zeros(K)
        prev = self._prev if self._prev is not None else rows[0]
        _chunk_loop()(
            np.ascontiguousarray(rows),
            t,
            rl.q.start,
            self.n,
            -1 if rl.qr is None else rl.qr.start,
            self.q_r,
            rl.z.start,
            rl.u_h.start,
            rl.S_rob,
            rl.S_ch,
            rl.W,
            self.tol,
            self.dt,
            REVERSAL_SPEED,
            prev,
            self._prev is not None,
            self._s0,
            first,
            self._track_sq,
            self._last_bad,
            self._bad_last_row,
            self._final_error,
            self._last_bad_z,
            self._bad_last_row_z,
            self._final_z_error,
            self.input_integral,
            self.input_variation,
            self.input_reversals,
            self._last_dir,
            self._has_dir,
            self.path,
            self.passivity_excess,
        )
        self._prev = rows[-1].copy()
        self._t_last = float(t[-1])
        self.samples += k


def metrics_chunk(
    rows: Any,
    t: Any,
    q0: int,
    n: int,
    qr_col: int,
    q_r: Any,
    z0: int,
    u0: int,
    c_srob: int,
    c_sch: int,
    c_w: int,
    tol: Any,
    dt: float,
    rev_speed: float,
    prev: Any,
    has_prev: bool,
    s0: Any,
    first: bool,
    track_sq: Any,
    last_bad: Any,
    bad_last: Any,
    final: Any,
    last_bad_z: Any,
    bad_last_z: Any,
    final_z: Any,
    input_integral: Any,
    input_variation: Any,
    reversals: Any,
    last_dir: Any,
    has_dir: Any,
    path: Any,
    excess: Any,
) -> None:
    """``BatchMetrics.update``'s measures of one chunk ``rows`` (k, width, K), per trial in
    the same operations and order (ticks outer, trials inner); the state arrays are
    updated in place. A max is numpy's: NaN once a term is NaN."""
    kch, kk = rows.shape[0], rows.shape[2]
    sums = np.zeros((4, kk))  # this chunk's |z - q_r|^2, |u|, |du|, and max excess
    s_path = np.zeros((n, kk))
    for j in range(kch):
        tj = t[j]
        # The differences start from the last row seen (none before the first row).
        diff = j > 0 or has_prev
        start = j == 0 or (j == 1 and not has_prev)  # the first difference of the chunk
        for k in range(kk):
            if qr_col >= 0:
                rx = rows[j, qr_col, k]
                ry = rows[j, qr_col + 1, k]
            else:
                rx = q_r[k, 0]
                ry = q_r[k, 1]
            m = 0.0
            for i in range(n):
                dx = rows[j, q0 + 2 * i, k] - rx
                dy = rows[j, q0 + 2 * i + 1, k] - ry
                v = dx * dx + dy * dy
                if i == 0 or (m == m and (v > m or v != v)):
                    m = v
                if diff:
                    if j > 0:
                        ox = rows[j - 1, q0 + 2 * i, k]
                        oy = rows[j - 1, q0 + 2 * i + 1, k]
                    else:
                        ox = prev[q0 + 2 * i, k]
                        oy = prev[q0 + 2 * i + 1, k]
                    ex = rows[j, q0 + 2 * i, k] - ox
                    ey = rows[j, q0 + 2 * i + 1, k] - oy
                    st = math.sqrt(ex * ex + ey * ey)
                    s_path[i, k] = st if start else s_path[i, k] + st
            err = math.sqrt(m)
            zx = rows[j, z0, k] - rx
            zy = rows[j, z0 + 1, k] - ry
            zsq = zx * zx + zy * zy
            sums[0, k] = zsq if j == 0 else sums[0, k] + zsq
            zerr = math.sqrt(zsq)
            if err > tol[k]:
                last_bad[k] = tj
            if zerr > tol[k]:
                last_bad_z[k] = tj
            ux = rows[j, u0, k]
            uy = rows[j, u0 + 1, k]
            speed = math.sqrt(ux * ux + uy * uy)
            sums[1, k] = speed if j == 0 else sums[1, k] + speed
            if diff:
                if j > 0:
                    dux = ux - rows[j - 1, u0, k]
                    duy = uy - rows[j - 1, u0 + 1, k]
                else:
                    dux = ux - prev[u0, k]
                    duy = uy - prev[u0 + 1, k]
                dv = math.sqrt(dux * dux + duy * duy)
                sums[2, k] = dv if start else sums[2, k] + dv
            if speed > rev_speed:
                if has_dir[k] and ux * last_dir[0, k] + uy * last_dir[1, k] < 0:
                    reversals[k] += 1
                last_dir[0, k] = ux
                last_dir[1, k] = uy
                has_dir[k] = True
            s = rows[j, c_srob, k] + rows[j, c_sch, k]
            if first and j == 0:
                s0[k] = s
            v = (s - s0[k]) - rows[j, c_w, k]
            c = sums[3, k]
            if j == 0 or (c == c and (v > c or v != v)):
                sums[3, k] = v
            if j == kch - 1:
                bad_last[k] = err > tol[k]
                final[k] = err
                bad_last_z[k] = zerr > tol[k]
                final_z[k] = zerr
    for k in range(kk):
        track_sq[k] += sums[0, k]
        input_integral[k] += sums[1, k] * dt
        input_variation[k] += sums[2, k]
        # fmax: a chunk whose excess is NaN leaves the maximum so far.
        c = sums[3, k]
        if c == c and not (excess[k] >= c):
            excess[k] = c
    for i in range(n):
        for k in range(kk):
            path[i, k] += s_path[i, k]
