"""The operator's frequency response from its signals: e, u_h (and q_r) in, G(jw) out.

What flows through it: per-tick signals of one axis or of several axes pooled (shape (N, a),
a >= 1) into an :class:`Estimate`: G(jw) at Welch's frequencies, its coherence, and the band
where the coherence says the estimate can be trusted. Welch's averaged periodograms
(``scipy.signal.csd``, ``welch``; Hann windows, half overlapping, each segment's mean
removed) give the cross-spectra; the axes of a pooled estimate add their spectra, as if each
axis were one more record of the same operator.

- The reference fixed: the direct estimate G = S_eu / S_ee, coherence |S_eu|^2 / (S_ee S_uu).
  In a closed loop the operator's own noise reaches e through the plant, so this is biased
  towards the inverse of the plant where that noise dominates: the coherence shows where.
- The reference moving: the instrumental estimate G = S_ru / S_re. q_r is independent of
  the operator's noise, so the noise averages out of both spectra and G is unbiased in the
  closed loop; its coherence is the smaller of q_r's with e and with u_h.

The coherent band is the lowest run of coherent bins: the operator's input lives at low
frequencies, and above them a closed loop's coherence may come back from the operator's
noise alone (e then follows u_h through the plant: the direct estimate shows the inverse
plant there, not the operator).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import csd, welch

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

#: The coherence above which a frequency bin counts (issue 12: 0.5).
COHERENCE = 0.5
#: Fewest contiguous coherent bins that make a band.
MIN_BINS = 4
#: Welch's segments: the longest, the shortest (ticks), and how many at least fit the record.
SEGMENT_MAX = 8192
SEGMENT_MIN = 64
SEGMENTS = 8


@dataclass(frozen=True)
class Estimate:
    """G(jw) at Welch's frequencies above 0.

    Attributes
    ----------
    w : shape (F,), rad/s.
    G : shape (F,), complex, (m/s)/m = 1/s.
    coherence : shape (F,), in [0, 1].
    instrumental : True when G = S_ru / S_re (the reference moved).
    band : the bins of the coherent band (the lowest run of at least ``min_bins``
        contiguous bins with coherence > COHERENCE), or None.
    coherent_bins : the length of that run, or of the longest shorter one.
    min_bins : the run length that makes a band.
    segment : Welch's segment length (ticks).
    """

    w: FloatArray
    G: ComplexArray
    coherence: FloatArray
    instrumental: bool
    band: slice | None
    coherent_bins: int
    min_bins: int
    segment: int


def segment_length(n: int) -> int:
    """Welch's segment for a record of n ticks: n / SEGMENTS, within [SEGMENT_MIN,
    SEGMENT_MAX] (the finest frequency step that still averages SEGMENTS segments, 2
    SEGMENTS - 1 with the overlap)."""
    if n < SEGMENT_MIN:
        raise ValueError(f"a spectrum needs at least {SEGMENT_MIN} ticks, got {n}")
    return int(min(SEGMENT_MAX, max(SEGMENT_MIN, n // SEGMENTS)))


def _cross(x: FloatArray, y: FloatArray, fs: float, seg: int) -> tuple[FloatArray, ComplexArray]:
    """Pooled S_xy = sum over columns of Welch's E[conj(X) Y] (x, y shape (N, a))."""
    f, p = csd(x, y, fs=fs, nperseg=seg, axis=0)
    pooled: ComplexArray = np.asarray(p, dtype=np.complex128).reshape(len(f), -1).sum(axis=1)
    return np.asarray(f, dtype=np.float64), pooled


def _auto(x: FloatArray, fs: float, seg: int) -> FloatArray:
    _, p = welch(x, fs=fs, nperseg=seg, axis=0)
    out: FloatArray = np.asarray(p, dtype=np.float64).reshape(p.shape[0], -1).sum(axis=1)
    return out


def _coherence(sxy: ComplexArray, sxx: FloatArray, syy: FloatArray) -> FloatArray:
    den = sxx * syy
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(den > 0, np.abs(sxy) ** 2 / den, 0.0)
    out: FloatArray = np.clip(np.nan_to_num(c), 0.0, 1.0)
    return out


def estimate(
    e: FloatArray,
    u: FloatArray,
    r: FloatArray | None,
    dt: float,
    min_bins: int = MIN_BINS,
) -> Estimate:
    """G(jw) from e (shape (N, a), m) to u (shape (N, a), m/s), instrumental through the
    reference r (shape (N, a), m) when given; dt the tick (s)."""
    e = np.asarray(e, dtype=np.float64).reshape(len(e), -1)
    u = np.asarray(u, dtype=np.float64).reshape(len(u), -1)
    fs, seg = 1.0 / dt, segment_length(len(e))
    if r is None:
        f, seu = _cross(e, u, fs, seg)
        see, suu = _auto(e, fs, seg), _auto(u, fs, seg)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(see > 0, seu / np.where(see > 0, see, 1.0), 0.0)
        coh = _coherence(seu, see, suu)
    else:
        r = np.asarray(r, dtype=np.float64).reshape(len(r), -1)
        f, sru = _cross(r, u, fs, seg)
        _, sre = _cross(r, e, fs, seg)
        srr, see, suu = _auto(r, fs, seg), _auto(e, fs, seg), _auto(u, fs, seg)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(np.abs(sre) > 0, sru / np.where(np.abs(sre) > 0, sre, 1.0), 0.0)
        coh = np.minimum(_coherence(sru, srr, suu), _coherence(sre, srr, see))
    keep = f > 0
    w = 2 * np.pi * f[keep]
    G = np.asarray(g[keep], dtype=np.complex128)
    coh = coh[keep]
    start, length = first_run(coh > COHERENCE, min_bins)
    band = slice(start, start + length) if length >= min_bins else None
    return Estimate(w, G, coh, r is not None, band, length, min_bins, seg)


def first_run(mask: NDArray[np.bool_], least: int) -> tuple[int, int]:
    """(start, length) of the lowest run of at least ``least`` True in ``mask``; when none
    is that long, the longest run (the first of equal ones), (0, 0) when there is none."""
    best, best_len, start = 0, 0, -1
    for i, m in enumerate([*mask.tolist(), False]):
        if m and start < 0:
            start = i
        elif not m and start >= 0:
            if i - start >= least:
                return start, i - start
            if i - start > best_len:
                best, best_len = start, i - start
            start = -1
    return best, best_len


__all__ = [
    "COHERENCE",
    "MIN_BINS",
    "SEGMENTS",
    "SEGMENT_MAX",
    "SEGMENT_MIN",
    "Estimate",
    "estimate",
    "first_run",
    "segment_length",
]
