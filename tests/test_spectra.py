"""server.spectra: Welch's G(jw) of a known filter, its coherence against scipy's, the
instrumental estimate unbiased where the direct one is not, and the coherent band."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import coherence, lfilter

from server import spectra
from server.spectra import estimate, first_run, segment_length

DT = 0.01


def _filtered(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """e white, u = e through u[k] = 0.9 u[k-1] + 0.2 e[k] (a lag of gain 2), per axis."""
    rng = np.random.default_rng(seed)
    e = rng.normal(0.0, 1.0, (n, 2))
    return e, lfilter([0.2], [1.0, -0.9], e, axis=0)


def test_the_direct_estimate_of_a_known_filter() -> None:
    e, u = _filtered(20000, 1)
    est = estimate(e, u, None, DT)
    z = np.exp(-1j * est.w * DT)
    truth = 0.2 / (1 - 0.9 * z)
    assert not est.instrumental and est.band == slice(0, len(est.w))
    np.testing.assert_allclose(est.G, truth, rtol=0.03)  # Hann windows leak a little
    assert est.coherence.min() > 0.998 and est.segment == 2500
    assert est.w[0] == pytest.approx(2 * np.pi / (est.segment * DT))


def test_the_coherence_of_one_axis_is_scipys() -> None:
    rng = np.random.default_rng(2)
    e, u = _filtered(6000, 2)
    u = u + rng.normal(0.0, 0.5, u.shape)
    est = estimate(e[:, :1], u[:, :1], None, DT)
    f, c = coherence(e[:, 0], u[:, 0], fs=1 / DT, nperseg=segment_length(6000))
    np.testing.assert_allclose(est.coherence, c[1:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.w, 2 * np.pi * f[1:])


def test_the_instrumental_estimate_is_unbiased_in_a_closed_loop() -> None:
    """u = 2 e + n, e = r - z, z' = u: the noise reaches e. S_eu / S_ee is pulled towards
    the plant's inverse; S_ru / S_re stays at 2."""
    rng = np.random.default_rng(3)
    n = 40000
    r = np.cumsum(rng.normal(0.0, 0.01, (n, 1)), axis=0)
    noise = rng.normal(0.0, 0.5, (n, 1))
    e, u, z = np.empty((n, 1)), np.empty((n, 1)), 0.0
    for k in range(n):
        e[k] = r[k] - z
        u[k] = 2.0 * e[k] + noise[k]
        z = z + DT * float(u[k, 0])
    inst = estimate(e, u, r, DT)
    direct = estimate(e, u, None, DT)
    assert inst.instrumental and inst.band is not None
    band = inst.band
    assert float(np.median(inst.G[band].real)) == pytest.approx(2.0, rel=0.02)
    bias = abs(float(np.median(direct.G[band].real)) - 2.0)
    assert bias > 10 * abs(float(np.median(inst.G[band].real)) - 2.0)


def test_segments_and_the_coherent_run() -> None:
    assert segment_length(spectra.SEGMENT_MIN) == spectra.SEGMENT_MIN
    assert segment_length(8000) == 1000
    assert segment_length(10**7) == spectra.SEGMENT_MAX
    with pytest.raises(ValueError, match="at least 64 ticks, got 63"):
        segment_length(63)
    m = np.array([0, 1, 1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 1, 1], dtype=bool)
    assert first_run(m, 4) == (4, 4)
    assert first_run(m, 5) == (9, 5)
    assert first_run(m, 6) == (9, 5)  # none that long: the longest
    assert first_run(m, 2) == (1, 2)
    assert first_run(np.zeros(5, dtype=bool), 1) == (0, 0)
    assert first_run(np.ones(3, dtype=bool), 3) == (0, 3)


def test_silent_signals_give_a_zero_estimate_with_no_coherence() -> None:
    """Where a spectrum is zero, G is 0 and so is the coherence: no division by zero (the
    tests run with warnings as errors), no NaN."""
    rng = np.random.default_rng(4)
    u = rng.normal(0.0, 1.0, (2000, 1))
    zero = np.zeros((2000, 1))
    for est in (estimate(zero, u, None, DT), estimate(u, u, zero, DT)):
        assert np.array_equal(est.G, np.zeros(len(est.w)))
        assert np.array_equal(est.coherence, np.zeros(len(est.w)))
        assert est.band is None and est.coherent_bins == 0 and est.min_bins == spectra.MIN_BINS
    silent_u = estimate(u, zero, None, DT)
    assert np.array_equal(silent_u.G, np.zeros(len(silent_u.w)))
    assert np.array_equal(silent_u.coherence, np.zeros(len(silent_u.w)))


def test_a_band_of_exactly_the_fewest_bins_counts() -> None:
    e, u = _filtered(4000, 5)
    full = estimate(e, u, None, DT)
    assert full.coherent_bins == len(full.w)
    tight = estimate(e, u, None, DT, min_bins=len(full.w))
    assert tight.band == slice(0, len(full.w)) and tight.min_bins == len(full.w)
    assert estimate(e, u, None, DT, min_bins=len(full.w) + 1).band is None
    assert full.G.dtype == np.complex128 and full.w.dtype == np.float64


def test_the_first_long_run_wins_and_ties_go_to_the_first() -> None:
    assert first_run(np.array([1, 1, 1, 0, 1, 0], dtype=bool), 5) == (0, 3)
    assert first_run(np.array([1, 1, 0, 1, 1], dtype=bool), 3) == (0, 2)


def test_a_coherence_is_never_above_one() -> None:
    """u = 3 e: Cauchy-Schwarz makes the coherence 1, which rounding may pass by an ulp."""
    e = np.random.default_rng(6).normal(0.0, 1.0, (4000, 1))
    est = estimate(e, 3.0 * e, None, DT)
    assert est.coherence.max() == 1.0 and est.coherence.min() > 0.999


def test_a_pooled_instrumental_estimate_adds_the_axes_spectra() -> None:
    """Two axes that are copies of one: the sums double every spectrum, G stays."""
    rng = np.random.default_rng(7)
    r = np.cumsum(rng.normal(0.0, 0.01, (3000, 1)), axis=0)
    e, u = _filtered(3000, 7)
    e, u = e[:, :1] + r, u[:, :1]
    one = estimate(e, u, r, DT)
    two = estimate(np.hstack([e, e]), np.hstack([u, u]), np.hstack([r, r]), DT)
    assert two.instrumental
    np.testing.assert_allclose(two.G, one.G, rtol=1e-12)
    np.testing.assert_allclose(two.coherence, one.coherence, rtol=1e-12)


def test_an_instrumental_estimate_of_a_silent_e_is_zero() -> None:
    """S_re = 0 (e never moves) while S_ru is not: G is 0 there, not S_ru."""
    r = np.random.default_rng(8).normal(0.0, 1.0, (2000, 1))
    est = estimate(np.zeros((2000, 1)), r, r, DT)
    assert np.array_equal(est.G, np.zeros(len(est.w)))
    assert np.array_equal(est.coherence, np.zeros(len(est.w)))


def test_a_bin_at_exactly_the_coherence_limit_does_not_count(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Coherent means above COHERENCE: the weakest bin set as the limit drops out."""
    e, u = _filtered(4000, 5)
    full = estimate(e, u, None, DT)
    k = int(np.argmin(full.coherence))
    monkeypatch.setattr(spectra, "COHERENCE", float(full.coherence[k]))
    cut = estimate(e, u, None, DT)
    assert cut.band is not None and full.band == slice(0, len(full.w))
    assert not cut.band.start <= k < cut.band.stop
    assert cut.coherent_bins < full.coherent_bins
