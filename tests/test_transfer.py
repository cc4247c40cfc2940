"""The shared discrete transfer: its coefficients, its frequency response, and that
``respond`` is what the models compute one tick at a time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.operator import Precision, Proportional
from server.transfer import Discrete, respond, transfer

DT = 0.01


def excitation(n: int, seed: int = 1) -> np.ndarray:
    """A rich error signal (m): a random walk plus steps, shape (n, 2)."""
    rng = np.random.default_rng(seed)
    e = np.cumsum(rng.normal(0.0, 0.01, (n, 2)), axis=0)
    e[n // 3 :] += (0.3, -0.2)
    return e


def run_model(op: Proportional, e: np.ndarray) -> np.ndarray:
    """The model's own u_h for error e, with q_r moving and z fixed (e = q_r - z)."""
    z = np.array([0.4, -0.7])
    return np.array([op.command(k * DT, z, z + e[k]) for k in range(len(e))])


def test_proportional_is_todays_first_order_form() -> None:
    d = transfer("proportional", DT, 0.8, 0.3, 0.2)
    alpha = 1.0 - math.exp(-DT / 0.2)
    assert d == Discrete((alpha * 0.8,), (1.0, alpha - 1.0), 30)
    assert transfer("proportional", DT, 0.5, 0.0, 0.0) == Discrete((0.5,), (1.0,), 0)
    assert transfer("proportional", DT, 0.5, 0.014, 0.0).delay == 1  # round(1.4)


@pytest.mark.parametrize(
    ("tau", "lag", "noise"), [(0.0, 0.0, 0.0), (0.3, 0.2, 0.0), (0.05, 0.5, 0.0), (0.5, 0.0, 0.0)]
)
def test_respond_is_the_proportional_models_own_u_h(tau: float, lag: float, noise: float) -> None:
    e = excitation(3000)
    op = Proportional(gain=0.8, vmax=1e9, dt=DT, reaction_delay=tau, lag=lag, noise=noise)
    want = run_model(op, e)
    got = respond(transfer("proportional", DT, 0.8, tau, lag), e)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("tau", "lead", "lag", "nm"),
    [
        (0.3, 0.5, 0.1, 0.1),
        (0.2, 1.0, 0.0, 0.15),
        (0.1, 0.0, 0.3, 0.0),
        (0.0, 0.4, 0.0, 0.0),  # a pure lead: the backward difference
        (0.25, 0.0, 0.2, 0.1),
        (0.3, 0.5, 0.004, 0.0),  # a lag shorter than h/2: Tustin's pole is negative
    ],
)
def test_respond_is_the_precision_models_own_u_h(
    tau: float, lead: float, lag: float, nm: float
) -> None:
    e = excitation(3000)
    op = Precision(1.3, 1e9, DT, reaction_delay=tau, lag=lag, lead=lead, neuromuscular=nm)
    want = run_model(op, e)
    got = respond(transfer("precision", DT, 1.3, tau, lag, lead, nm), e)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert np.abs(want).max() > 0.1  # the comparison saw something


def continuous(omega: np.ndarray, k: float, tau: float, lead: float, lag: float, nm: float):  # type: ignore[no-untyped-def]
    s = 1j * omega
    return k * np.exp(-s * tau) * (lead * s + 1) / ((lag * s + 1) * (nm * s + 1))


@pytest.mark.parametrize(
    ("lead", "lag", "nm"),
    [(0.5, 0.1, 0.1), (1.0, 0.0, 0.15), (0.0, 0.2, 0.0), (0.0, 0.3, 0.1), (2.0, 1.0, 0.1)],
)
def test_precision_matches_the_continuous_model_at_low_frequency(
    lead: float, lag: float, nm: float
) -> None:
    """Within 1% below 0.05 Nyquist (16 rad/s at h = 10 ms, above a person's band); below
    0.1 Nyquist within Tustin's bound: omega is warped by delta = tan(x)/x - 1, x = omega h/2
    (0.83% at 0.1 Nyquist), which moves each of n first-order sections by at most
    delta/(1 - delta), so the whole by at most (1 - delta)^-n - 1."""
    d = transfer("precision", DT, 0.9, 0.3, lag, lead, nm)
    nyquist = math.pi / DT
    omega = np.linspace(0.01, 0.1 * nyquist, 400)
    got, want = d.at(omega, DT), continuous(omega, 0.9, 0.3, lead, lag, nm)
    error = np.abs(got / want - 1)
    assert error[omega <= 0.05 * nyquist].max() < 0.01
    x = omega * DT / 2
    sections = sum(t > 0 for t in (lead, lag, nm))
    delta = np.tan(x) / x - 1
    assert np.all(error <= (1 - delta) ** -sections - 1 + 1e-12)
    # Tustin's rule exactly: the continuous response at the warped frequency.
    warped = 2 / DT * np.tan(omega * DT / 2)
    exact = continuous(warped, 0.9, 0.0, lead, lag, nm) * np.exp(-1j * omega * 0.3)
    np.testing.assert_allclose(got, exact, rtol=1e-9)


def test_transfer_refuses_what_it_cannot_build() -> None:
    with pytest.raises(ValueError, match="model must be one of"):
        transfer("waypoints", DT, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"dt must be finite and > 0, got 0"):
        transfer("precision", 0.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"lead must be finite and >= 0, got -1"):
        transfer("precision", DT, 1.0, 0.0, 0.0, lead=-1.0)
    with pytest.raises(ValueError) as info:
        transfer("proportional", DT, 1.0, 0.0, 0.0, lead=0.5)
    assert str(info.value) == (
        "transfer: proportional has no lead or neuromuscular time constant, got "
        "lead = 0.5, neuromuscular = 0.0"
    )
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        respond(transfer("proportional", DT, 1.0, 0.0, 0.0), np.zeros(5))
    with pytest.raises(ValueError, match="a\\[0\\] == 1"):
        Discrete((1.0,), (2.0,), 0)


def test_tustins_coefficients_for_one_lag_and_for_a_lead_with_lags() -> None:
    """1/(T s + 1) with c = 2T/h = 20: b = (1, 1)/21, a = (1, -19/21); the lead's section
    (c_L + 1) + (1 - c_L) z^-1 over two lags keeps one (1 + z^-1) in the numerator."""
    d = transfer("precision", DT, 2.0, 0.05, 0.1, 0.0, 0.0)
    assert d.delay == 5 and len(d.b) == 2 and len(d.a) == 2
    np.testing.assert_allclose(d.b, (2 / 21, 2 / 21), rtol=1e-15)
    np.testing.assert_allclose(d.a, (1.0, -19 / 21), rtol=1e-15)
    both = transfer("precision", DT, 1.0, 0.0, 0.1, 0.5, 0.05)  # c = 20, c_L = 100, c_N = 10
    num = np.polymul((101, -99), (1, 1))
    den = np.polymul((21, -19), (11, -9))
    assert len(both.b) == len(both.a) == 3
    np.testing.assert_allclose(both.b, num / den[0], rtol=1e-14)
    np.testing.assert_allclose(both.a, den / den[0], rtol=1e-14)


def test_no_time_constant_is_the_gain_and_a_pure_lead_the_backward_difference() -> None:
    assert transfer("precision", DT, 1.5, 0.1, 0.0, 0.0, 0.0) == Discrete((1.5,), (1.0,), 10)
    lead = transfer("precision", DT, 2.0, 0.0, 0.0, 0.4, 0.0)
    assert lead == Discrete((2.0 * (1 + 40.0), -2.0 * 40.0), (1.0,), 0)
    # K (e + T_L de/dt) on a ramp e = 0.5 t: K (0.5 t + 0.4 * 0.5), past the first tick
    t = np.arange(200) * DT
    e = np.stack([0.5 * t, -t], axis=1)
    u = respond(lead, e)
    np.testing.assert_allclose(u[1:, 0], 2.0 * (0.5 * t[1:] + 0.2), rtol=1e-12)
    np.testing.assert_allclose(u[1:, 1], 2.0 * (-t[1:] - 0.4), rtol=1e-12)
    assert tuple(u[0]) == (0.0, 0.0)  # e held at e[0] = 0 before the first tick


@pytest.mark.parametrize("name", ["gain", "reaction_delay", "lag", "lead", "neuromuscular"])
@pytest.mark.parametrize("bad", [-0.5, math.nan, math.inf])
def test_every_parameter_is_checked_by_name(name: str, bad: float) -> None:
    kw = dict(gain=1.0, reaction_delay=0.0, lag=0.0, lead=0.0, neuromuscular=0.0)
    kw[name] = bad
    with pytest.raises(ValueError) as info:
        transfer("precision", DT, **kw)
    assert str(info.value) == f"transfer: {name} must be finite and >= 0, got {bad!r}"


def test_an_empty_series_and_a_bad_discrete() -> None:
    d = transfer("precision", DT, 1.0, 0.1, 0.2, 0.3, 0.1)
    out = respond(d, np.zeros((0, 2)))
    assert out.shape == (0, 2)
    one = respond(d, np.ones((1, 2)))
    # e[0] held before the first tick: every b sees it, and u starts from rest
    assert one.shape == (1, 2) and one[0, 0] == pytest.approx(sum(d.b), rel=1e-12)
    for b, a in (((), (1.0,)), ((1.0,), ())):
        with pytest.raises(ValueError, match="non-empty"):
            Discrete(b, a, 0)
    with pytest.raises(ValueError, match="delay >= 0"):
        Discrete((1.0,), (1.0,), -1)
