"""The compiled tick of a wide receiver (server/receiver.py, ``receive_rows``): the gather of
each lane's message from the ring and the tick's energy sums in one call, with numpy's own
summation order, so that every number is the numpy path's to the bit.

numpy sums a 1-D float64 array (``np.add.reduce``) as 0.0 plus its *pairwise* sum: blocks of
at most 128 numbers, each added in eight interleaved running sums combined as
((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)) and the rest after them one by one, fewer
than 8 numbers one by one; longer arrays split in two at a multiple of 8 near the middle.
``pairwise_sum`` does the same (tests/test_tickkernel.py checks it against numpy for every
length up to some thousands). Also the filing by arrival block: ``by_block``
(server/arrivalkernel.py's, a counting sort with its prefix sum ``bucket_ends``), and a
block's sends counted and written into ``InFlight``'s store by block (``sends_blocks`` and
``sends_file``, server/tickkernel.py's). Imported only by
``tickkernel.loops`` and ``arrivalkernel.loops`` (it needs numba), which have checked that
numba is there; compiled on first use, cached on disk, no fast-math.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from server.arrivalkernel import prefetch
from server.arrivals import CELL_ROWS

_numba: Any = importlib.import_module("numba")  # untyped; tickkernel checked it is there
F = TypeVar("F", bound=Callable[..., Any])


def _jit(f: F) -> F:
    """``f`` compiled as every link loop is: cached on disk, no fast-math."""
    out: F = _numba.njit(cache=True, fastmath=False, boundscheck=False)(f)
    return out


def _overload_prefetch() -> None:
    """Compiled loops call arrivalkernel's ``prefetch`` as LLVM's prefetch of the line of
    ``a``'s j-th element (flat, C order; read, kept in every level): numba's overload of
    that Python function (which does nothing), so the loops' Python form stays as it is.
    Not under NUMBA_DISABLE_JIT (or a stand-in), where the Python function runs."""
    if getattr(getattr(_numba, "config", None), "DISABLE_JIT", True):
        return
    ir: Any = importlib.import_module("llvmlite.ir")  # (untyped, as numba)
    cgutils: Any = importlib.import_module("numba.core.cgutils")
    types: Any = importlib.import_module("numba.core.types")
    extending: Any = importlib.import_module("numba.extending")

    def typed(typingctx: Any, a: Any, j: Any) -> Any:
        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            ary = context.make_array(signature.args[0])(context, builder, args[0])
            at = context.cast(builder, args[1], signature.args[1], types.intp)
            byte = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            fnty = ir.FunctionType(ir.VoidType(), [byte, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
            where = builder.bitcast(builder.gep(ary.data, [at]), byte)
            # read (0), locality 3 (keep in every level), data cache (1)
            builder.call(fn, [where, i32(0), i32(3), i32(1)])
            return context.get_dummy_value()

        return types.void(a, j), codegen

    ask = extending.intrinsic(typed)

    def compiled(a: Any, j: Any) -> Callable[[Any, Any], None]:
        def impl(a: Any, j: Any) -> None:  # (numba checks the two signatures are one)
            ask(a, j)

        return impl

    extending.overload(prefetch)(compiled)


_overload_prefetch()

#: numpy's pairwise block (``PW_BLOCKSIZE``).
PW_BLOCK = 128


def py_leaf(a: Any, lo: int, n: int) -> Any:
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    end = lo + n - n % 8
    i = lo + 8
    while i < end:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < lo + n:
        res += a[i]
        i += 1
    return res


def py_pairwise_sum(a: Any, n: int) -> Any:
    """``np.add.reduce(a[:n])`` to the bit: 0.0 plus numpy's pairwise sum (an explicit
    stack of the halves instead of numpy's recursion)."""
    if n <= PW_BLOCK:
        return 0.0 + _leaf(a, 0, n)
    f_lo = np.empty(64, dtype=np.int64)
    f_n = np.empty(64, dtype=np.int64)
    f_stage = np.zeros(64, dtype=np.int64)
    f_left = np.empty(64)
    depth = 0
    f_lo[0] = 0
    f_n[0] = n
    value = 0.0
    have = False  # whether ``value`` is a finished half of the frame at ``depth``
    while True:
        if not have:
            lo, m = f_lo[depth], f_n[depth]
            if m <= PW_BLOCK:
                value = _leaf(a, lo, m)
                have = True
                depth -= 1
                if depth < 0:
                    return 0.0 + value
            else:
                half = m // 2
                half -= half % 8
                f_stage[depth] = 0
                f_lo[depth + 1] = lo
                f_n[depth + 1] = half
                depth += 1
        elif f_stage[depth] == 0:  # the left half is done: the right one next
            f_left[depth] = value
            f_stage[depth] = 1
            lo, m = f_lo[depth], f_n[depth]
            half = m // 2
            half -= half % 8
            f_lo[depth + 1] = lo + half
            f_n[depth + 1] = m - half
            depth += 1
            have = False
        else:
            value = f_left[depth] + value
            depth -= 1
            if depth < 0:
                return 0.0 + value


def py_receive_tick(
    pool_rows: Any,
    rows: Any,
    out: Any,
    energy: Any,
    planned: Any,
    made_ix: Any,
    made: bool,
    waste_ix: Any,
    waste_ph: Any,
    live: bool,
    buf: Any,
    gave: Any,
) -> Any:
    """One tick of ``Receiver.receive_rows`` but for the controller: the pool rows ``rows``
    (2H,) into ``out`` (2H, 2); the sums of ``energy`` at ``planned`` (H,) (given; those
    energies are left in ``gave`` (H,), for the block's sums), at ``made_ix`` (H,) when
    ``made``, at the tick's unused arrivals ``waste_ix`` (all, and those of ``waste_ph``
    lanes when ``live``); ``buf`` scratch of at least H and len(waste_ix). Returns (given,
    made, wasted, to the reservoirs)."""
    h = len(planned)
    w = len(waste_ix)
    # (flat indices in C order: the pool's rows of 2 floats, and out's)
    pool, got = pool_rows.reshape(pool_rows.size), out.reshape(out.size)
    # every line the tick reads at random asked for first (a lane's message is one line,
    # server/ring.py): the misses then overlap, the loops below wait less on each
    for ln in range(h):
        prefetch(pool, rows[ln] * 2)
        prefetch(energy, planned[ln])
    for j in range(w):
        prefetch(energy, waste_ix[j])
    for r in range(len(rows)):
        src = 2 * rows[r]
        got[2 * r] = pool[src]
        got[2 * r + 1] = pool[src + 1]
    for ln in range(h):
        gave[ln] = energy[planned[ln]]
    given = pairwise_sum(gave, h)
    made_e = 0.0
    if made:
        for ln in range(h):
            buf[ln] = energy[made_ix[ln]]
        made_e = pairwise_sum(buf, h)
    wasted = to_r = 0.0
    if w:
        for j in range(w):
            buf[j] = energy[waste_ix[j]]
        wasted = pairwise_sum(buf, w)
        if live:
            m = 0
            for j in range(w):
                if waste_ph[j]:
                    buf[m] = energy[waste_ix[j]]
                    m += 1
            to_r = pairwise_sum(buf, m)
    return given, made_e, wasted, to_r


def py_file_tick(msgs: Any, cells: Any, c_flat: Any, e: Any, half: float) -> Any:
    """``Ring._file``'s copy of a tick's messages ``msgs`` (2H, 2, V's row order) into their
    slot's ``cells`` (H CELL_ROWS, 2: lane h's part p at row h CELL_ROWS + p), each wave's
    energy (h/2)|m - c|^2 in the numpy wide path's order into ``e`` (H,), and their sum
    (``np.add.reduce(e)``). By flat indices (each array C-contiguous), as the other loops
    here (docs/links.md, "Filed once, indexed flat")."""
    h = len(e)
    m, cf, c = msgs.reshape(4 * h), cells.reshape(4 * h), c_flat.reshape(4 * h)
    for ln in range(h):  # one pass: each message read once
        i, j = 2 * ln, 2 * (h + ln)  # lane ln's q part's row in msgs and c_flat, its xi's
        a0, a1 = m[i], m[i + 1]
        b0, b1 = m[j], m[j + 1]
        r = 2 * CELL_ROWS * ln  # its cell's first row, then the second (r + 2)
        cf[r] = a0
        cf[r + 1] = a1
        cf[r + 2] = b0
        cf[r + 3] = b1
        d0 = a0 - c[i]
        d1 = a1 - c[i + 1]
        d2 = b0 - c[j]
        d3 = b1 - c[j + 1]
        s = d0 * d0 + d1 * d1
        s = s + d2 * d2
        s = s + d3 * d3
        e[ln] = s * half
    return pairwise_sum(e, h)


def py_csr_product(indptr: Any, indices: Any, data: Any, x: Any, y: Any) -> None:
    """``y = B @ x`` for a CSR matrix B (``indptr``, ``indices``, ``data``) and x, y (.., 2),
    as scipy's ``csr_matvecs`` sums it: each row from 0.0, its entries in order, a product
    then a sum each (no fused multiply-add). Each row's two sums are kept in registers, not
    read back from ``y`` at every entry."""
    for i in range(len(indptr) - 1):
        s0 = 0.0
        s1 = 0.0
        for jj in range(indptr[i], indptr[i + 1]):
            j = indices[jj]
            a = data[jj]
            s0 += a * x[j, 0]
            s1 += a * x[j, 1]
        y[i, 0] = s0
        y[i, 1] = s1


def py_bucket_ends(ends: Any) -> Any:
    """A counting sort's prefix sum: each bucket's count ``ends`` (B,) becomes, in place,
    its end in the sorted order; returns each bucket's start (B,) (where its next item
    goes)."""
    fill = np.zeros(len(ends), dtype=np.int64)
    total = 0
    for b in range(len(ends)):
        fill[b] = total
        total += ends[b]
        ends[b] = total
    return fill


def py_by_block(at: Any, ticks: int, lo: int, blocks: int) -> Any:
    """The stable order of messages arriving at ticks ``at`` (N,) by arrival block
    (``at // ticks - lo``, in [0, blocks)), and each block's end in that order (blocks,)."""
    n = len(at)
    ends = np.zeros(blocks, dtype=np.int64)
    for m in range(n):
        ends[at[m] // ticks - lo] += 1
    fill = bucket_ends(ends)
    order = np.empty(n, dtype=np.int64)
    for m in range(n):
        b = at[m] // ticks - lo
        order[fill[b]] = m
        fill[b] += 1
    return order, ends


def py_sends_blocks(off: Any, k0: int, ticks: int, blk: Any) -> Any:
    """A block's sends, counted by arrival block: from the schedule's arrival offsets
    ``off`` (P, H) of ticks k0 .., each cell's arrival block from the first one ``lo``
    written into ``blk`` (P, H) int32, and the cells that do not fly (offset < 1) into a
    last bucket past the blocks; returns ``lo`` and each block's count (blocks,), from the
    first message's arrival block to the last's (``InFlight.add_sends`` makes room for them,
    then ``sends_file`` writes them).

    Branch-free where the data decide (a lossy link's cells fly or not at random)."""
    p, h = off.shape
    # (flat indices, in C order: by (row, column) ones the loops cost more)
    d_flat, blk_flat = np.ascontiguousarray(off).reshape(p * h), blk.reshape(p * h)
    # each cell's arrival block, divided once (a shift for a power of two, as blocks are:
    # arrival ticks are >= 0)
    shift = -1
    if ticks & (ticks - 1) == 0:
        shift = 0
        while (1 << shift) < ticks:
            shift += 1
    # each cell's block from k0's (a few: int32), -1 for a cell that does not fly
    first = (k0 >> shift) if shift >= 0 else k0 // ticks
    big = np.iinfo(np.int64).max
    n = 0
    lo = big
    hi = -1
    for i in range(p):
        for ln in range(h):
            d = d_flat[i * h + ln]
            flies = d >= 1
            a = k0 + i + d
            b = (a >> shift) if shift >= 0 else a // ticks
            b = b if flies else -1
            blk_flat[i * h + ln] = (b - first) if flies else -1
            lo = min(lo, b if flies else big)
            hi = max(hi, b)
            n += flies
    if n == 0:
        lo = 0
    blocks = hi - lo + 1 if n else 0
    # bucket ``blocks``: the cells that do not fly; counted in four interleaved rows, so
    # that a count does not wait on the last cell's (most of a row's cells share a block)
    counts = np.zeros(4 * (blocks + 1), dtype=np.int64)
    for c in range(p * h):
        b = blk_flat[c]
        r = b + first - lo if b >= 0 else blocks
        blk_flat[c] = r
        counts[(c & 3) * (blocks + 1) + r] += 1
    out = np.empty(blocks, dtype=np.int64)
    w = blocks + 1  # a row of counts
    for r in range(blocks):
        out[r] = counts[r] + counts[w + r] + counts[2 * w + r] + counts[3 * w + r]
    return lo, out


def py_sends_file(
    off: Any, fr: Any, k0: int, blk: Any, start: Any, sig: Any, lane: Any, at: Any, frm: Any
) -> Any:
    """A block's sends written where ``InFlight`` keeps them: the cells of ``blk``'s bucket r
    (``sends_blocks``') from flat index ``start[r]`` on (advanced in place) of the store's
    (sig, lane, at, frm), each flat (rows x capacity), in (tick, lane) order: each block's
    messages stably by arrival block, after those already there. The last bucket's cells
    (those that do not fly) all go to one scratch cell, ``start[-1]``, which does not
    advance (branch-free). Returns which fly, (P, H) as 0.0 or 1.0, and whether all of a
    tick's do, (P,)."""
    p, h = off.shape
    blocks = len(start) - 1
    # (``fr`` may be a broadcast row, of stride 0: read by (row, column))
    d_flat, blk_flat = np.ascontiguousarray(off).reshape(p * h), blk.reshape(p * h)
    ok = np.empty(p * h)
    all_ok = np.ones(p, dtype=np.bool_)
    for i in range(p):
        every = True
        k = k0 + i
        for ln in range(h):
            c = i * h + ln
            r = blk_flat[c]
            flies = r < blocks
            m = start[r]
            start[r] = m + flies
            sig[m] = k
            lane[m] = ln
            at[m] = k + d_flat[c]
            frm[m] = fr[i, ln]
            ok[c] = 1.0 if flies else 0.0
            every &= flies
        all_ok[i] = every
    return ok.reshape(p, h), all_ok


# The compiled loops, under the names the loops above call each other by (mutmut mutates
# only undecorated functions: each is compiled here, after it is defined).
_leaf = _jit(py_leaf)
pairwise_sum = _jit(py_pairwise_sum)
receive_tick = _jit(py_receive_tick)
file_tick = _jit(py_file_tick)
csr_product = _jit(py_csr_product)
bucket_ends = _jit(py_bucket_ends)
by_block = _jit(py_by_block)
sends_blocks = _jit(py_sends_blocks)
sends_file = _jit(py_sends_file)
