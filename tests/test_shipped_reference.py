"""The shipped scenarios with a moving reference (identify-operator, identify-operator-delay),
and a trial with q_r(t) through everything that reads rows: hrn run's files, the figures,
the server's database, its samples.csv, its summary and its figures."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from server import figures, headless, scenario
from server.operator import with_operator
from server.reference import Motion
from server.rows import RowLayout
from tests.apps import App, in_process

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
#: The issue's operator for identification, on the kinematic plant.
CHECK = "proportional:gain=0.8,vmax=2,reaction_delay=0.3,lag=0.2,noise=0.005"
RED = np.array([0xD6, 0x27, 0x28]) / 255.0


def load(name: str, *overrides: str) -> scenario.Scenario:
    return scenario.load(SCENARIOS / f"{name}.toml", ["sim.plant=kinematic", *overrides])


@pytest.mark.parametrize(
    ("name", "paper"),
    [("identify-operator", "paper-no-delay"), ("identify-operator-delay", "paper-delay")],
)
def test_the_identification_scenarios_are_the_papers_robots_with_the_labs_steps(
    name: str, paper: str
) -> None:
    s = scenario.load(SCENARIOS / f"{name}.toml")
    p = scenario.load(SCENARIOS / f"{paper}.toml")
    assert s.name == name
    same = ("field", "robots", "graph", "channel", "operator", "display", "obstacles")
    for key in same:
        assert getattr(s.resolved(), key) == getattr(p.resolved(), key), key
    assert s.sim.dt == p.sim.dt and s.sim.seed == p.sim.seed
    r = s.reference
    assert (r.motion, r.interval, r.jump, r.moves) == ("steps", 15.0, (0.3, 0.5), 10)
    m = Motion.of(s)
    assert m.rest == 150.0 < s.sim.duration  # it rests after the last jump
    q = m.block(0, round(s.sim.duration / s.sim.dt))
    jumps = np.flatnonzero(np.any(np.diff(q, axis=0) != 0, axis=1)) + 1
    assert jumps.tolist() == [1500 * i for i in range(1, 11)]
    lengths = np.hypot(*(q[jumps] - q[jumps - 1]).T)
    assert lengths.min() >= 0.3 and lengths.max() <= 0.5


@pytest.mark.parametrize("name", ["identify-operator", "identify-operator-delay"])
def test_the_check_operator_tracks_every_jump_and_the_network_stays_passive(name: str) -> None:
    s = with_operator(load(name), CHECK)
    run = headless.run(s)
    rl, m = run.layout, run.summary["metrics"]
    assert rl.qr is not None
    np.testing.assert_array_equal(run.rows[:, rl.qr], Motion.of(s).block(0, len(run.rows)))
    # z comes near each new q_r within its 15 s (the operator is fast: gain 0.8, vmax 2 m/s;
    # the robots it does not command pull z back, so within 10 cm, not at it)
    e = np.hypot(*(run.rows[:, rl.z] - run.rows[:, rl.qr]).T)
    for i in range(1, 11):
        assert e[1500 * i + 1499] < 0.1, i
        assert e[1500 * i] > 0.25  # right after the jump: the whole jump to go
    assert m["z_arrival_time"] is not None and 150.0 <= m["z_arrival_time"] < 180.0
    assert 0.05 < m["tracking_rms"] < 0.2
    assert m["passivity_excess"] < 2e-4


def test_a_trial_with_q_r_t_writes_reads_back_and_draws_its_trail(tmp_path: Path) -> None:
    s = with_operator(load("identify-operator", "sim.duration=40"), CHECK)
    run = headless.run(s)
    headless.write(run, tmp_path)
    header = (tmp_path / "samples.csv").read_text().partition("\n")[0].split(",")
    assert header[-5:] == ["qr_x", "qr_y", "S_rob", "S_ch", "W"]
    trial = figures.load(tmp_path)
    assert trial.moving and trial.layout == run.layout
    np.testing.assert_allclose(trial.reference, run.rows[:, run.layout.qr], rtol=1e-11)
    again = trial.summary["metrics"]
    assert again["tracking_rms"] == run.summary["metrics"]["tracking_rms"]
    # the rows measure as the run did (the figures' own fallback when a summary has none)
    bare = figures.Recorded(trial.rows, {"scenario": trial.scenario}, "bare", header)
    assert bare.metrics["tracking_rms"] == pytest.approx(again["tracking_rms"], rel=1e-9)
    assert bare.metrics["arrival_time"] == again["arrival_time"]
    for name, draw in figures.FIGURES.items():
        assert len(figures.png(draw(trial))) > 20_000, name
    # The red trail passes through q_r's positions: the dot at the last, red at the first.
    fig = figures.trajectories(trial)
    img = imread(io.BytesIO(figures.png(fig)), format="png")
    ax = fig.axes[0]
    for point, near in ((trial.reference[-1], 0.08), (trial.reference[0], 0.25),
                        (trial.reference[2000], 0.25)):  # fmt: skip
        px, py = ax.transData.transform(point)
        row, col = round(img.shape[0] - py), round(px)
        patch = img[row - 2 : row + 3, col - 2 : col + 3, :3].reshape(-1, 3)
        assert np.abs(patch - RED).max(axis=1).min() < near, point


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path) as running:
        yield running


def test_a_live_trial_with_a_moving_reference_records_exports_and_draws(app: App) -> None:
    overrides = {
        "reference.motion": "steps",
        "reference.interval": 0.1,
        "reference.moves": 2,
        "sim.duration": 0.3,
    }
    tid = app.create(overrides=overrides, operator="proportional")["id"]
    app.act(tid, "start")
    app.wait_state(tid, "finished")
    r = app.http.get(f"/api/trials/{tid}/samples.csv")
    assert r.status_code == 200
    rows = list(csv.reader(io.StringIO(r.text)))
    layout = RowLayout.of_columns(rows[0])
    assert "qr" in layout.extras and layout.extras[:2] == ("D", "zshown")
    data = np.array(rows[1:], dtype=float)
    rec = app.server.recorder.trial(tid)
    assert rec is not None
    s = scenario.Scenario.parse(rec.scenario)
    assert layout.qr is not None
    np.testing.assert_allclose(data[:, layout.qr], Motion.of(s).block(0, 30), rtol=1e-11)
    assert len(np.unique(data[:, layout.qr], axis=0)) == 3
    summary = app.http.get(f"/api/trials/{tid}/summary.json").json()
    assert summary == json.loads(str(rec.summary))
    assert summary["scenario"]["reference"]["motion"] == "steps"
    assert summary["metrics"]["tracking_rms"] > 0
    png = app.http.get(f"/api/trials/{tid}/figures/trajectories.png")
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
