"""server.identify: the operator of a synthetic closed loop recovered (several (tau, T),
steps and sines), the passivity indices against their definitions, operator.json's keys,
and the reasons (and nulls) of records it cannot conclude from."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server import identify
from server.identify import Signals, analyze, passive_upper_estimate, proportional_passive_band
from server.rows import EXTRAS, RowLayout
from tests.loops import multisine, proportional_loop, steps

DT = 0.01
N = round(150 / DT)

TOP = {
    "model",
    "samples",
    "duration",
    "estimator",
    "fit",
    "passive_band_upper",
    "shortage",
    "strict_index",
    "time_domain_index",
    "min_supply",
    "coherent_band",
    "conclusive",
    "reasons",
    "x",
    "y",
}
AXIS = TOP - {"model", "samples", "duration", "estimator", "x", "y"}


def near(value: float | None, truth: float, rel: float) -> bool:
    return value is not None and abs(value - truth) <= rel * abs(truth)


def test_the_analytic_passive_band_solves_its_equation() -> None:
    w = proportional_passive_band(0.3, 0.2)
    assert w == pytest.approx(3.29, abs=0.005)
    assert w * 0.3 + math.atan(w * 0.2) == pytest.approx(math.pi / 2, abs=1e-12)
    assert proportional_passive_band(0.5, 0.0) == pytest.approx(math.pi, rel=1e-12)
    assert proportional_passive_band(0.0, 0.2) == math.inf
    assert proportional_passive_band(2.0, 0.0) == pytest.approx(math.pi / 4, rel=1e-12)


@pytest.mark.parametrize(("delay", "lag"), [(0.3, 0.2), (0.5, 0.5), (0.1, 0.05)])
def test_a_proportional_operator_in_a_closed_loop_is_recovered(delay: float, lag: float) -> None:
    s = proportional_loop(steps(N, DT, seed=3), DT, delay=delay, lag=lag)
    out = analyze(s).as_json()
    assert out["conclusive"] and out["reasons"] == [] and out["estimator"] == "instrumental"
    fit, band = out["fit"], out["passive_band_upper"]
    assert near(fit["gain"], 0.8, 0.05) and near(fit["lag"], lag, 0.05)
    assert fit["delay"] == pytest.approx(delay, abs=DT / 2)
    assert fit["vaf"] > 99
    truth = proportional_passive_band(delay, lag)
    assert near(band["fit"], truth, 0.02)
    assert near(band["estimate"], truth, 0.10)
    for axis in ("x", "y"):
        assert near(out[axis]["fit"]["gain"], 0.8, 0.05)
        assert near(out[axis]["passive_band_upper"]["estimate"], truth, 0.15)
    # Past the band Re G < 0: a shortage, and the strict index is its negative.
    assert out["shortage"] > 0 and out["strict_index"] == -out["shortage"]
    lo, hi = out["coherent_band"]
    assert lo < band["estimate"] < hi


def test_sines_excite_as_well_as_steps() -> None:
    s = proportional_loop(multisine(N, DT, seed=4), DT)
    out = analyze(s).as_json()
    assert out["conclusive"], out["reasons"]
    assert near(out["fit"]["gain"], 0.8, 0.05) and near(out["fit"]["lag"], 0.2, 0.05)
    assert near(out["passive_band_upper"]["estimate"], 3.294, 0.10)


def test_a_fixed_reference_gives_the_direct_estimate() -> None:
    s = proportional_loop(steps(N, DT, seed=3, moves=0), DT, moving=False)
    a = analyze(s)
    assert a.as_json()["estimator"] == "direct"
    assert a.both.estimate is not None and not a.both.estimate.instrumental
    assert near(a.both.fit.gain if a.both.fit else None, 0.8, 0.05)


def test_the_time_domain_indices_are_their_sums() -> None:
    s = proportional_loop(steps(N, DT, seed=5), DT)
    a = analyze(s)
    power = (s.e * s.u).sum(axis=1)
    running = np.concatenate([[0.0], np.cumsum(power[:-1]) * DT])
    assert np.array_equal(a.both.supply, running)
    assert a.both.time_domain_index == pytest.approx(power.sum() / (s.e**2).sum(), rel=1e-12)
    assert a.both.min_supply == min(0.0, float(running.min()))
    px = s.e[:, 0] * s.u[:, 0]
    assert a.x.time_domain_index == pytest.approx(px.sum() / (s.e[:, 0] ** 2).sum(), rel=1e-12)


def test_operator_json_has_the_contracts_keys_per_axis_and_pooled() -> None:
    n = 4000
    s = proportional_loop(steps(n, DT, seed=3, interval=5.0), DT)
    out = analyze(s).as_json()
    assert set(out) == TOP
    assert set(out["x"]) == set(out["y"]) == AXIS
    assert set(out["fit"]) == {"gain", "delay", "lag", "vaf"}
    assert set(out["passive_band_upper"]) == {"fit", "estimate"}
    assert (out["model"], out["samples"], out["duration"]) == ("proportional", n, n * DT)
    prec = analyze(s, "precision").as_json()
    assert set(prec["fit"]) == {"gain", "delay", "lag", "lead", "neuromuscular", "vaf"}
    with pytest.raises(ValueError, match="model: expected one of proportional, precision"):
        analyze(s, "crossover")


def test_too_few_samples_say_so_and_give_no_numbers() -> None:
    n = identify.MIN_SAMPLES - 1
    s = proportional_loop(steps(n, DT, seed=3, interval=1.0), DT)
    out = analyze(s).as_json()
    assert not out["conclusive"]
    assert out["reasons"] == [f"too few samples: {n} ticks < MIN_SAMPLES = 512"]
    assert out["x"]["reasons"] == [f"x: too few samples: {n} ticks < MIN_SAMPLES = 512"]
    assert out["y"]["reasons"] == [f"y: too few samples: {n} ticks < MIN_SAMPLES = 512"]
    for part in (out, out["x"], out["y"]):
        assert part["fit"] is None and part["passive_band_upper"] == {"fit": None, "estimate": None}
        for key in ("shortage", "strict_index", "time_domain_index", "min_supply"):
            assert part[key] is None
        assert part["coherent_band"] is None


def test_no_excitation_says_so_and_keeps_only_the_supply() -> None:
    n = 2000
    zero = np.zeros((n, 2))
    s = Signals(np.arange(n) * DT, zero, zero + 0.01, None, DT)
    out = analyze(s).as_json()
    assert not out["conclusive"] and len(out["reasons"]) == 1
    assert out["reasons"][0].startswith("no excitation: RMS of e = 0 m < MIN_EXCITATION = 0.001 m")
    assert out["min_supply"] == 0.0
    assert out["fit"] is None and out["time_domain_index"] is None and out["shortage"] is None


def test_samples_that_are_not_numbers_give_no_numbers() -> None:
    s = proportional_loop(steps(2000, DT, seed=3, interval=5.0), DT)
    u = s.u.copy()
    u[10, 1], u[20, 1] = np.nan, np.inf
    out = analyze(Signals(s.t, s.e, u, s.r, DT)).as_json()
    assert out["reasons"] == ["bad samples: 2 values of e or u_h are not finite (NaN or inf)"]
    assert out["x"]["conclusive"] and out["y"]["reasons"][0].startswith("y: bad samples: 2 ")
    assert out["min_supply"] is None and out["time_domain_index"] is None


def test_an_operator_that_does_nothing_gives_no_response() -> None:
    s = proportional_loop(steps(2000, DT, seed=3, interval=5.0), DT)
    idle = Signals(s.t, s.e, np.zeros_like(s.u), s.r, DT)
    out = analyze(idle).as_json()
    assert out["reasons"][0].startswith("no response: RMS of u_h = 0 m/s < MIN_RESPONSE")
    assert out["time_domain_index"] == 0.0 and out["fit"] is None
    assert out["passive_band_upper"] == {"fit": None, "estimate": None}
    assert out["min_supply"] == 0.0  # no u_h: the running supply stays at 0, and says so


def test_noise_unrelated_to_e_is_low_coherence_and_a_poor_fit() -> None:
    rng = np.random.default_rng(9)
    s = proportional_loop(steps(N, DT, seed=3), DT)
    noise = Signals(s.t, s.e, rng.normal(0.0, 0.1, s.u.shape), s.r, DT)
    a = analyze(noise)
    out = a.as_json()
    assert not out["conclusive"]
    assert [r.split(":")[0] for r in out["reasons"]] == ["low coherence", "poor fit"]
    assert out["x"]["reasons"][0].startswith("x: low coherence: coherence > 0.5 in ")
    assert a.both.estimate is not None
    best = float(a.both.estimate.coherence.max())
    assert out["reasons"][0] == (
        f"low coherence: coherence > 0.5 in {a.both.estimate.coherent_bins} contiguous bins, "
        f"fewer than the 4 the estimate needs (best {best:.2f})"
    )
    assert out["fit"] is None and out["passive_band_upper"] == {"fit": None, "estimate": None}
    assert out["shortage"] is None and out["strict_index"] is None
    assert out["coherent_band"] is None
    assert out["time_domain_index"] is not None  # a plain ratio of sums: still backed
    assert a.both.estimate is not None and a.both.estimate.band is None


def test_the_estimates_passive_band_is_interpolated_where_re_g_turns() -> None:
    w = np.array([1.0, 2.0, 3.0, 4.0])
    assert passive_upper_estimate(w, np.array([1.0, 0.5, -0.5, 1.0])) == pytest.approx(2.5)
    assert passive_upper_estimate(w, np.array([1.0, 0.5, -1.5, 1.0])) == pytest.approx(2.25)
    assert passive_upper_estimate(w, np.array([1.0, 1.0, 1.0, 0.0])) == 4.0
    assert passive_upper_estimate(w, np.array([-1.0, 1.0, 1.0, 1.0])) == 1.0
    assert passive_upper_estimate(w, np.array([3.0, 0.0, -1.0, 1.0])) == pytest.approx(2.0)
    # Re G = 0 is passive (>= 0): the band runs on through it.
    assert passive_upper_estimate(w, np.array([1.0, 0.0, 0.0, -1.0])) == 3.0
    assert passive_upper_estimate(w, np.zeros(4)) == 4.0


def _layout_rows(extras: tuple[str, ...], names: list[str]) -> tuple[RowLayout, np.ndarray]:
    layout = RowLayout(1, extras)
    rows = np.zeros((600, layout.width))
    rows[:, layout.t] = np.arange(600) * 0.05
    cols = layout.columns()
    for i, name in enumerate(names):
        rows[:, cols.index(name)] = i + 1.0
    return layout, rows


def test_signals_read_what_the_operator_saw_and_sent() -> None:
    plain, rows = _layout_rows((), ["z_x", "z_y", "uh_x", "uh_y"])
    s = Signals.of_rows(rows, plain, (10.0, 20.0), 0.01)
    assert s.dt == pytest.approx(0.05) and s.r is None
    assert np.array_equal(s.t, rows[:, plain.t])
    # Whole numbers (a record of integers) are read as float64 m, m/s.
    whole = Signals.of_rows(rows.astype(np.int64), plain, (10, 20), 0.01)
    assert whole.e.dtype == whole.u.dtype == whole.t.dtype == np.float64
    assert np.array_equal(whole.e[0], [9.0, 18.0])
    assert np.array_equal(s.e[0], [9.0, 18.0]) and np.array_equal(s.u[0], [3.0, 4.0])
    extras = tuple(e for e in ("zshown", "uhsent", "qr") if e in EXTRAS)
    names = ["z_x", "z_y", "uh_x", "uh_y", "zshown_x", "zshown_y", "uhsent_x", "uhsent_y"]
    full, rows = _layout_rows(extras, [c for c in names if c in RowLayout(1, extras).columns()])
    rows[:, full.columns().index("qr_x")] = np.linspace(0.0, 1.0, 600)
    s = Signals.of_rows(rows, full, (10.0, 20.0), 0.01)
    assert s.r is not None and np.array_equal(s.r[:, 0], np.linspace(0.0, 1.0, 600))
    assert np.array_equal(s.e[-1], [1.0 - 5.0, 0.0 - 6.0])
    assert np.array_equal(s.u[0], [7.0, 8.0] if "uhsent" in extras else [3.0, 4.0])
    one = Signals.of_rows(rows[:1], full, (10.0, 20.0), 0.01)
    assert one.dt == 0.01
    assert Signals.of_rows(rows[:2], full, (10.0, 20.0), 0.01).dt == pytest.approx(0.05)
    # A qr column that stays put is a fixed reference: the direct estimate.
    rows[:, full.columns().index("qr_x")] = 3.0
    assert Signals.of_rows(rows, full, (10.0, 20.0), 0.01).r is None
    rows[5, full.columns().index("qr_y")] = 3.5
    assert Signals.of_rows(rows, full, (10.0, 20.0), 0.01).r is not None


def test_signals_of_a_recorded_trial() -> None:
    from server.figures.recorded import Recorded

    layout, rows = _layout_rows((), ["z_x", "z_y", "uh_x", "uh_y"])
    summary = {
        "scenario": {
            "robots": {"count": 1},
            "reference": {"position": [10.0, 20.0]},
            "sim": {"dt": 0.05},
        }
    }
    s = Signals.of_trial(Recorded(rows, summary, "t", layout.columns()))
    assert np.array_equal(s.e[0], [9.0, 18.0]) and np.array_equal(s.u[-1], [3.0, 4.0])
    assert s.dt == pytest.approx(0.05)
    one = Signals.of_trial(Recorded(rows[:1], summary, "t", layout.columns()))
    assert one.dt == 0.05


def test_the_study_row_is_the_pooled_analysis() -> None:
    s = proportional_loop(steps(4000, DT, seed=3, interval=5.0), DT)
    both = analyze(s).both
    row = identify.study_row(s)
    assert list(row) == list(identify.STUDY_COLUMNS)
    assert both.fit is not None
    assert row == {
        "op_gain": both.fit.gain,
        "op_delay": both.fit.delay,
        "op_lag": both.fit.lag,
        "op_vaf": both.fit.vaf,
        "passive_band_upper": both.passive_band_estimate,
        "shortage": both.shortage,
        "strict_index": both.strict_index,
        "time_domain_index": both.time_domain_index,
        "min_supply": both.min_supply,
    }
    short = identify.study_row(
        Signals(s.t[:100], s.e[:100], s.u[:100], s.r[:100] if s.r is not None else None, DT)
    )
    assert short == dict.fromkeys(identify.STUDY_COLUMNS)


def test_every_result_is_named_and_keeps_its_supply() -> None:
    s = proportional_loop(steps(4000, DT, seed=3, interval=5.0), DT)
    cases = [
        s,
        Signals(s.t[:100], s.e[:100], s.u[:100], None, DT),  # too few
        Signals(s.t, np.zeros_like(s.e), s.u, None, DT),  # no excitation
        Signals(s.t, s.e, np.zeros_like(s.u), None, DT),  # no response
        Signals(s.t, np.where(s.t[:, None] == s.t[7], np.nan, s.e), s.u, None, DT),  # bad
    ]
    for signals in cases:
        a = analyze(signals)
        assert (a.x.name, a.y.name, a.both.name) == ("x", "y", "both")
        for result in (a.x, a.y, a.both):
            assert result.supply.shape == (len(signals.t),)
    a = analyze(s)
    assert a.x.estimate is not None and a.x.estimate.instrumental
    assert a.both.estimate is not None and a.both.estimate.band is not None
    band = a.both.estimate.w[a.both.estimate.band]
    assert a.both.coherent_band == (float(band[0]), float(band[-1]))
    empty = analyze(Signals(s.t[:0], s.e[:0], s.u[:0], None, DT))
    assert empty.both.supply.shape == (0,) and empty.as_json()["samples"] == 0


def test_the_fewest_samples_are_enough_and_rms_is_per_tick() -> None:
    n = identify.MIN_SAMPLES
    s = proportional_loop(steps(n, DT, seed=3, interval=1.0), DT)
    assert not any("too few" in r for r in analyze(s).both.reasons)
    # 0.9 mm of error on every tick is below MIN_EXCITATION, however long the record.
    e = np.full((20000, 2), 0.0009 / math.sqrt(2))
    out = analyze(Signals(np.arange(20000) * DT, e, e, None, DT)).as_json()
    assert out["reasons"][0].startswith("no excitation: RMS of e = 0.0009 m")
    u = np.full((20000, 2), 0.00009 / math.sqrt(2))
    out = analyze(Signals(np.arange(20000) * DT, e * 10, u, None, DT)).as_json()
    assert out["reasons"][0].startswith("no response: RMS of u_h = 9e-05 m/s")


def test_each_limit_is_met_at_exactly_its_value(monkeypatch: pytest.MonkeyPatch) -> None:
    s = proportional_loop(steps(4000, DT, seed=3, interval=5.0), DT)
    e_rms = float(np.sqrt((s.e * s.e).sum(axis=1).mean()))
    u_rms = float(np.sqrt((s.u * s.u).sum(axis=1).mean()))
    fit = analyze(s).both.fit
    assert fit is not None
    vaf = fit.vaf
    monkeypatch.setattr(identify, "MIN_EXCITATION", e_rms)
    monkeypatch.setattr(identify, "MIN_RESPONSE", u_rms)
    monkeypatch.setattr(identify, "MIN_VAF", vaf)
    both = analyze(s).both
    assert both.reasons == () and both.fit is not None and both.fit.vaf == vaf


# -- issue 12's Done-when: the shipped scenarios, the kinematic plant ----------------------

ISSUE = "proportional:gain=0.8,vmax=2,reaction_delay=0.3,lag=0.2,noise=0.005"
PRECISION = (
    "precision:gain=0.8,vmax=2,reaction_delay=0.3,lead=0.4,lag=0.6,neuromuscular=0.1,remnant=0.005"
)


def shipped(
    name: str, operator: str, duration: float | None = None, **overrides: object
) -> Signals:
    """The operator's signals of a shipped scenario run headless on the kinematic plant."""
    from server import headless, scenario
    from server.operator import with_operator

    path = f"scenarios/{name}.toml"
    sc = with_operator(scenario.load(path, {"sim.plant": "kinematic", **overrides}), operator)
    res = headless.run(sc, duration=duration)
    assert res.layout is not None
    return Signals.of_rows(res.rows, res.layout, sc.reference.position, sc.sim.dt)


@pytest.mark.parametrize(
    ("delay", "lag"), [(0.3, 0.2), (0.5, 0.5), (0.15, 0.1)], ids=["issue", "slow", "quick"]
)
def test_identify_operator_recovers_the_proportional_operator(delay: float, lag: float) -> None:
    op = f"proportional:gain=0.8,vmax=2,reaction_delay={delay},lag={lag},noise=0.005"
    out = analyze(shipped("identify-operator", op)).as_json()
    assert out["conclusive"], out["reasons"]
    fit, band = out["fit"], out["passive_band_upper"]
    assert near(fit["gain"], 0.8, 0.10) and near(fit["delay"], delay, 0.10)
    assert near(fit["lag"], lag, 0.10)
    truth = proportional_passive_band(delay, lag)
    assert near(band["fit"], truth, 0.10) and near(band["estimate"], truth, 0.10)
    if (delay, lag) == (0.3, 0.2):
        assert truth == pytest.approx(3.29, abs=0.005)


def test_identify_operator_recovers_the_precision_model() -> None:
    from server.fitting import Fit

    out = analyze(shipped("identify-operator", PRECISION), "precision").as_json()
    assert out["conclusive"], out["reasons"]
    fit = out["fit"]
    for key, truth in (
        ("gain", 0.8),
        ("delay", 0.3),
        ("lead", 0.4),
        ("lag", 0.6),
        ("neuromuscular", 0.1),
    ):
        assert near(fit[key], truth, 0.10), key
    truth_band = Fit("precision", 0.8, 0.3, 0.6, 0.4, 0.1, 100.0).passive_band_upper(0.01)
    assert near(out["passive_band_upper"]["fit"], truth_band, 0.10)
    assert near(out["passive_band_upper"]["estimate"], truth_band, 0.10)


def test_the_delayed_network_does_not_change_the_operator_measured() -> None:
    """Through the 0.5 s scattering delay the same operator is measured the same: the
    analysis sees e and u_h, not the network between them."""
    out = analyze(shipped("identify-operator-delay", ISSUE)).as_json()
    assert out["conclusive"], out["reasons"]
    assert near(out["fit"]["gain"], 0.8, 0.10) and near(out["fit"]["delay"], 0.3, 0.10)
    assert near(out["passive_band_upper"]["estimate"], 3.29, 0.10)


def test_bad_and_short_shipped_trials_say_why_they_cannot_conclude() -> None:
    short = analyze(shipped("identify-operator", ISSUE, duration=3.0)).as_json()
    assert short["reasons"] == ["too few samples: 300 ticks < MIN_SAMPLES = 512"]
    # The reference fixed where the robots start: nothing moves the operator.
    still = shipped(
        "identify-operator",
        ISSUE,
        duration=60.0,
        **{"reference.motion": "none", "reference.position": [2.6, 1.6]},
    )
    out = analyze(still).as_json()
    assert [r.split(":")[0] for r in out["reasons"]] == ["no excitation"]
    assert out["fit"] is None and out["shortage"] is None and out["time_domain_index"] is None
    # An operator who hardly follows and mostly shakes: low coherence, a poor fit.
    noisy = analyze(
        shipped("identify-operator", "proportional:gain=0.02,vmax=2,noise=0.5", duration=60.0)
    ).as_json()
    assert [r.split(":")[0] for r in noisy["reasons"]] == ["low coherence", "poor fit"]
    assert noisy["fit"] is None and noisy["passive_band_upper"] == {"fit": None, "estimate": None}
    assert noisy["shortage"] is None and noisy["coherent_band"] is None


def test_the_study_columns_are_reserved_item_names() -> None:
    from server.study import RESERVED_NAMES

    assert set(identify.STUDY_COLUMNS) <= set(RESERVED_NAMES)
