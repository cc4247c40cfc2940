"""The paper's figures (server.figures): PNGs written, q_r's red dot where the axes put it,
the two-trial comparison, ``hrn plot``, and clear errors for bad input."""

from __future__ import annotations

import io
import json
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from server import figures, headless, scenario
from server.cli import main

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
#: Kinematic, strong coupling, 60 s: every robot is at q_r well before the end.
FAST = ["sim.plant=kinematic", "sim.duration=60", "graph.a=2.0", "graph.b=1.0",
        "operator.gain=1.0", "operator.vmax=0.5"]  # fmt: skip
RED = np.array([0xD6, 0x27, 0x28]) / 255.0


def _run(name: str, out: Path, extra: list[str] | None = None) -> Path:
    s = scenario.load(SCENARIOS / f"{name}.toml", [*FAST, *(extra or [])])
    headless.write(headless.run(s), out)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two short recorded trials: with delay (scattering) and without (direct)."""
    base = tmp_path_factory.mktemp("runs")
    return _run("paper-delay", base / "delay"), _run("paper-no-delay", base / "no-delay")


def _image(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img: np.ndarray = imread(io.BytesIO(data), format="png")
    return img


def test_every_figure_is_a_png_of_its_size(runs: tuple[Path, Path]) -> None:
    trial = figures.load(runs[0])
    for name, draw in figures.FIGURES.items():
        fig = draw(trial)
        data = figures.png(fig)
        assert len(data) > 20_000, name  # curves, labels, legend: not a blank canvas
        img = _image(data)
        w, h = fig.get_size_inches() * fig.dpi
        assert img.shape[:2] == (round(h), round(w)), name
        # Not one colour: something was drawn.
        assert img[..., :3].std() > 0.05, name


def test_red_dot_at_q_r_pixel(runs: tuple[Path, Path]) -> None:
    trial = figures.load(runs[0])
    fig = figures.trajectories(trial)
    img = _image(figures.png(fig))  # drawing fixes the layout; then the transform is final
    ax = fig.axes[0]
    px, py = ax.transData.transform(trial.q_r)
    row, col = round(img.shape[0] - py), round(px)
    patch = img[row - 1 : row + 2, col - 1 : col + 2, :3].reshape(-1, 3)
    assert np.abs(patch - RED).max(axis=1).min() < 0.08, patch
    # ...and a few dot radii away, no red: the dot is where q_r is, not a red smear.
    far = img[row - 12 : row + 13 : 24, col - 12 : col + 13 : 24, :3].reshape(-1, 3)
    assert (np.abs(far - RED).max(axis=1) > 0.2).all()


def test_trajectory_ends_near_q_r_in_data(runs: tuple[Path, Path]) -> None:
    trial = figures.load(runs[0])
    assert trial.n == 6 and trial.q.shape == (len(trial.t), 6, 2)
    assert np.linalg.norm(trial.z[-1] - trial.q_r) < 0.05
    np.testing.assert_allclose(trial.z, trial.q[:, [2, 3]].mean(axis=1), atol=1e-9)


def test_comparison_marks_arrivals_and_tabulates(runs: tuple[Path, Path]) -> None:
    delay, direct = figures.load(runs[0]), figures.load(runs[1])
    fig = figures.comparison(direct, delay)
    _image(figures.png(fig))
    texts = [c.get_text().get_text() for t in fig.axes[-1].tables for c in t.get_celld().values()]
    for tr in (direct, delay):
        arrival = tr.metrics["arrival_time"]
        assert arrival is not None
        assert f"{arrival:.1f} s" in texts
        assert str(tr.metrics["input_reversals"]) in texts
        assert tr.label in texts
    # Arrival times are vertical lines on the error axes.
    xs = {round(float(line.get_xdata()[0]), 6) for line in fig.axes[1].lines
          if len(set(line.get_xdata())) == 1}  # fmt: skip
    assert round(float(delay.metrics["arrival_time"]), 6) in xs


def test_comparison_of_a_trial_with_itself_names_both(runs: tuple[Path, Path]) -> None:
    a = figures.load(runs[0])
    fig = figures.comparison(a, a)
    labels = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
    assert labels[0] != labels[1]


def test_hrn_plot_writes_pngs(runs: tuple[Path, Path], tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "figs"
    assert main(["plot", str(runs[0]), "--compare", str(runs[1]), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["compare.png", "energy.png", "input.png", "positions.png", "trajectories.png"]
    assert "5 figures" in capsys.readouterr().out


def test_hrn_plot_defaults_to_the_trial_folder(runs: tuple[Path, Path], tmp_path: Path) -> None:
    folder = tmp_path / "t"
    shutil.copytree(runs[1], folder)
    assert main(["plot", str(folder / "samples.csv")]) == 0
    assert (folder / "trajectories.png").is_file()


def test_obstacles_of_every_kind_are_drawn(tmp_path: Path) -> None:
    out = _run("obstacle-course", tmp_path / "oc", ["sim.duration=2"])
    fig = figures.trajectories(figures.load(out))
    assert len(fig.axes[0].patches) == 1 + 4  # the field's frame and the four obstacles


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("missing", "no such folder"),
        ("no-samples", "no samples.csv here"),
        ("no-summary", "no summary.json beside samples.csv"),
        ("bad-json", "not valid JSON"),
        ("wrong-count", "samples have 32 columns, but the scenario's 3 robots need 20"),
        ("wrong-header", "column 2 is 'zx', expected 'z_x'"),
        ("no-rows", "no rows"),
        ("no-scenario", "no 'scenario' table"),
    ],
)
def test_bad_input_says_what_is_wrong(
    runs: tuple[Path, Path], tmp_path: Path, setup: str, message: str,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    folder = tmp_path / "bad"
    if setup != "missing":
        shutil.copytree(runs[0], folder)
    summary = folder / "summary.json"
    samples = folder / "samples.csv"
    if setup == "no-samples":
        samples.unlink()
    elif setup == "no-summary":
        summary.unlink()
    elif setup == "bad-json":
        summary.write_text("{not json")
    elif setup == "wrong-count":
        data = json.loads(summary.read_text())
        data["scenario"]["robots"]["count"] = 3
        summary.write_text(json.dumps(data))
    elif setup == "wrong-header":
        text = samples.read_text()
        samples.write_text(text.replace("z_x", "zx", 1))
    elif setup == "no-rows":
        samples.write_text(samples.read_text().splitlines()[0] + "\n")
    elif setup == "no-scenario":
        summary.write_text(json.dumps({"metrics": {}}))
    with pytest.raises(figures.FigureError, match=message.replace("(", r"\(")):
        figures.load(folder)
    assert main(["plot", str(folder)]) == 1
    assert message in capsys.readouterr().err


def test_unknown_figure_name_lists_the_known_ones(runs: tuple[Path, Path]) -> None:
    with pytest.raises(figures.FigureError, match="there are trajectories, positions"):
        figures.render("bogus", figures.load(runs[0]))


def test_trial_id_needs_a_token(monkeypatch: pytest.MonkeyPatch,
                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    monkeypatch.delenv("HRN_TOKEN", raising=False)
    assert main(["plot", "0123456789ab"]) == 1
    assert "needs the experimenter token" in capsys.readouterr().err


def test_unreachable_server_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    assert main(["plot", "0123456789ab", "--server", url, "--token", "x"]) == 1
    assert "cannot reach the server" in capsys.readouterr().err


def test_from_csv_matches_load(runs: tuple[Path, Path]) -> None:
    a = figures.load(runs[0])
    b = figures.from_csv((runs[0] / "samples.csv").read_bytes(), a.summary, "x")
    np.testing.assert_array_equal(a.rows, b.rows)


@pytest.mark.parametrize("label", ["$\\frac{$", "$x^$, p$01", "a\\$b $", "$$", "\\"])
def test_user_labels_are_drawn_as_plain_text(runs: tuple[Path, Path], label: str) -> None:
    # Issue 8 repro 7: a label with $...$ was read as mathtext and broke every figure.
    trial = figures.load(runs[0], label=label)
    other = figures.load(runs[1], label=label + " 2")
    for name, draw in figures.FIGURES.items():
        fig = draw(trial)
        _image(figures.png(fig))
        shown = [t.get_text() for t in fig.findobj(lambda o: hasattr(o, "get_text"))]
        assert any(figures.plain(label) in t for t in shown), name
    _image(figures.png(figures.comparison(trial, other)))
