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
