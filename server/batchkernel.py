"""Compiled loops for the batch tick (optional: the ``numba`` extra).

``BatchSimulation(..., kernel="numba")`` hands the arithmetic of its tick to the loops
below: the delay lines' read and write, the channel's couplings, messages and wave energy
(``BatchChannel.couple``), and the integrator with the storages (``BatchSimulation.step``);
``BatchOperator(..., kernel="numba")`` its proportional operators' command.
Each loop visits every number once and keeps the variants innermost, so a tick is a few
passes over memory instead of about 80 numpy calls, each a pass of its own
(docs/sweeps.md, "The compiled kernel"). The numpy path is the default and the reference:
the kernel agrees with it, and with single ``Simulation``s, to 1e-12 (tests), not to the
last bit, because it sums in another order. Each variant's arithmetic is its own, whatever
K and its neighbours: no sum runs across variants, and the loops are compiled without
fast-math (so no reassociation, no contraction into fused multiply-adds).

Arrays as ``server.batchchannel``'s: the state x (2, n, 2, K), messages (2, H, 2, K)
(part, half-edge, column, variant), coefficients per half-edge (2, 2, H, K) (row, input,
half-edge, variant), per robot (2, 2, n, K).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

#: The kernels ``BatchSimulation`` and ``run_many`` accept.
KERNELS = ("numpy", "numba")


class KernelUnavailable(RuntimeError):
    """``kernel="numba"`` without numba installed (the message says how to get it)."""


def check(kernel: str) -> str:
    """``kernel`` if it names a kernel (ValueError naming the valid ones otherwise) that can
    run here (KernelUnavailable when numba is missing)."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {', '.join(KERNELS)}, got {kernel!r}")
    if kernel == "numba":
        loops()
    return kernel


def import_numba(needs: str, instead: str) -> Any:
    """The numba module, or KernelUnavailable saying what ``needs`` it, how to get it and
    what to use ``instead``."""
    try:
        return importlib.import_module("numba")
    except ImportError as exc:
        raise KernelUnavailable(
            f"{needs} needs numba: pip install -e '.[numba]' (or use {instead})"
        ) from exc


@cache
def loops() -> dict[str, Callable[..., Any]]:
    """The compiled loops by name, compiled on first use (cached on disk by numba)."""
    numba = import_numba("kernel = 'numba'", "kernel = 'numpy'")
    return {name: _jit(numba, f) for name, f in _PYTHON.items()}


def compile_loop(f: Callable[..., Any]) -> Callable[..., Any]:
    """``f`` compiled as the loops here are (KernelUnavailable without numba)."""
    loops()  # numba is there
    return _jit(importlib.import_module("numba"), f)


def _jit(numba: Any, f: Callable[..., Any]) -> Callable[..., Any]:
    # Cached on disk beside the source; no fast-math: each variant's bits its own.
    out: Callable[..., Any] = numba.njit(cache=True, fastmath=False, boundscheck=False)(f)
    return out


class Rings:
    """The delay lines of every (half-edge, variant) as the compiled loops keep them: one
    ring of d slots per line, the lines of one length d side by side in a block of the
    store (slot, part, column, member), so that a tick reads and rewrites one slot of each
    block, and the only index per line is its block and place in it (two int32s, not an
    int64 for each of its four numbers). Read at tick t, a line of d ticks gives what was
    written into it at t - d (its history before that).

    Parameters
    ----------
    ticks : (H, K) int: each line's length d (0: no line, a ring of one slot nobody reads).
    history : (2, H, 2, K): what each line holds before t = 0 (every slot).

    Attributes (what the loops take; few arrays, since a compiled call costs about a
    microsecond per array it is handed)
    ----------
    store : the blocks, one after the other.
    lines : (2, H, K) int32: each line's block and its place among the block's members.
    blocks : (3, G) int64: each block's member count, length d and offset in the store.
    cursor : (2, G) int64: where each block's slot of this tick starts, and the slot.
    """

    def __init__(self, ticks: Any, history: Any) -> None:
        d = np.maximum(np.asarray(ticks, dtype=np.int64), 1)
        hh, kk = d.shape
        values, group, count = np.unique(d.reshape(-1), return_inverse=True, return_counts=True)
        order = np.argsort(group, kind="stable")
        starts = np.concatenate([[0], np.cumsum(count)[:-1]])
        rank = np.empty(hh * kk, dtype=np.int64)
        rank[order] = np.arange(hh * kk) - np.repeat(starts, count)
        block = values * 4 * count
        off = np.concatenate([[0], np.cumsum(block)[:-1]]).astype(np.int64)
        self.store = np.empty(int(block.sum()))
        hist = np.asarray(history, dtype=np.float64).transpose(1, 3, 0, 2).reshape(hh * kk, 4)
        for g in range(len(values)):
            members = order[starts[g] : starts[g] + count[g]]
            lo = int(off[g])
            view = self.store[lo : lo + int(block[g])].reshape(int(values[g]), 4, int(count[g]))
            view[:] = hist[members].T[None]
        self.lines = np.stack([group.reshape(hh, kk), rank.reshape(hh, kk)]).astype(np.int32)
        self.blocks = np.stack([count, values, off]).astype(np.int64)
        self.cursor = np.stack([off, np.zeros_like(off)]).astype(np.int64)

    def read(self, out: Any, loops: dict[str, Callable[..., Any]]) -> None:
        """What every line gives at this tick, into ``out`` (2, H, 2, K)."""
        loops["rings_read"](self.store, self.lines, self.blocks, self.cursor, out)

    def write(self, msg: Any, partner: Any, loops: dict[str, Callable[..., Any]]) -> None:
        """File this tick's messages (what each half-edge emitted, (2, H, 2, K), goes to
        the line its partner receives on), then the next tick."""
        loops["rings_write"](self.store, self.lines, self.blocks, self.cursor, msg, partner)


def rings_read(store: Any, lines: Any, blocks: Any, cursor: Any, out: Any) -> None:
    """out[r, h, c, k] = slot t of line (h, k), element (r, c) (``Rings.read``)."""
    hh, kk = lines.shape[1], lines.shape[2]
    for h in range(hh):
        for k in range(kk):
            g = lines[0, h, k]
            m = blocks[0, g]
            b = cursor[0, g] + lines[1, h, k]
            out[0, h, 0, k] = store[b]
            out[0, h, 1, k] = store[b + m]
            out[1, h, 0, k] = store[b + 2 * m]
            out[1, h, 1, k] = store[b + 3 * m]


def rings_write(store: Any, lines: Any, blocks: Any, cursor: Any, msg: Any, partner: Any) -> None:
    """Line (h, k) takes what half-edge partner[h] of variant k emitted, into the slot just
    read; then every block's slot moves one on (``Rings.write``)."""
    hh, kk = lines.shape[1], lines.shape[2]
    for h in range(hh):
        src = partner[h]
        for k in range(kk):
            g = lines[0, h, k]
            m = blocks[0, g]
            b = cursor[0, g] + lines[1, h, k]
            store[b] = msg[0, src, 0, k]
            store[b + m] = msg[0, src, 1, k]
            store[b + 2 * m] = msg[1, src, 0, k]
            store[b + 3 * m] = msg[1, src, 1, k]
    for g in range(blocks.shape[1]):  # every block's slot one on, wrapping at its length
        s = cursor[1, g] + 1
        if s == blocks[1, g]:
            s = 0
        cursor[1, g] = s
        cursor[0, g] = blocks[2, g] + s * 4 * blocks[0, g]


def ring_write(slot: Any, msg: Any, partner: Any) -> None:
    """slot[:, h] = msg[:, partner[h]]: uniform lines, the slot just read rewritten."""
    nr, hh, nc, kk = msg.shape
    for r in range(nr):
        for h in range(hh):
            src = partner[h]
            for c in range(nc):
                for k in range(kk):
                    slot[r, h, c, k] = msg[r, src, c, k]


def channel(
    x: Any,
    inc: Any,
    store: Any,
    lines: Any,
    blocks: Any,
    cursor: Any,
    edges: Any,
    coef: Any,
    gx: Any,
    mu: Any,
    msg: Any,
    q_r: Any,
    wave: Any,
    g: Any,
    scratch: Any,
    half_dt: float,
    energetic: bool,
    read: bool,
    write: int,
) -> None:
    """One tick of the channel (``BatchChannel.couple``'s arithmetic) in one call:

    - ``read``: the rings' slot of this tick into ``inc`` (else ``inc`` is filled);
    - mu = gx x (per robot) + sum over i's half-edges of gs incoming; msg = mx x_owner +
      ms incoming;
    - ``energetic``: S_ch += (h/2) (|emitted - c|^2 - |received - c|^2) over the lines,
      c = c_dir q_r, and G += emitted - received against c_dir (``_count_energy``);
    - ``write``: 1, msg into the rings (as ``rings_write``); 2, into ``inc`` itself (the
      slot of uniform lines, read in place); 0, not here.

    ``edges`` (3, H): owner, partner, and the row of ``coef`` of each half-edge; ``coef``
    (16, E, K), one row for each distinct set of a half-edge's coefficients (E <= H): gs,
    mx, ms (r * 2 + j each), then the weights emitted and received and c_dir emitted and
    received; ``scratch`` (3, K). The reads and writes of the rings are ``rings_read``'s
    and ``rings_write``'s (compiled code calls no Python function: they are spelled out
    again here).
    """
    n, kk = x.shape[1], x.shape[3]
    hh = inc.shape[1]
    if read:
        for h in range(hh):
            for k in range(kk):
                gr = lines[0, h, k]
                m = blocks[0, gr]
                b = cursor[0, gr] + lines[1, h, k]
                inc[0, h, 0, k] = store[b]
                inc[0, h, 1, k] = store[b + m]
                inc[1, h, 0, k] = store[b + 2 * m]
                inc[1, h, 1, k] = store[b + 3 * m]
    for i in range(n):
        for c in range(2):
            for k in range(kk):
                q = x[0, i, c, k]
                xi = x[1, i, c, k]
                mu[0, i, c, k] = gx[0, 0, i, k] * q + gx[0, 1, i, k] * xi
                mu[1, i, c, k] = gx[1, 0, i, k] * q + gx[1, 1, i, k] * xi
    for h in range(hh):
        i = edges[0, h]
        e = edges[2, h]
        for c in range(2):
            for k in range(kk):
                sq = inc[0, h, c, k]
                sx = inc[1, h, c, k]
                q = x[0, i, c, k]
                xi = x[1, i, c, k]
                mu[0, i, c, k] += coef[0, e, k] * sq + coef[1, e, k] * sx
                mu[1, i, c, k] += coef[2, e, k] * sq + coef[3, e, k] * sx
                msg[0, h, c, k] = (coef[4, e, k] * q + coef[5, e, k] * xi) + (
                    coef[8, e, k] * sq + coef[9, e, k] * sx
                )
                msg[1, h, c, k] = (coef[6, e, k] * q + coef[7, e, k] * xi) + (
                    coef[10, e, k] * sq + coef[11, e, k] * sx
                )
    if energetic:
        for k in range(kk):
            scratch[0, k] = 0.0
            scratch[1, k] = 0.0
            scratch[2, k] = 0.0
        for h in range(hh):
            e = edges[2, h]
            for c in range(2):
                for k in range(kk):
                    m0 = msg[0, h, c, k]
                    m1 = msg[1, h, c, k]
                    s0 = inc[0, h, c, k]
                    s1 = inc[1, h, c, k]
                    scratch[0, k] += coef[12, e, k] * (m0 * m0 + m1 * m1) - coef[13, e, k] * (
                        s0 * s0 + s1 * s1
                    )
                    scratch[1 + c, k] += coef[14, e, k] * m0 - coef[15, e, k] * s0
        for k in range(kk):
            d0 = scratch[1, k]
            d1 = scratch[2, k]
            wave[k] += (scratch[0, k] - 2.0 * (d0 * q_r[0, k] + d1 * q_r[1, k])) * half_dt
            g[0, k] += d0
            g[1, k] += d1
    if write == 1:
        for h in range(hh):
            src = edges[1, h]
            for k in range(kk):
                gr = lines[0, h, k]
                m = blocks[0, gr]
                b = cursor[0, gr] + lines[1, h, k]
                store[b] = msg[0, src, 0, k]
                store[b + m] = msg[0, src, 1, k]
                store[b + 2 * m] = msg[1, src, 0, k]
                store[b + 3 * m] = msg[1, src, 1, k]
        for gr in range(blocks.shape[1]):
            s = cursor[1, gr] + 1
            if s == blocks[1, gr]:
                s = 0
            cursor[1, gr] = s
            cursor[0, gr] = blocks[2, gr] + s * 4 * blocks[0, gr]
    elif write == 2:
        for r in range(2):
            for h in range(hh):
                src = edges[1, h]
                for c in range(2):
                    for k in range(kk):
                        inc[r, h, c, k] = msg[r, src, c, k]


def integrate(
    x: Any,
    mu: Any,
    u: Any,
    per_robot: Any,
    eta: Any,
    per_variant: Any,
    capped: bool,
    h: float,
    z: Any,
    z_old: Any,
    qr: Any,
    w: Any,
) -> None:
    """One kinematic step (``BatchSimulation.step``): W += h (z - q_r) . u_h at the old z;
    v = mu^q + delta u_h, capped at each variant's max speed; xi += h mu^xi; eta += h v,
    q = eta - offsets; the new z = sum acc_w q. ``per_robot`` (3, n, 2, K): delta, acc_w,
    offsets; ``per_variant`` (3, K): m, 1 / (2m), the speed cap."""
    n, kk = x.shape[1], x.shape[3]
    for k in range(kk):
        w[k] += ((z_old[0, k] - qr[0, k]) * u[0, k]) * h
        w[k] += ((z_old[1, k] - qr[1, k]) * u[1, k]) * h
        z[0, k] = 0.0
        z[1, k] = 0.0
    for i in range(n):
        for k in range(kk):
            vx = mu[0, i, 0, k] + per_robot[0, i, 0, k] * u[0, k]
            vy = mu[0, i, 1, k] + per_robot[0, i, 1, k] * u[1, k]
            if capped:
                speed = math.sqrt(vx * vx + vy * vy)
                if speed > per_variant[2, k]:
                    f = per_variant[2, k] / speed
                    vx *= f
                    vy *= f
            x[1, i, 0, k] += mu[1, i, 0, k]
            x[1, i, 1, k] += mu[1, i, 1, k]
            ex = eta[i, 0, k] + vx * h
            ey = eta[i, 1, k] + vy * h
            eta[i, 0, k] = ex
            eta[i, 1, k] = ey
            qx = ex - per_robot[2, i, 0, k]
            qy = ey - per_robot[2, i, 1, k]
            x[0, i, 0, k] = qx
            x[0, i, 1, k] = qy
            z[0, k] += per_robot[1, i, 0, k] * qx
            z[1, k] += per_robot[1, i, 1, k] * qy


def begin_row(
    cols: Any,
    x: Any,
    wave: Any,
    inv: Any,
    per_variant: Any,
    w: Any,
    t: float,
    qr: Any,
    qr_sq: Any,
    c_t: int,
    c_x: int,
    c_sch: int,
    c_w: int,
    c_srob: int,
) -> None:
    """The row of this tick by column, cols (width, K), at the state before the step
    (``BatchSimulation.step``): t, x, S_ch = wave / m (wave in the channel's order, read
    through ``inv``), W, and S_rob = (|x|^2 - 2 q_r . sum q + n |q_r|^2) / (2m);
    ``per_variant`` (3, K): m, 1 / (2m), the speed cap."""
    n, kk = x.shape[1], x.shape[3]
    for k in range(kk):
        cols[c_t, k] = t
        cols[c_sch, k] = wave[inv[k]] / per_variant[0, k]
        cols[c_w, k] = w[k]
        cols[c_srob, k] = 0.0
    e = c_x
    for p in range(2):
        for i in range(n):
            for c in range(2):
                for k in range(kk):
                    v = x[p, i, c, k]
                    cols[e, k] = v
                    cols[c_srob, k] += v * v
                e += 1
    for k in range(kk):
        sx = 0.0
        sy = 0.0
        for i in range(n):
            sx += x[0, i, 0, k]
            sy += x[0, i, 1, k]
        cross = sx * qr[0, k] + sy * qr[1, k]
        cols[c_srob, k] = ((cols[c_srob, k] - 2.0 * cross) + n * qr_sq[k]) * per_variant[1, k]


def proportional(seen: Any, gain: Any, vmax: Any, alpha: Any, u: Any) -> None:
    """``Proportionals.command`` without noise in one pass (server/batchoperator.py):
    v = gain e_seen, capped at vmax (its direction kept; the speed by ``math.hypot``),
    then the lag u += alpha (v - u), into ``u`` (K, 2). ``seen`` (K, 2) m, ``gain`` and
    ``alpha`` (K, 1), ``vmax`` (K,) m/s."""
    for k in range(u.shape[0]):
        vx = gain[k, 0] * seen[k, 0]
        vy = gain[k, 0] * seen[k, 1]
        speed = math.hypot(vx, vy)
        if speed > vmax[k]:
            f = vmax[k] / speed
            vx = vx * f
            vy = vy * f
        u[k, 0] += alpha[k, 0] * (vx - u[k, 0])
        u[k, 1] += alpha[k, 0] * (vy - u[k, 1])


_PYTHON: dict[str, Callable[..., Any]] = {
    "rings_read": rings_read,
    "rings_write": rings_write,
    "ring_write": ring_write,
    "channel": channel,
    "integrate": integrate,
    "begin_row": begin_row,
    "proportional": proportional,
}

__all__ = ["KERNELS", "KernelUnavailable", "Rings", "check", "compile_loop", "loops"]
