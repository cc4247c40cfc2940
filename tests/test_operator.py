"""Operator models: the proportional law and its variants, waypoints, replay, the CLI spec."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import export, headless
from server.operator import (
    Idle,
    OperatorModel,
    Precision,
    Proportional,
    Replay,
    Waypoints,
    make_operator,
    parse_spec,
    saturate,
    with_operator,
)
from server.scenario import Scenario, ScenarioError
from server.transfer import transfer


def test_saturate_caps_speed_and_keeps_direction() -> None:
    assert saturate(0.3, 0.4, 1.0) == (0.3, 0.4)
    vx, vy = saturate(3.0, 4.0, 0.2)
    assert math.hypot(vx, vy) == pytest.approx(0.2)
    assert vx / vy == pytest.approx(0.75)


def test_proportional_law() -> None:
    QR = np.array([1.0, 1.0])
    op = Proportional(gain=0.5, vmax=0.2, dt=0.01)
    assert op.command(0.0, np.array([0.9, 1.2]), QR) == pytest.approx((0.05, -0.1))
    far = op.command(0.01, np.array([-5.0, 1.0]), QR)
    assert math.hypot(*far) == pytest.approx(0.2) and far[0] > 0


def test_reaction_delay_sees_old_z() -> None:
    QR = np.array([0.0, 0.0])
    op = Proportional(gain=1.0, vmax=10.0, dt=0.01, reaction_delay=0.05)
    out = [op.command(k * 0.01, np.array([float(k), 0.0]), QR)[0] for k in range(10)]
    # For the first 5 ticks it still sees z(0) = 0; then z five ticks old.
    assert out[:6] == [0.0] * 6
    assert out[6:] == [-1.0, -2.0, -3.0, -4.0]


def test_lag_is_first_order() -> None:
    QR = np.array([1.0, 0.0])
    op = Proportional(gain=1.0, vmax=10.0, dt=0.01, lag=0.5)
    z = np.zeros(2)
    u = [op.command(k * 0.01, z, QR)[0] for k in range(50)]
    assert u[-1] == pytest.approx(1.0 - math.exp(-50 * 0.01 / 0.5), rel=1e-9)
    assert all(a < b for a, b in itertools.pairwise(u))


def test_noise_is_seeded() -> None:
    QR = np.array([1.0, 0.0])

    def run(seed: int) -> list[tuple[float, float]]:
        op = Proportional(gain=0.1, vmax=10.0, dt=0.01, noise=0.05, seed=seed)
        return [op.command(0.0, np.zeros(2), QR) for _ in range(20)]

    assert run(3) == run(3)
    assert run(3) != run(4)
    assert np.std([u[1] for u in run(3)]) > 0.01


def test_waypoints_visit_targets_in_order_then_q_r() -> None:
    QR = np.array([0.0, 0.0])
    op = Waypoints([(1.0, 0.0), (1.0, 1.0)], reach=0.1, gain=1.0, vmax=10.0, dt=0.01)
    assert op.command(0, np.array([0.0, 0.0]), QR) == pytest.approx((1.0, 0.0))
    assert op.command(0, np.array([0.95, 0.0]), QR) == pytest.approx((0.05, 1.0))
    assert op.index == 1
    assert op.command(0, np.array([1.0, 0.95]), QR) == pytest.approx((-1.0, -0.95))
    assert op.index == 2


def test_replay_reproduces_a_recorded_run(tmp_path: Path) -> None:
    s = Scenario.parse({"sim": {"plant": "kinematic"}, "operator": {"noise": 0.02}})
    first = headless.run(s, duration=30)
    headless.write(first, tmp_path / "a")
    replayed = with_operator(s, f"replay:file={tmp_path / 'a' / 'samples.csv'}")
    second = headless.run(replayed, duration=30)
    np.testing.assert_allclose(second.rows[:, 3:5], first.rows[:, 3:5], atol=1e-12)
    np.testing.assert_allclose(second.rows[:, 5:-3], first.rows[:, 5:-3], atol=1e-10)


def test_replay_through_a_command_link_is_delayed_once_not_twice(tmp_path: Path) -> None:
    """With a command link the robots' uh lags the operator by d ticks; the file keeps the
    command as sent (uhsent), and a replay sends that through the same link, so the robots
    get exactly what they got the first time."""
    s = Scenario.parse(
        {
            "sim": {"plant": "kinematic"},
            "operator": {"noise": 0.02},
            "display": {"command_delay": 0.2},
        }
    )
    d = 20
    first = headless.run(s, duration=30)
    rl = first.layout
    assert rl is not None and rl.uhsent is not None
    sent, got = first.rows[:, rl.uhsent], first.rows[:, rl.u_h]
    np.testing.assert_array_equal(got[d:], sent[:-d])  # the link delays by d ticks
    headless.write(first, tmp_path / "a")
    played = Replay(tmp_path / "a" / "samples.csv")
    assert played.columns == ("uhsent_x", "uhsent_y")
    replayed = with_operator(s, f"replay:file={tmp_path / 'a' / 'samples.csv'}")
    second = headless.run(replayed, duration=30)
    np.testing.assert_allclose(second.rows[:, rl.u_h], got, rtol=0, atol=1e-12)
    np.testing.assert_allclose(second.rows[:, rl.uhsent], sent, rtol=0, atol=1e-12)
    np.testing.assert_allclose(second.rows[:, rl.q], first.rows[:, rl.q], rtol=0, atol=1e-10)
    # A file without uhsent (before it existed) plays uh: delayed by the link again.
    header, rows = export.read_samples(tmp_path / "a" / "samples.csv")
    old = tmp_path / "old.csv"
    t, ux, uy = (header.index(c) for c in ("t", "uh_x", "uh_y"))
    old.write_text(
        "t,uh_x,uh_y\n" + "".join(f"{r[t]!r},{r[ux]!r},{r[uy]!r}\n" for r in rows.tolist())
    )
    assert Replay(old).columns == ("uh_x", "uh_y")
    twice = headless.run(with_operator(s, f"replay:file={old}"), duration=30)
    np.testing.assert_allclose(twice.rows[2 * d :, rl.u_h], sent[: -2 * d], rtol=0, atol=1e-12)
    assert np.abs(twice.rows[:, rl.u_h] - got).max() > 1e-3


def test_replay_refuses_a_file_without_the_columns(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ScenarioError, match="uh_x"):
        Replay(bad)


def test_spec_parsing() -> None:
    assert parse_spec("proportional:gain=0.5,vmax=0.2") == {
        "model": "proportional",
        "gain": 0.5,
        "vmax": 0.2,
    }
    assert parse_spec("waypoints:points=[[1.6,2.0],[0.5,0.6]],reach=0.1") == {
        "model": "waypoints",
        "points": [[1.6, 2.0], [0.5, 0.6]],
        "reach": 0.1,
    }
    assert parse_spec("replay:file=out/samples.csv")["file"] == "out/samples.csv"
    with pytest.raises(ScenarioError, match="expected MODEL:key=value"):
        parse_spec("proportional:gain")


def test_spec_is_validated_like_the_scenario() -> None:
    s = Scenario()
    with pytest.raises(ScenarioError, match=r"operator\.gain: must be > 0"):
        with_operator(s, "proportional:gain=-1")
    with pytest.raises(ScenarioError, match=r"operator\.model"):
        with_operator(s, "telepathy:gain=1")
    with pytest.raises(ScenarioError, match="unknown key in operator"):
        with_operator(s, "proportional:gian=1")
    op = make_operator(with_operator(s, "proportional:gain=0.25"))
    assert isinstance(op, Proportional) and op.gain == 0.25 and op.vmax == 0.2


def test_waypoints_on_a_timetable() -> None:
    QR = np.array([0.0, 0.0])
    op = Waypoints(
        [(1.0, 0.0), (2.0, 0.0)],
        reach=0.1,
        times=[0.0, 5.0],
        gain=1.0,
        vmax=10.0,
        dt=0.01,
    )
    z = np.array([1.0, 0.0])  # at the first point, but its time is not up
    assert op.command(1.0, z, QR) == pytest.approx((0.0, 0.0))
    assert op.command(5.0, z, QR) == pytest.approx((1.0, 0.0))  # second point from t = 5
    assert op.command(6.0, np.array([2.0, 0.0]), QR) == pytest.approx((-2.0, 0.0))  # then q_r


def test_velocity_script() -> None:
    QR = np.array([0.0, 0.0])
    op = Waypoints(
        [],
        reach=0.1,
        velocities=[(0.0, 0.1, 0.0), (2.0, 0.0, -0.5)],
        gain=1.0,
        vmax=0.2,
        dt=0.01,
    )
    z = np.zeros(2)
    assert op.command(0.0, z, QR) == pytest.approx((0.1, 0.0))
    assert op.command(1.99, z, QR) == pytest.approx((0.1, 0.0))
    assert op.command(2.0, z, QR) == pytest.approx((0.0, -0.2))  # capped at vmax


def test_waypoint_options_are_validated() -> None:
    s = Scenario()
    with pytest.raises(ScenarioError, match="one time per point"):
        with_operator(s, "waypoints:points=[[1,1]],times=[0,1]")
    with pytest.raises(ScenarioError, match="not both"):
        with_operator(s, "waypoints:points=[[1,1]],velocities=[[0,0.1,0]]")
    with pytest.raises(ScenarioError, match="time order"):
        with_operator(s, "waypoints:velocities=[[5,0.1,0],[1,0,0]]")
    op = make_operator(with_operator(s, "waypoints:velocities=[[0,0.1,0]]"))
    assert isinstance(op, Waypoints) and op.script == [(0.0, 0.1, 0.0)]


# -- what make_operator passes on, the spec's edges, replay's ends, waypoint boundaries -------


def test_make_operator_passes_every_option_of_the_scenario() -> None:
    s = Scenario.parse(
        {
            "operator": {"gain": 0.8, "vmax": 0.3, "reaction_delay": 0.03, "lag": 0.2},
            "sim": {"seed": 7},
        }
    )
    s = s.model_copy(update={"operator": s.operator.model_copy(update={"noise": 0.05})})
    made = make_operator(s)
    QR = np.array(s.reference.position)
    direct = Proportional(0.8, 0.3, 0.01, reaction_delay=0.03, lag=0.2, noise=0.05, seed=7)
    other_seed = Proportional(0.8, 0.3, 0.01, reaction_delay=0.03, lag=0.2, noise=0.05, seed=0)
    zs = [np.array([2.0 - 0.01 * k, 1.5]) for k in range(40)]
    got = [made.command(k * 0.01, z, QR) for k, z in enumerate(zs)]
    assert got == [direct.command(k * 0.01, z, QR) for k, z in enumerate(zs)]
    assert got != [other_seed.command(k * 0.01, z, QR) for k, z in enumerate(zs)]


def test_make_operator_passes_the_timetable_and_none_is_idle() -> None:
    s = Scenario.parse(
        {"operator": {"model": "waypoints", "points": [[1.0, 1.0], [2.0, 1.0]], "times": [0, 5]}}
    )
    op = make_operator(s)
    assert isinstance(op, Waypoints) and op.times == [0.0, 5.0]
    idle = make_operator(Scenario.parse({"operator": {"model": "none"}}))
    assert idle.command(3.0, np.array([0.0, 0.0]), np.ones(2)) == (0.0, 0.0)


def test_noise_is_added_to_the_law_from_the_seeded_generator() -> None:
    """u_h = law + N(0, noise^2) per axis, the draws of numpy's default_rng(seed)."""
    QR = np.array([1.0, 0.5])
    op = Proportional(gain=0.5, vmax=10.0, dt=0.01, noise=0.05)  # seed 0
    rng = np.random.default_rng(0)
    for _ in range(5):
        nx, ny = rng.normal(0.0, 0.05, 2)
        assert op.command(0.0, np.zeros(2), QR) == pytest.approx((0.5 + nx, 0.25 + ny), abs=1e-15)


def test_lag_starts_from_rest_on_both_axes() -> None:
    QR = np.array([1.0, 0.0])
    op = Proportional(gain=1.0, vmax=10.0, dt=0.01, lag=0.5)
    first = op.command(0.0, np.zeros(2), QR)
    assert first[1] == 0.0 and first[0] == pytest.approx(1.0 - math.exp(-0.01 / 0.5))


def test_spec_splits_at_the_first_colon_and_equals_sign() -> None:
    assert parse_spec("replay:file=C:/runs/a=b.csv") == {
        "model": "replay",
        "file": "C:/runs/a=b.csv",
    }
    assert parse_spec("waypoints:points=[[1,2]],reach=0.1,file=X.csv,vmax={}") == {
        "model": "waypoints",
        "points": [[1, 2]],
        "reach": 0.1,
        "file": "X.csv",
        "vmax": {},
    }


def test_a_bad_spec_names_the_option_and_the_spec() -> None:
    with pytest.raises(ScenarioError) as info:
        parse_spec("proportional:gain")
    p = info.value.problems[0]
    assert (info.value.source, p.field, p.value) == (
        "--operator",
        "--operator",
        "proportional:gain",
    )
    with pytest.raises(ScenarioError) as info:
        with_operator(Scenario(), "proportional:gain=-1")
    assert info.value.source == "--operator"


def test_a_spec_keeps_the_scenarios_gain_and_vmax_and_nothing_else() -> None:
    s = Scenario.parse({"operator": {"gain": 0.7, "vmax": 0.3, "lag": 0.4, "reach": 0.2}})
    w = with_operator(s, "waypoints:points=[[1.0,1.0]]")
    assert (w.operator.model, w.operator.gain, w.operator.vmax) == ("waypoints", 0.7, 0.3)
    assert (w.operator.lag, w.operator.reach) == (0.0, 0.05)  # back to the defaults
    p = with_operator(s, "proportional:gain=0.2")
    assert (p.operator.gain, p.operator.vmax) == (0.2, 0.3)
    assert with_operator(s, "proportional:vmax=0.1").operator.gain == 0.7
    assert with_operator(s, None) is s


def write_csv(path: Path, rows: list[list[float]]) -> Path:
    lines = ["t,z_x,z_y,uh_x,uh_y"] + [f"{t},0,0,{ux},{uy}" for t, ux, uy in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_replay_is_zero_before_the_first_sample_and_after_the_last(tmp_path: Path) -> None:
    op = Replay(write_csv(tmp_path / "r.csv", [[1.0, 0.1, 0.2], [1.5, -0.1, 0.3]]))
    assert op.command(0.5, np.zeros(2), np.zeros(2)) == (0.0, 0.0)
    assert op.command(1.0, np.zeros(2), np.zeros(2)) == (0.1, 0.2)
    assert op.command(1.49, np.zeros(2), np.zeros(2)) == (0.1, 0.2)
    assert op.command(1.5, np.zeros(2), np.zeros(2)) == (-0.1, 0.3)
    assert op.command(1.8, np.zeros(2), np.zeros(2)) == (0.0, 0.0)
    empty = Replay(write_csv(tmp_path / "e.csv", []))
    assert empty.command(0.0, np.zeros(2), np.zeros(2)) == (0.0, 0.0)


def test_replay_error_names_the_field_and_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ScenarioError) as info:
        Replay(bad)
    p = info.value.problems[0]
    assert (info.value.source, p.field, p.value) == ("operator.file", "operator.file", str(bad))


def test_velocity_script_is_zero_before_its_first_row() -> None:
    QR = np.array([0.0, 0.0])
    op = Waypoints([], reach=0.1, velocities=[(1.0, 0.1, 0.05)], gain=1.0, vmax=1.0, dt=0.01)
    assert op.command(0.5, np.zeros(2), QR) == (0.0, 0.0)
    assert op.command(1.0, np.zeros(2), QR) == pytest.approx((0.1, 0.05))


def test_waypoints_reach_is_inclusive_and_q_r_is_the_last_target() -> None:
    QR = np.array([0.0, 0.0])
    op = Waypoints([(1.0, 0.0)], reach=0.25, gain=1.0, vmax=10.0, dt=0.01)
    assert op.command(0.0, np.array([0.75, 0.0]), QR) == pytest.approx((-0.75, 0.0))  # reached
    assert op.index == 1
    assert op.command(0.0, np.array([0.0, 0.0]), QR) == (0.0, 0.0)  # at q_r: stays there
    assert op.index == 1


def test_timetable_with_three_points() -> None:
    QR = np.array([0.0, 0.0])
    op = Waypoints(
        [(1.0, 0.0), (2.0, 0.0), (3.0, 0.0)],
        reach=0.1,
        times=[0.0, 5.0, 10.0],
        gain=1.0,
        vmax=10.0,
        dt=0.01,
    )
    z = np.zeros(2)
    assert op.command(4.5, z, QR) == pytest.approx((1.0, 0.0))  # first point until t = 5
    assert op.command(6.0, z, QR) == pytest.approx((2.0, 0.0))  # second from 5
    assert op.command(10.0, z, QR) == pytest.approx((3.0, 0.0))  # third from 10


# -- precision: McRuer's model, its keys, its remnant; vmax for every model -------------------


def test_precision_is_built_from_its_keys_and_a_spec() -> None:
    s = with_operator(
        Scenario(),
        "precision:gain=1.5,reaction_delay=0.2,lead=0.6,lag=0.1,neuromuscular=0.12,remnant=0.01",
    )
    op = make_operator(s)
    assert isinstance(op, Precision) and (op.gain, op.vmax) == (1.5, 0.2)
    assert op.unit == transfer("precision", 0.01, 1.0, 0.2, 0.1, 0.6, 0.12)
    assert op._remnant == 0.01 and op._beta == pytest.approx(math.exp(-0.01 / 0.12))


@pytest.mark.parametrize("key", ["lead", "neuromuscular", "remnant"])
@pytest.mark.parametrize("model", ["proportional", "waypoints", "none"])
def test_precision_keys_are_refused_for_other_models(key: str, model: str) -> None:
    with pytest.raises(ScenarioError) as info:
        with_operator(Scenario(), f"{model}:{key}=0.3")
    p = info.value.problems[0]
    assert (p.field, p.value) == (f"operator.{key}", 0.3)
    assert p.message == f"{key} belongs to model 'precision' only (the model is {model!r})"


def test_precision_has_a_remnant_not_a_noise() -> None:
    with pytest.raises(ScenarioError) as info:
        with_operator(Scenario(), "precision:noise=0.01")
    p = info.value.problems[0]
    assert (p.field, p.value) == ("operator.noise", 0.01) and "operator.remnant" in p.message
    with pytest.raises(ScenarioError, match=r"operator\.remnant"):
        with_operator(Scenario(), "precision:remnant=-0.1")


def test_a_precision_model_without_time_constants_is_k_e_delayed_and_capped() -> None:
    """No lead, lags or remnant: u_h = sat(K e(t - tau)), proportional without its lag."""
    op = Precision(2.0, 10.0, 0.01, reaction_delay=0.02)
    qr = np.array([1.0, 2.0])
    out = [op.command(k * 0.01, np.array([0.01 * k, 2.0]), qr) for k in range(5)]
    assert out[:3] == [(2.0, 0.0)] * 3  # e(0) until the two-tick delay line fills
    assert out[3:] == [(2.0 * (1.0 - 0.01), 0.0), (2.0 * (1.0 - 0.02), 0.0)]
    op = Precision(0.5, 0.5, 0.01)
    assert op.command(0.0, np.zeros(2), qr) == pytest.approx((0.5 / math.sqrt(5), 1 / math.sqrt(5)))


def remnant_of(tn: float, ticks: int, seed: int = 5) -> np.ndarray:
    """The remnant alone: e = 0 (z = q_r), no speed limit in reach."""
    op = Precision(1.0, 1e9, 0.01, lead=0.5, lag=0.1, neuromuscular=tn, remnant=0.02, seed=seed)
    z = np.array([0.3, 0.7])
    return np.array([op.command(k * 0.01, z, z) for k in range(ticks)])


@pytest.mark.parametrize("tn", [0.0, 0.1])
def test_the_remnants_rms_is_remnant_and_it_is_filtered_by_the_neuromuscular_lag(
    tn: float,
) -> None:
    """N = 100 000 ticks, two axes. The remnant is AR(1) with beta = exp(-h/T_N) (0 for
    white); mean(r^2) then has relative standard deviation sqrt(2 (1 + b^2)/((1 - b^2) 2N)),
    0.71% for beta = 0.905 (0.22% white), so the RMS has half of that: 5 sigma is 1.8%
    (0.6%). The lag-1 autocorrelation's standard deviation is about sqrt((1 - b^2)/2N),
    at most 0.0023: 5 sigma is 0.012."""
    n = 100_000
    r = remnant_of(tn, n)
    beta = math.exp(-0.01 / tn) if tn > 0 else 0.0
    sd = math.sqrt(2 * (1 + beta**2) / ((1 - beta**2) * 2 * n)) / 2
    assert np.sqrt((r**2).mean()) == pytest.approx(0.02, rel=5 * sd)
    rho = float((r[1:] * r[:-1]).sum() / (r**2).sum())
    assert rho == pytest.approx(beta, abs=5 * math.sqrt(1 / (2 * n)))
    assert abs(r.mean()) < 5 * 0.02 * math.sqrt((1 + beta) / ((1 - beta) * 2 * n))


def test_the_remnant_is_stationary_from_the_first_tick_and_seeded() -> None:
    """The first tick's remnant over 2000 seeds (4000 values): its RMS has relative standard
    deviation sqrt(2/4000)/2 = 1.1%, so within 5.6% of remnant (5 sigma)."""
    first = np.array([remnant_of(0.1, 1, seed)[0] for seed in range(2000)])
    assert np.sqrt((first**2).mean()) == pytest.approx(0.02, rel=0.056)
    np.testing.assert_array_equal(remnant_of(0.1, 50, 3), remnant_of(0.1, 50, 3))
    assert not np.array_equal(remnant_of(0.1, 50, 3), remnant_of(0.1, 50, 4))


def models_of_every_kind(tmp_path: Path, vmax: float) -> dict[str, OperatorModel]:
    fast = write_csv(tmp_path / "fast.csv", [[0.0, 3.0, -4.0], [0.5, 0.1, 0.0], [1.0, -9, 9]])
    kw: dict[str, Any] = dict(gain=5.0, vmax=vmax, dt=0.01, reaction_delay=0.05)
    return {
        "proportional": Proportional(lag=0.1, noise=0.5, **kw),
        "precision": Precision(lead=1.0, lag=0.05, neuromuscular=0.1, remnant=0.5, **kw),
        "precision-lead-only": Precision(lead=2.0, **kw),
        "waypoints": Waypoints([(5.0, 5.0)], 0.1, noise=0.5, **kw),
        "script": Waypoints([], 0.1, velocities=[(0.0, 3.0, 3.0)], **kw),
        "replay": Replay(fast, vmax),
        "none": Idle(),
    }


def test_vmax_holds_for_every_model(tmp_path: Path) -> None:
    vmax = 0.2
    rng = np.random.default_rng(2)
    for name, op in models_of_every_kind(tmp_path, vmax).items():
        speeds = []
        z = np.zeros(2)
        for k in range(400):
            if k % 50 == 0:  # far off for long enough for the lags to reach the limit
                z = rng.normal(0.0, 3.0, 2)
            u = op.command(k * 0.01, z, np.array([1.0, -1.0]))
            speeds.append(math.hypot(*u))
        assert max(speeds) <= vmax * (1 + 1e-12), name
        if name != "none":
            assert max(speeds) > 0.99 * vmax, name  # the limit was reached, so it was tested


def test_make_operator_caps_a_replay_at_the_scenarios_vmax(tmp_path: Path) -> None:
    fast = write_csv(tmp_path / "fast.csv", [[0.0, 3.0, -4.0]])
    op = make_operator(with_operator(Scenario(), f"replay:file={fast},vmax=0.5"))
    assert op.command(0.0, np.zeros(2), np.zeros(2)) == pytest.approx((0.3, -0.4))


def test_every_model_aims_at_the_moving_reference() -> None:
    """q_r(t) is what each aiming model sees (and the reaction delay delays it with z)."""
    kw: dict[str, Any] = dict(gain=1.0, vmax=10.0, dt=0.01, reaction_delay=0.03)
    for op in (Proportional(**kw), Precision(**kw), Waypoints([], 0.1, **kw)):
        z = np.array([0.5, 0.5])
        out = [op.command(k * 0.01, z, np.array([0.5 + 0.1 * k, 0.5])) for k in range(8)]
        # e(t - 3 ticks) = 0.1 (k - 3), the first sample before that
        want = [0.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.4]
        np.testing.assert_allclose([u[0] for u in out], want, rtol=0, atol=1e-12)
        assert all(u[1] == 0.0 for u in out)


def test_the_remnant_is_the_ar1_of_the_seeded_draws() -> None:
    """r[-1] ~ N(0, remnant^2), then r[k] = beta r[k-1] + remnant sqrt(1 - beta^2) w[k], the
    draws of default_rng(seed) in that order (seed 0 by default), added to each axis."""
    sigma, tn, h = 0.03, 0.1, 0.01
    beta = math.exp(-h / tn)
    op = Precision(1.0, 1e9, h, neuromuscular=tn, remnant=sigma)  # seed 0
    rng = np.random.default_rng(0)
    r = rng.normal(0.0, sigma, 2)
    z = np.array([0.2, -0.1])
    for k in range(20):
        r = beta * r + rng.normal(0.0, sigma * math.sqrt(1 - beta**2), 2)
        got = op.command(k * h, z, z)
        np.testing.assert_allclose(got, r, rtol=1e-13, atol=1e-16)


def test_precision_has_no_reaction_delay_by_default() -> None:
    op = Precision(1.0, 10.0, 0.01)
    qr = np.zeros(2)
    assert op.command(0.0, np.array([1.0, 0.0]), qr) == (-1.0, 0.0)
    assert op.command(0.01, np.array([2.0, -1.0]), qr) == (-2.0, 1.0)


def test_a_waypoint_is_aimed_at_on_both_axes() -> None:
    op = Waypoints([(1.0, 2.0)], reach=0.1, gain=1.0, vmax=10.0, dt=0.01)
    assert op.command(0.0, np.array([0.0, 0.5]), np.zeros(2)) == pytest.approx((1.0, 1.5))


def test_make_operator_gives_waypoints_their_noise() -> None:
    s = Scenario.parse({"operator": {"model": "waypoints", "points": [[1.0, 1.0]], "noise": 0.05}})
    op, quiet = make_operator(s), Waypoints([(1.0, 1.0)], 0.05, gain=0.5, vmax=0.2, dt=0.01)
    z, qr = np.array([0.95, 1.0]), np.zeros(2)
    assert op.command(0.0, z, qr) != quiet.command(0.0, z, qr)


def test_replay_says_which_column_it_missed(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("t,uhsent_x,uh_y\n1,2,3\n")
    with pytest.raises(ScenarioError) as info:
        Replay(bad)
    assert info.value.problems[0].message == (
        "cannot replay: expected a samples.csv with t and uhsent_x, uhsent_y or uh_x, uh_y "
        "('uh_x' is not in list)"
    )
