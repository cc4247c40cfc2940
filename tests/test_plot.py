"""``hrn plot`` (server/figures/plot.py): which trial it opens (a folder, a samples.csv, a
server's trial id with its token), where the PNGs go, what it prints, and its errors."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest
from matplotlib.image import imread

from server import headless
from server.figures import plot
from server.figures.canvas import DPI, new_figure
from server.figures.recorded import FigureError, Recorded
from server.scenario import Scenario
from tests.servers import FAST


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "fast-run"
    s = Scenario.parse({**FAST, "sim": {**FAST["sim"], "duration": 0.3}})
    headless.write(headless.run(s), out)
    return out


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hrn")
    plot.add_command(parser.add_subparsers(dest="command"))
    return parser.parse_args(["plot", *argv])


def test_the_command_line(folder: Path) -> None:
    args = parse(str(folder))
    assert args.func is plot.cmd_plot
    assert (args.trial, args.compare, args.out, args.server, args.token) == (
        str(folder),
        None,
        None,
        None,
        None,
    )
    args = parse("0123456789ab", "--compare", "x", "--out", "o", "--server", "u", "--token", "t")
    assert (args.compare, args.out, args.server, args.token) == ("x", "o", "u", "t")


def test_the_help_says_what_each_argument_is(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    parser = argparse.ArgumentParser(prog="hrn")
    sub = parser.add_subparsers(dest="command")
    plot.add_command(sub)
    said = "    plot      draw the paper's figures of a trial, or a sweep's map (PNG)"
    assert said in parser.format_help()
    text = " ".join(sub.choices["plot"].format_help().split())
    for said in (
        "usage: hrn plot [-h] [--compare OTHER] [--out OUT] [--x KEY] [--y KEY] "
        "[--measure NAME] [--facet KEY] [--server URL] [--token TOKEN] DIR_OR_TRIAL",
        "Draw the paper's figures of a recorded trial: trajectories, x(t) and y(t), u_h(t), "
        "the energy balance; with --compare, both trials overlaid. A trial is a folder written "
        "by hrn run, or the id of a trial on a running server. On a sweep's folder (written "
        "by hrn sweep, with sweep.json): the map of one measure over --x (and --y), the median "
        "over every other swept key (seeds), one panel per value of --facet; runs that never "
        "arrived and runs that broke passivity marked.",
        "DIR_OR_TRIAL a folder with samples.csv and summary.json, a server's trial id, or a "
        "sweep's folder",
        "--compare OTHER a second trial to compare with",
        "--out OUT folder for the PNGs (default: the trial's folder, or ./TRIAL-figures for a "
        "server's trial); for a sweep, the PNG file (default DIR/map-MEASURE.png)",
        "--x KEY a sweep's map: the swept key across",
        "--y KEY a sweep's map: the swept key up (a heat map; none: lines)",
        "--measure NAME a sweep's map: the measure (a results.csv column)",
        "--facet KEY a sweep's map: one panel per value of KEY",
        "--server URL the server of a trial id (default HRN_URL, else http://127.0.0.1:8000)",
        "--token TOKEN the experimenter token (default HRN_TOKEN)",
    ):
        assert said in text, said


def test_write_draws_every_figure_and_the_comparison(
    folder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Small figures of our own stand in for the paper's (test_figures draws those): one of
    # a pixel wide per figure, so that each file can be told from the others.
    widths = {"trajectories": 1.0, "positions": 2.0, "input": 3.0, "energy": 4.0}
    trial = plot.load(folder)

    def draw(tr: Recorded, w: float) -> Any:
        assert tr is trial
        return new_figure(w / DPI, 1 / DPI)

    def compare(a: Recorded, b: Recorded) -> Any:
        assert a is trial and b is trial
        return new_figure(5 / DPI, 1 / DPI)

    figures = {name: (lambda tr, w=w: draw(tr, w)) for name, w in widths.items()}
    monkeypatch.setattr(plot, "FIGURES", figures)
    monkeypatch.setattr(plot, "comparison", compare)
    written = plot.write(trial, tmp_path / "a" / "b", other=trial)
    names = [*widths, "compare"]
    assert written == [tmp_path / "a" / "b" / f"{n}.png" for n in names]
    for k, path in enumerate(written):
        assert imread(path).shape[:2] == (1, k + 1), path
    again = plot.write(trial, tmp_path / "a" / "b")  # the folder exists: fine
    assert again == written[:4]


@pytest.fixture
def drawn(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, Path, str | None]]:
    """plot.write, recorded instead of drawn (drawing is test_write's)."""
    calls: list[tuple[str, Path, str | None]] = []

    def write(trial: Recorded, out: Path, other: Recorded | None = None) -> list[Path]:
        calls.append((trial.label, out, None if other is None else other.label))
        return [out / "one.png", out / "two.png"]

    monkeypatch.setattr(plot, "write", write)
    return calls


def test_the_pngs_go_beside_the_trial_unless_told(
    folder: Path,
    tmp_path: Path,
    drawn: list[Any],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    assert plot.cmd_plot(parse(str(folder))) == 0
    assert plot.cmd_plot(parse(str(folder / "samples.csv"))) == 0
    assert plot.cmd_plot(parse(str(folder), "--out", str(tmp_path / "o"))) == 0
    assert plot.cmd_plot(parse(str(folder), "--compare", str(folder))) == 0
    assert drawn == [
        ("fast", folder, None),
        ("fast", folder, None),
        ("fast", tmp_path / "o", None),
        ("fast", folder, "fast"),
    ]
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("fast: 2 figures in ") and out[0].endswith(" s")
    assert 0.0 <= float(out[0].split(" in ")[1][:-2]) < 600  # seconds it took, not a clock
    assert out[1:3] == [f"  wrote {folder / 'one.png'}", f"  wrote {folder / 'two.png'}"]
    # A server's trial: into TRIAL-figures here.
    monkeypatch.chdir(tmp_path)
    trial = plot.load(folder)
    monkeypatch.setattr(plot, "fetch", lambda url, token, spec: trial)
    assert plot.cmd_plot(parse("0123456789ab", "--token", "t")) == 0
    assert drawn[-1] == ("fast", Path("0123456789ab-figures"), None)


def test_a_trial_id_is_fetched_from_the_server_with_the_token(
    folder: Path, drawn: list[Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    trial = plot.load(folder)
    fetched: list[tuple[str, str, str]] = []

    def fetch(url: str, token: str, spec: str) -> Recorded:
        fetched.append((url, token, spec))
        return trial

    monkeypatch.setattr(plot, "fetch", fetch)
    monkeypatch.delenv("HRN_URL", raising=False)
    monkeypatch.delenv("HRN_TOKEN", raising=False)
    assert plot.cmd_plot(parse("0123456789ab", "--token", "t1")) == 0
    monkeypatch.setenv("HRN_URL", "http://lab:9000")
    monkeypatch.setenv("HRN_TOKEN", "env-token")
    assert plot.cmd_plot(parse("0123456789ab")) == 0
    assert plot.cmd_plot(parse("0123456789ab", "--server", "http://x:1", "--token", "t2")) == 0
    argv = ("0123456789ab", "--compare", "ba9876543210", "--server", "http://y:2")
    assert plot.cmd_plot(parse(*argv)) == 0
    assert fetched == [
        ("http://127.0.0.1:8000", "t1", "0123456789ab"),
        ("http://lab:9000", "env-token", "0123456789ab"),
        ("http://x:1", "t2", "0123456789ab"),
        ("http://y:2", "env-token", "0123456789ab"),
        ("http://y:2", "env-token", "ba9876543210"),
    ]


def test_a_folder_named_like_a_trial_id_is_a_folder(
    folder: Path, tmp_path: Path, drawn: list[Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    monkeypatch.chdir(tmp_path)
    shutil.copytree(folder, tmp_path / "0123456789ab")
    assert plot.cmd_plot(parse("0123456789ab")) == 0
    assert drawn == [("fast", Path("0123456789ab"), None)]


def test_errors_are_one_line_and_exit_1(
    folder: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("HRN_TOKEN", raising=False)
    assert plot.cmd_plot(parse("0123456789ab")) == 1
    assert capsys.readouterr().err == (
        "error: 0123456789ab: a trial on a server needs the experimenter token: --token T or "
        "HRN_TOKEN\n"
    )
    assert plot.cmd_plot(parse(str(tmp_path / "nothing"))) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path / 'nothing'}: no such folder")

    def broken(*a: Any) -> list[Path]:
        raise FigureError("cannot draw")

    monkeypatch.setattr(plot, "write", broken)  # e.g. an obstacle of an unknown kind
    assert plot.cmd_plot(parse(str(folder))) == 1
    assert capsys.readouterr() == ("", "error: cannot draw\n")
