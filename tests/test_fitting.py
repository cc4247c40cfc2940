"""server.fitting: the models recovered from their own response (open loop, exactly), the
delay by the equation error, the fit's frequency response and passive band."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.fitting import Fit, arx_delay, fit_model
from server.identify import proportional_passive_band
from server.transfer import respond, transfer

DT = 0.01


def _drive(n: int, seed: int) -> np.ndarray:
    """A random staircase (a new level every 2 s), per axis (m)."""
    rng = np.random.default_rng(seed)
    levels = rng.uniform(-0.5, 0.5, (n // 200 + 1, 2))
    return np.repeat(levels, 200, axis=0)[:n]


@pytest.mark.parametrize(("delay", "lag"), [(0.3, 0.2), (0.6, 0.05), (0.0, 0.4)])
def test_a_proportional_response_gives_its_parameters_back(delay: float, lag: float) -> None:
    e = _drive(6000, 1)
    u = respond(transfer("proportional", DT, 0.8, delay, lag), e)
    fit = fit_model(e, u, DT, "proportional")
    assert fit.delay == pytest.approx(delay, abs=1e-9)
    assert fit.gain == pytest.approx(0.8, rel=1e-5) and fit.lag == pytest.approx(lag, rel=1e-4)
    assert fit.vaf == pytest.approx(100.0, abs=1e-6)
    one = fit_model(e[:, :1], u[:, :1], DT, "proportional")
    assert one.gain == pytest.approx(0.8, rel=1e-5) and one.delay == fit.delay


def test_a_precision_response_gives_its_parameters_back() -> None:
    e = _drive(8000, 2)
    u = respond(transfer("precision", DT, 1.2, 0.25, 0.4, 0.3, 0.08), e)
    fit = fit_model(e, u, DT, "precision")
    assert fit.delay == pytest.approx(0.25, abs=1e-9)
    assert fit.gain == pytest.approx(1.2, rel=0.01)
    assert fit.lag == pytest.approx(0.4, rel=0.02) and fit.lead == pytest.approx(0.3, rel=0.02)
    assert fit.neuromuscular == pytest.approx(0.08, rel=0.05)
    assert fit.vaf > 99.99


def test_the_equation_error_finds_the_delay() -> None:
    e = _drive(4000, 3)
    u = respond(transfer("proportional", DT, 0.5, 0.42, 0.1), e)
    d, a, c = arx_delay(e, u, 100, 101)
    alpha = 1 - math.exp(-DT / 0.1)
    assert d == 42
    assert a == pytest.approx(1 - alpha, rel=1e-9) and c == pytest.approx(0.5 * alpha, rel=1e-9)
    assert arx_delay(np.zeros((500, 2)), np.zeros((500, 2)), 10, 11) == (0, 0.0, 0.0)


def test_the_fits_passive_band() -> None:
    fit = Fit("proportional", 0.8, 0.3, 0.2, 0.0, 0.0, 99.0)
    assert fit.passive_band_upper(DT) == pytest.approx(proportional_passive_band(0.3, 0.2))
    assert fit.passive_band_upper(DT) == pytest.approx(3.2941, abs=1e-3)
    g = fit.response(np.array([0.0, 1.0]))
    assert g[0] == 0.8
    assert g[1] == pytest.approx(0.8 * np.exp(-0.3j) / (1 + 0.2j))
    assert Fit("proportional", 0.0, 0.3, 0.2, 0.0, 0.0, 99.0).passive_band_upper(DT) == 0.0
    lag_only = Fit("proportional", 0.8, 0.0, 0.2, 0.0, 0.0, 99.0)
    assert lag_only.passive_band_upper(DT) == math.pi / DT
    lead = Fit("precision", 1.0, 0.3, 0.2, 0.5, 0.1, 99.0)
    w = lead.passive_band_upper(DT)
    assert lead.response(np.array([w])).real[0] == pytest.approx(0.0, abs=1e-9)
    assert (lead.response(np.linspace(1e-3, w * 0.999, 200)).real > 0).all()
    assert w > proportional_passive_band(0.3, 0.2)  # the lead buys phase
    assert set(lead.as_json()) == {"gain", "delay", "lag", "lead", "neuromuscular", "vaf"}
    assert lead.discrete(DT) == transfer("precision", DT, 1.0, 0.3, 0.2, 0.5, 0.1)


def test_a_record_too_short_to_fit_is_refused() -> None:
    with pytest.raises(ValueError, match="a fit needs more than"):
        fit_model(np.zeros((2, 2)), np.zeros((2, 2)), DT, "proportional")


def test_the_vaf_is_its_definition_per_axis() -> None:
    """VAF = 100 (1 - var(u - u_fit) / var(u)), each axis about its own mean: a record of
    small u_h (sum of squares below 1) with noise and an offset per axis."""
    rng = np.random.default_rng(4)
    e = 0.01 * _drive(3000, 4)
    clean = respond(transfer("proportional", DT, 0.8, 0.2, 0.1), e)
    u = clean + rng.normal(0.0, 0.0005, e.shape) + np.array([0.003, -0.002])
    fit = fit_model(e, u, DT, "proportional")
    assert fit.model == "proportional"
    centred = u - u.mean(axis=0)
    assert float((centred * centred).sum()) < 1.0
    res = u - respond(fit.discrete(DT), e)
    res = res - res.mean(axis=0)
    truth = 100.0 * (1.0 - float((res * res).sum()) / float((centred * centred).sum()))
    assert 20.0 < truth < 95.0
    assert fit.vaf == pytest.approx(truth, rel=1e-9)
    assert fit.as_json() == {"gain": fit.gain, "delay": fit.delay, "lag": fit.lag, "vaf": fit.vaf}


def test_an_operator_that_never_moves_accounts_for_nothing() -> None:
    """u_h = 0: var(u) = 0, so the VAF is 0 (not a division by zero), and the equation
    error's a = 0 gives no lag to start from."""
    fit = fit_model(_drive(2000, 5), np.zeros((2000, 2)), DT, "proportional")
    assert fit.vaf == 0.0 and fit.gain == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize(
    ("delay", "lag", "nm"), [(0.2, 0.3, 0.2), (0.0, 0.3, 0.2), (0.1, 0.1, 0.3)]
)
def test_the_output_error_walks_down_to_the_delay(delay: float, lag: float, nm: float) -> None:
    """A second-order lag looks later to the first-order equation error than it is (its d
    is 8, 8 and 5 ticks too long here): the output error walks down to the true delay."""
    e = _drive(4000, 4)
    u = respond(transfer("precision", DT, 1.0, delay, lag, 0.0, nm), e)
    assert arx_delay(e, u, 150, 151)[0] > round(delay / DT) + 4
    fit = fit_model(e, u, DT, "precision")
    assert fit.delay == pytest.approx(delay, abs=1e-9) and fit.model == "precision"
    # (T s + 1)(T_N s + 1) is symmetric in T and T_N: either may come back as either.
    assert sorted([fit.lag, fit.neuromuscular]) == pytest.approx(sorted([lag, nm]), rel=0.02)


def test_the_equation_error_searches_every_delay_up_to_dmax_and_no_further() -> None:
    e = _drive(4000, 3)
    u = respond(transfer("proportional", DT, 0.5, 0.42, 0.1), e)
    assert arx_delay(e, u, 42, 43)[0] == 42  # dmax itself is searched
    assert arx_delay(e, u, 41, 43)[0] <= 41  # but not dmax + 1
    # The normal equations' singularity test is relative: a record in micrometres gives
    # the same delay and coefficients.
    d, a, c = arx_delay(e, u, 100, 101)
    small = arx_delay(1e-5 * e, 1e-5 * u, 100, 101)
    assert small[0] == d == 42
    assert small[1] == pytest.approx(a, rel=1e-9) and small[2] == pytest.approx(c, rel=1e-9)
    # A delay whose e is silent over the whole window is passed over, not the end.
    rng = np.random.default_rng(6)
    quiet = np.zeros((600, 1))
    quiet[:101] = rng.normal(0.0, 1.0, (101, 1))
    late = np.zeros((600, 1))
    late[50:] = 0.5 * quiet[:-50]
    d, a, c = arx_delay(quiet, late, 100, 101)
    assert d == 50 and a == pytest.approx(0.0, abs=1e-9) and c == pytest.approx(0.5, rel=1e-9)


def test_the_record_length_bounds_the_delay_searched() -> None:
    """dmax = min(MAX_DELAY / dt, N // 4); a fit needs more than dmax + 2 ticks."""
    e = _drive(400, 5)
    u = respond(transfer("proportional", DT, 0.8, 0.9, 0.2), e)
    assert fit_model(e, u, DT, "proportional").delay == pytest.approx(0.9, abs=1e-9)
    with pytest.raises(ValueError, match=r"^a fit needs more than 2 ticks, got 2$"):
        fit_model(e[:2], u[:2], DT, "proportional")
    three = fit_model(e[:3], u[:3], DT, "proportional")  # N // 4 = 0: no delay, 3 > 2
    assert three.delay == 0.0


def test_the_fits_response_and_passive_band_at_their_edges() -> None:
    prec = Fit("precision", 1.5, 0.3, 0.2, 0.5, 0.1, 99.0)
    assert prec.response(np.array([2.0]))[0] == pytest.approx(
        1.5 * np.exp(-0.6j) * (1 + 1.0j) / ((1 + 0.4j) * (1 + 0.2j)), rel=1e-12
    )
    # Re G first turns negative above Nyquist (tau = 2 ms: at 785 rad/s): Nyquist.
    quick = Fit("proportional", 0.8, 0.002, 0.0, 0.0, 0.0, 99.0)
    assert quick.passive_band_upper(DT) == math.pi / DT
    # Re G < 0 already at the lowest frequency searched: that frequency.
    slow = Fit("proportional", 0.8, 2000.0, 0.0, 0.0, 0.0, 99.0)
    assert slow.passive_band_upper(DT) == 1e-3


def test_a_quick_precision_operator_is_recovered() -> None:
    """Lags of 50 and 20 ms: the equation error's lag (24 ms) starts the second guess below
    0.1 s."""
    e = _drive(3000, 2)
    u = respond(transfer("precision", DT, 0.8, 0.1, 0.05, 0.1, 0.02), e)
    a = arx_delay(e, u, 150, 151)[1]
    assert -DT / math.log(a) < 0.1
    fit = fit_model(e, u, DT, "precision")
    assert fit.delay == pytest.approx(0.1, abs=1e-9) and fit.gain == pytest.approx(0.8, rel=1e-6)
    assert fit.lead == pytest.approx(0.1, rel=1e-4)
    assert sorted([fit.lag, fit.neuromuscular]) == pytest.approx([0.02, 0.05], rel=1e-4)
