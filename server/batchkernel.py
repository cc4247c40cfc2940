"""Compiled loops for the batch tick (optional: the ``numba`` extra).

``BatchSimulation(..., kernel="numba")`` hands the arithmetic of its tick to the loops
below: the delay lines' read and write, the channel's couplings, messages and wave energy
(``BatchChannel.couple``), and the integrator with the storages (``BatchSimulation.step``).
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


@cache
def loops() -> dict[str, Callable[..., Any]]:
    """The compiled loops by name, compiled on first use (cached on disk by numba)."""
    try:
        numba = importlib.import_module("numba")
    except ImportError as exc:
        raise KernelUnavailable(
            "kernel = 'numba' needs numba: pip install -e '.[numba]' (or use kernel = 'numpy')"
        ) from exc
    jit = numba.njit(cache=True, fastmath=False, boundscheck=False, nogil=True)
    return {name: jit(f) for name, f in _PYTHON.items()}


def lines_read(store: Any, idx: Any, out: Any) -> None:
    """out[e] = store[idx[e]]: what each element's line gives this tick (``Lines.read``)."""
    for e in range(idx.shape[0]):
        out[e] = store[idx[e]]


def lines_write(
    store: Any, idx: Any, step: Any, end: Any, span: Any, msg: Any, partner: Any
) -> None:
    """File this tick's messages into the lines (``Lines.write`` of ``msg[:, partner]``):
    receiving element (r, h, c, k) takes what half-edge partner[h] emitted; each index then
    moves a slot, wrapping within its block."""
    nr, hh, nc, kk = msg.shape
    e = 0
    for r in range(nr):
        for h in range(hh):
            src = partner[h]
            for c in range(nc):
                for k in range(kk):
                    i = idx[e]
                    store[i] = msg[r, src, c, k]
                    i += step[e]
                    if i >= end[e]:
                        i -= span[e]
                    idx[e] = i
                    e += 1


def ring_write(slot: Any, msg: Any, partner: Any) -> None:
    """slot[:, h] = msg[:, partner[h]]: uniform lines, the slot just read rewritten."""
    nr, hh, nc, kk = msg.shape
    for r in range(nr):
        for h in range(hh):
            src = partner[h]
            for c in range(nc):
                for k in range(kk):
                    slot[r, h, c, k] = msg[r, src, c, k]


def couple(
    x: Any,
    inc: Any,
    owner: Any,
    gx: Any,
    gs: Any,
    mx: Any,
    ms: Any,
    mu: Any,
    msg: Any,
) -> None:
    """mu = gx x (per robot) + sum over i's half-edges of gs incoming; msg = mx x_owner +
    ms incoming (``BatchChannel.couple``'s arithmetic)."""
    n, kk = x.shape[1], x.shape[3]
    hh = inc.shape[1]
    for i in range(n):
        for c in range(2):
            for k in range(kk):
                q = x[0, i, c, k]
                xi = x[1, i, c, k]
                mu[0, i, c, k] = gx[0, 0, i, k] * q + gx[0, 1, i, k] * xi
                mu[1, i, c, k] = gx[1, 0, i, k] * q + gx[1, 1, i, k] * xi
    for h in range(hh):
        i = owner[h]
        for c in range(2):
            for k in range(kk):
                sq = inc[0, h, c, k]
                sx = inc[1, h, c, k]
                q = x[0, i, c, k]
                xi = x[1, i, c, k]
                mu[0, i, c, k] += gs[0, 0, h, k] * sq + gs[0, 1, h, k] * sx
                mu[1, i, c, k] += gs[1, 0, h, k] * sq + gs[1, 1, h, k] * sx
                msg[0, h, c, k] = (mx[0, 0, h, k] * q + mx[0, 1, h, k] * xi) + (
                    ms[0, 0, h, k] * sq + ms[0, 1, h, k] * sx
                )
                msg[1, h, c, k] = (mx[1, 0, h, k] * q + mx[1, 1, h, k] * xi) + (
                    ms[1, 0, h, k] * sq + ms[1, 1, h, k] * sx
                )


def energy(
    msg: Any,
    inc: Any,
    w_emit: Any,
    w_recv: Any,
    c_emit: Any,
    c_recv: Any,
    q_r: Any,
    half_dt: float,
    wave: Any,
    g: Any,
    e: Any,
    dg: Any,
) -> None:
    """S_ch += (h/2) (|emitted - c|^2 - |received - c|^2) over the lines, c = c_dir q_r, and
    G += emitted - received against c_dir (``BatchChannel._count_energy``). ``e`` (K,) and
    ``dg`` (2, K) are scratch."""
    hh, kk = msg.shape[1], msg.shape[3]
    for k in range(kk):
        e[k] = 0.0
        dg[0, k] = 0.0
        dg[1, k] = 0.0
    for h in range(hh):
        for c in range(2):
            for k in range(kk):
                m0 = msg[0, h, c, k]
                m1 = msg[1, h, c, k]
                s0 = inc[0, h, c, k]
                s1 = inc[1, h, c, k]
                e[k] += w_emit[h, k] * (m0 * m0 + m1 * m1) - w_recv[h, k] * (s0 * s0 + s1 * s1)
                dg[c, k] += c_emit[h, k] * m0 - c_recv[h, k] * s0
    for k in range(kk):
        d0 = dg[0, k]
        d1 = dg[1, k]
        wave[k] += (e[k] - 2.0 * (d0 * q_r[0, k] + d1 * q_r[1, k])) * half_dt
        g[0, k] += d0
        g[1, k] += d1


def integrate(
    x: Any,
    mu: Any,
    u: Any,
    delta: Any,
    acc_w: Any,
    eta: Any,
    offsets: Any,
    cap: Any,
    capped: bool,
    h: float,
    z: Any,
) -> None:
    """One kinematic step (``BatchSimulation.step``): v = mu^q + delta u_h, capped at each
    variant's max speed; xi += h mu^xi; eta += h v, q = eta - offsets; z = sum acc_w q."""
    n, kk = x.shape[1], x.shape[3]
    for k in range(kk):
        z[0, k] = 0.0
        z[1, k] = 0.0
    for i in range(n):
        for k in range(kk):
            vx = mu[0, i, 0, k] + delta[i, 0, k] * u[0, k]
            vy = mu[0, i, 1, k] + delta[i, 1, k] * u[1, k]
            if capped:
                speed = math.sqrt(vx * vx + vy * vy)
                if speed > cap[k]:
                    f = cap[k] / speed
                    vx *= f
                    vy *= f
            x[1, i, 0, k] += mu[1, i, 0, k]
            x[1, i, 1, k] += mu[1, i, 1, k]
            ex = eta[i, 0, k] + vx * h
            ey = eta[i, 1, k] + vy * h
            eta[i, 0, k] = ex
            eta[i, 1, k] = ey
            qx = ex - offsets[i, 0, k]
            qy = ey - offsets[i, 1, k]
            x[0, i, 0, k] = qx
            x[0, i, 1, k] = qy
            z[0, k] += acc_w[i, 0, k] * qx
            z[1, k] += acc_w[i, 1, k] * qy


def storage(
    flat: Any, x: Any, qr: Any, qr_sq: Any, half_m: Any, srob: Any, sums: Any
) -> None:
    """S_rob = (|x|^2 - 2 q_r . sum q + n |q_r|^2) / (2m) per variant, at the state ``flat``
    (4n, K) = x (2, n, 2, K) (``BatchSimulation.step``'s), into ``srob``; ``sums`` (2, K)
    is scratch."""
    n, kk = x.shape[1], x.shape[3]
    for k in range(kk):
        srob[k] = 0.0
        sums[0, k] = 0.0
        sums[1, k] = 0.0
    for e in range(flat.shape[0]):
        for k in range(kk):
            srob[k] += flat[e, k] * flat[e, k]
    for i in range(n):
        for k in range(kk):
            sums[0, k] += x[0, i, 0, k]
            sums[1, k] += x[0, i, 1, k]
    for k in range(kk):
        cross = sums[0, k] * qr[0, k] + sums[1, k] * qr[1, k]
        srob[k] = ((srob[k] - 2.0 * cross) + n * qr_sq[k]) * half_m[k]


_PYTHON: dict[str, Callable[..., Any]] = {
    "lines_read": lines_read,
    "lines_write": lines_write,
    "ring_write": ring_write,
    "couple": couple,
    "energy": energy,
    "integrate": integrate,
    "storage": storage,
}

__all__ = ["KERNELS", "KernelUnavailable", "check", "loops"]
