"""The linear map B of a channel's tick (docs/model.md), assembled from each half-edge's
2x2 blocks: what flows in is the network (gains, half-edges), the coupling's kind and which
half-edges have a line; what flows out is B, dense or sparse, in the row layout of V that
server/channel.py describes (robot q rows, xi rows, the message rows, the last row u_h);
and ``product``, the one way a channel applies B every tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server import arrivalkernel, tickkernel
from server.network import Network

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
Kind = Literal["direct", "delayed", "scattering"]

#: scipy's own loop for a CSR matrix times a dense V, without its Python around it (None:
#: another scipy layout, then B @ V).
_csr_matvecs: Any = None
try:
    from scipy.sparse import _sparsetools

    _csr_matvecs = _sparsetools.csr_matvecs
except (ImportError, AttributeError):  # pragma: no cover - another scipy layout
    pass


def edge_blocks(
    kind: Kind, a: FloatArray, b: FloatArray, sigma: float, side_i: bool, delayed: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per half-edge 2x2 blocks of the linear map (own x, incoming) -> (p, emitted message).

    Parameters
    ----------
    a, b : arrays with shape (k,)
        Gains of the k half-edges.
    side_i : bool
        Whether these half-edges are the lower-id side i of their edge.
    delayed : bool
        Whether the incoming value is a delayed message (else the neighbour's current state).

    Returns
    -------
    gx, gs, mx, ms : arrays with shape (k, 2, 2)
        p = gx @ x_own + gs @ incoming; message = mx @ x_own + ms @ incoming.
    """
    k = len(a)
    m = np.zeros((k, 2, 2))
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0] = a, -b, b
    eye = np.broadcast_to(np.eye(2), (k, 2, 2))
    zero = np.zeros((k, 2, 2))
    if kind != "scattering" or not delayed:
        gain = 0.5 if kind == "scattering" else 1.0  # scattering at T = 0: half gain
        # delayed messages are the emitter's own state; zero-delay edges send nothing.
        mx = eye.copy() if delayed else zero
        return -gain * m, gain * m, mx, zero.copy()
    kappa = math.sqrt(2.0 * sigma)
    a_inv: FloatArray = np.linalg.inv(m + sigma * eye).astype(np.float64)
    rx = a_inv @ m
    rs = (-kappa if side_i else kappa) * a_inv
    px = m @ rx - m
    ps = m @ rs
    if side_i:  # s+_ij = (sigma r_ij - p_ij) / sqrt(2 sigma)
        return px, ps, (sigma * rx - px) / kappa, (sigma * rs - ps) / kappa
    # s-_ji = (p_ji - sigma r_ji) / sqrt(2 sigma)
    return px, ps, (px - sigma * rx) / kappa, (ps - sigma * rs) / kappa


def operator(
    net: Network,
    kind: Kind,
    sigma: float,
    dt: float,
    line_h: BoolArray,
    rows: int,
    dense_limit: int,
) -> tuple[FloatArray | None, Any]:
    """B for ``net`` (rows x rows): dense (and None) up to ``dense_limit`` rows, else (None
    and) a scipy CSR matrix (server.channel.DENSE_LIMIT: where sparse overtakes dense).

    Parameters
    ----------
    line_h : array with shape (H,)
        Whether each half-edge has a line (a delayed message), else it takes its
        neighbour's current state.
    rows : int
        Rows of V: 2n, the message rows 2 * 2H if any half-edge has a line, and u_h.
    """
    n, h = net.n, 2 * net.n_edges
    last = rows - 1
    has_line = bool(line_h.any())
    owner, other, partner = net.owner, net.other, net.partner
    a2, b2 = np.concatenate([net.a, net.a]), np.concatenate([net.b, net.b])
    side_i = np.arange(h) < net.n_edges
    gx = np.zeros((h, 2, 2))
    gs, mx, ms = gx.copy(), gx.copy(), gx.copy()
    for si in (True, False):
        for dl in (True, False):
            sel = (side_i == si) & (line_h == dl)
            if sel.any():
                gx[sel], gs[sel], mx[sel], ms[sel] = edge_blocks(
                    kind, a2[sel], b2[sel], sigma, si, dl
                )
    r_idx: list[IntArray] = []
    c_idx: list[IntArray] = []
    vals: list[FloatArray] = []

    def put(rows_: IntArray, cols_: IntArray, v: FloatArray) -> None:
        keep = v != 0
        r_idx.append(rows_[keep])
        c_idx.append(cols_[keep])
        vals.append(v[keep])

    hs = np.arange(h)
    ar = np.arange(n)
    # The tick's other linear parts: delta_i u_h into the velocity, xi carried over to
    # xi + h mu^xi (so the xi rows of the couplings are scaled by h), sum of q.
    put(ar, np.full(n, last), net.delta)
    put(n + ar, n + ar, np.ones(n))
    put(np.full(n, last), ar, np.ones(n))
    scale = np.array([1.0, dt])  # q rows give mu^q, xi rows h mu^xi
    for c in range(2):
        for c2 in range(2):
            # mu_owner[c] += gx[c, c2] x_owner[c2]
            put(c * n + owner, c2 * n + owner, scale[c] * gx[:, c, c2])
            # ... + gs[c, c2] * (message received, or the neighbour's current state)
            src = np.where(line_h, 2 * n + c2 * h + hs, c2 * n + other)
            put(c * n + owner, src, scale[c] * gs[:, c, c2])
            if has_line:
                # emitted message, filed under the receiving half-edge
                dst = 2 * n + c * h + partner
                put(dst[line_h], (c2 * n + owner)[line_h], mx[line_h, c, c2])
                put(dst[line_h], (2 * n + c2 * h + hs)[line_h], ms[line_h, c, c2])
    r_all, c_all, v_all = np.concatenate(r_idx), np.concatenate(c_idx), np.concatenate(vals)
    if rows <= dense_limit:
        dense = np.zeros((rows, rows))
        np.add.at(dense, (r_all, c_all), v_all)
        return dense, None
    import scipy.sparse  # only large networks pay for importing it

    return None, scipy.sparse.csr_matrix((v_all, (r_all, c_all)), shape=(rows, rows))


def product(dense: FloatArray | None, sparse: Any, lanes: int) -> Callable[..., None]:
    """The one way a channel applies its B (``operator``'s, dense or else ``sparse``; the
    channel has ``lanes`` lanes): ``apply(v, out)`` writes B V (R, 2) into ``out``, every
    tick, with or without the link layer. Dense: ``np.matmul``. Sparse:
    tickjit's ``csr_product`` when the kernel for this channel's lanes is numba
    (``arrivalkernel.resolve``, the receiver's rule), else scipy's ``csr_matvecs`` into
    ``out`` (what ``B @ V`` calls, without its new array and copy), else ``@``; the
    same bits each way."""
    b = sparse
    if dense is not None:

        def by_matmul_dense(v: FloatArray, out: FloatArray) -> None:
            np.matmul(dense, v, out=out)

        return by_matmul_dense
    compiled = tickkernel.loop("csr_product", arrivalkernel.resolve(None, lanes))
    if compiled is not None:

        def by_kernel(v: FloatArray, out: FloatArray) -> None:
            compiled(b.indptr, b.indices, b.data, v, out)

        return by_kernel
    if _csr_matvecs is not None:
        matvecs, shape = _csr_matvecs, b.shape

        def by_scipy(v: FloatArray, out: FloatArray) -> None:
            out.fill(0.0)  # csr_matvecs adds into y (C-contiguous arrays, read flat)
            matvecs(*shape, 2, b.indptr, b.indices, b.data, v, out)

        return by_scipy

    def by_matmul(v: FloatArray, out: FloatArray) -> None:  # pragma: no cover
        out[:] = b @ v  # another scipy layout

    return by_matmul
