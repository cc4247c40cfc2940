"""A sweep's map (server/figures/sweepmap.py) from small synthetic sweep folders
(tests/sweepfolders.py): which choices it refuses and how it says so, the medians and marks
of every cell, and ``hrn plot DIR`` on a sweep's folder (server/figures/plot.py). What it
reads of a folder is tests/test_sweepresults.py."""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.collections import PathCollection, QuadMesh
from matplotlib.colors import LogNorm
from matplotlib.image import imread

from server.figures import plot, sweepmap
from server.figures.recorded import FigureError
from server.figures.sweepmap import PASSIVITY_TOLERANCE, SweepResults
from tests.sweepfolders import DELAYS, GAINS, KINDS, write_sweep


@pytest.fixture
def swept(tmp_path: Path) -> Path:
    return write_sweep(tmp_path / "sweep")


KEYS = "keys: channel.kind, channel.delay, graph.a, sim.seed"
MEASURES = (
    "measures: arrival_time, final_max_error, path_length_1, contacts.total_events, "
    "passivity_excess"
)


@pytest.mark.parametrize(
    ("x", "y", "measure", "facet", "said"),
    [
        (
            None,
            None,
            "arrival_time",
            None,
            f"a sweep's map needs --x KEY and --measure NAME; {KEYS}; {MEASURES}",
        ),
        ("graph.a", None, None, None, "a sweep's map needs --x KEY and --measure NAME"),
        (
            "graph.b",
            None,
            "arrival_time",
            None,
            f"--x graph.b: not a swept key of this sweep; {KEYS}",
        ),
        ("graph.a", "a", "arrival_time", None, f"--y a: not a swept key of this sweep; {KEYS}"),
        (
            "graph.a",
            None,
            "arrival_time",
            "arrival_time",
            f"--facet arrival_time: not a swept key of this sweep; {KEYS}",
        ),
        (
            "graph.a",
            "graph.a",
            "arrival_time",
            None,
            "--y graph.a: already on another axis; give each key once",
        ),
        (
            "graph.a",
            "sim.seed",
            "arrival_time",
            "graph.a",
            "--facet graph.a: already on another axis",
        ),
        (
            "graph.a",
            None,
            "graph.a",
            None,
            f"--measure graph.a: not a measure of this sweep; {MEASURES}",
        ),
        ("graph.a", None, "run", None, "--measure run: not a measure"),
        ("graph.a", None, "path", None, "--measure path: not a measure"),
    ],
)
def test_a_bad_choice_names_the_option_and_lists_the_valid_ones(
    swept: Path, x: Any, y: Any, measure: Any, facet: Any, said: str
) -> None:
    r = sweepmap.load(swept)
    with pytest.raises(FigureError) as err:
        sweepmap.check(r, x, y, measure, facet)
    assert str(err.value) == said or str(err.value).startswith(said)
    with pytest.raises(FigureError):
        sweepmap.draw(r, x, y, measure, facet)


def test_a_facet_has_at_most_max_panels_values(tmp_path: Path) -> None:
    n = sweepmap.MAX_PANELS
    rows = [
        {"run": i, "hash": "h", "sim.seed": i, "graph.a": "1", "arrival_time": "1"}
        for i in range(n + 1)
    ]
    r = sweepmap.load(write_sweep(tmp_path / "s", grid={"graph.a": [1]}, rows=rows))
    assert sweepmap.check(r, "graph.a", None, "arrival_time", None)[0] == "graph.a"
    with pytest.raises(
        FigureError, match=rf"^--facet sim.seed: {n + 1} values, more panels than MAX_PANELS = {n}$"
    ):
        sweepmap.check(r, "graph.a", None, "arrival_time", "sim.seed")
    r2 = sweepmap.load(write_sweep(tmp_path / "t", grid={"graph.a": [1]}, rows=rows[:n]))
    assert sweepmap.check(r2, "graph.a", None, "arrival_time", "sim.seed")[3] == "sim.seed"


def test_flags_say_which_runs_never_arrived_and_which_broke_passivity(tmp_path: Path) -> None:
    t = PASSIVITY_TOLERANCE
    cells = [("1", "0.5", repr(t)), ("", "0.5", repr(t * 1.001)), ("2", "", ""), ("3", "0.1", "0")]
    rows = [
        {
            "run": i,
            "hash": "h",
            "graph.a": str(i),
            "arrival_time": a,
            "tracking_rms": m,
            "passivity_excess": p,
        }
        for i, (a, m, p) in enumerate(cells)
    ]
    r = sweepmap.load(
        write_sweep(tmp_path / "s", grid={"graph.a": [0, 1, 2, 3]}, seeds=1, rows=rows)
    )
    value, never, broke = sweepmap.flags(r, "tracking_rms")
    assert np.isnan(value[2]) and list(value[[0, 1, 3]]) == [0.5, 0.5, 0.1]
    assert never.tolist() == [False, True, True, False]  # arrival null, or the measure null
    assert broke.tolist() == [False, True, False, False]  # above the tolerance, not at it
    _, never, broke = sweepmap.flags(r, "arrival_time")
    assert never.tolist() == [False, True, False, False]
    # Without those columns nothing is marked but a null measure.
    rows = [{"run": 0, "hash": "h", "graph.a": "0", "tracking_rms": ""}]
    r = sweepmap.load(write_sweep(tmp_path / "t", grid={"graph.a": [0]}, seeds=1, rows=rows))
    _, never, broke = sweepmap.flags(r, "tracking_rms")
    assert never.tolist() == [True] and broke.tolist() == [False]


def test_each_cell_is_the_median_over_the_other_keys_with_its_counts(swept: Path) -> None:
    r = sweepmap.load(swept)
    scat, dela = sweepmap.panels(r, "channel.delay", "graph.a", "arrival_time", "channel.kind")
    assert (scat.title, dela.title) == ("channel.kind = scattering", "channel.kind = delayed")
    assert scat.xs == ("0.25", "1.0", "4.0") and scat.ys == ("0.2", "2.0")
    expect = np.array([[50 + 10 * a * d + 0.5 for d in DELAYS] for a in GAINS])
    np.testing.assert_allclose(scat.median, expect, rtol=0, atol=1e-12)
    assert scat.runs.tolist() == [[2, 2, 2], [2, 2, 2]]
    assert scat.never.tolist() == [[0, 0, 0], [0, 0, 0]] and not scat.broke.any()
    # delayed: a x T > 1 never arrives; (1.0, 0.2) only seed 0 arrived: its median is that run.
    assert dela.never.tolist() == [[0, 1, 0], [0, 2, 2]]
    assert dela.median[0, 1] == 50 + 10 * 0.2 * 1.0
    assert np.isnan(dela.median[1, 1:]).all() and dela.median[1, 0] == 50 + 10 * 2.0 * 0.25 + 0.5
    assert dela.broke.tolist() == [[2, 2, 2], [2, 2, 2]]  # 0.3 a > 0.01 everywhere
    # No facet: one panel, over both kinds and both seeds.
    (one,) = sweepmap.panels(r, "channel.delay", "graph.a", "arrival_time", None)
    assert one.title == "" and one.runs.tolist() == [[4, 4, 4], [4, 4, 4]]
    assert one.median[0, 0] == np.median([50.5, 51.5, 50.5, 51.5])
    assert one.broke.tolist() == [[2, 2, 2], [2, 2, 2]]
    # A line: one row.
    (line,) = sweepmap.panels(r, "graph.a", None, "final_max_error", None)
    assert line.ys == ("",) and line.runs.tolist() == [[12, 12]]
    assert line.median[0, 1] == np.median([1e-6, 2e-6] * 3 + [0.5, 0.5, 2.0, 2.0, 8.0, 8.0])


def test_the_scale_is_logarithmic_only_over_a_wide_positive_span() -> None:
    span = sweepmap.LOG_SPAN
    log = sweepmap.norm(np.array([1e-3, np.nan, 1e-3 * span]))
    assert isinstance(log, LogNorm) and (log.vmin, log.vmax) == (1e-3, 1e-3 * span)
    lin = sweepmap.norm(np.array([1e-3, 1e-3 * span * 0.99]))
    assert not isinstance(lin, LogNorm) and (lin.vmin, lin.vmax) == (1e-3, 1e-3 * span * 0.99)
    assert not isinstance(sweepmap.norm(np.array([0.0, 5.0])), LogNorm)
    assert not isinstance(sweepmap.norm(np.array([-1.0, 500.0])), LogNorm)
    flat = sweepmap.norm(np.array([2.0, 2.0]))
    assert flat.vmin < 2.0 < flat.vmax
    zero = sweepmap.norm(np.array([0.0]))
    assert (zero.vmin, zero.vmax) == (-0.5, 0.5)
    empty = sweepmap.norm(np.array([np.nan]))
    assert (empty.vmin, empty.vmax) == (0.0, 1.0)


def _marks(ax: Any) -> tuple[set[tuple[float, float]], set[tuple[float, float]]]:
    """The (x, y) of the never-arrived crosses and of the broke-passivity rings of ``ax``."""
    never: set[tuple[float, float]] = set()
    broke: set[tuple[float, float]] = set()
    for c in ax.collections:
        if not isinstance(c, PathCollection) or c.get_zorder() not in (3, 4):
            continue
        at = {(float(x), float(y)) for x, y in c.get_offsets()}
        if c.get_zorder() == 3:
            broke |= at
        elif c.get_zorder() == 4:
            never |= at
    return never, broke


def test_a_heat_map_has_a_panel_per_facet_with_its_cells_and_marks(swept: Path) -> None:
    r = sweepmap.load(swept)
    fig = sweepmap.draw(r, "channel.delay", "graph.a", "arrival_time", "channel.kind")
    maps = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert len(maps) == 2 and len(fig.axes) == 3  # and the colour bar
    scat, dela = maps
    assert scat.get_title() == "channel.kind = scattering"
    assert [t.get_text() for t in scat.get_xticklabels()] == ["0.25", "1.0", "4.0"]
    assert [t.get_text() for t in scat.get_yticklabels()] == ["0.2", "2.0"]
    assert (scat.get_xlabel(), scat.get_ylabel()) == ("channel.delay", "graph.a")
    (mesh,) = [c for c in dela.collections if isinstance(c, QuadMesh)]
    data = mesh.get_array()
    assert data is not None and np.ma.count_masked(data) == 2
    assert _marks(scat) == (set(), set())
    never, broke = _marks(dela)
    assert never == {(1.0, 0.0), (1.0, 1.0), (2.0, 1.0)}
    assert broke == {(float(j), float(i)) for i in range(2) for j in range(3)}
    assert len(dela.patches) == 2  # the two cells no run has a value in, hatched
    assert fig.get_suptitle() == "paper-delay: arrival_time, median over sim.seed"
    # Both panels share one colour scale.
    (m2,) = [c for c in scat.collections if isinstance(c, QuadMesh)]
    assert m2.norm is mesh.norm


def test_a_line_per_facet_value_when_there_is_one_axis(swept: Path) -> None:
    fig = sweepmap.draw(sweepmap.load(swept), "channel.delay", None, "arrival_time", "channel.kind")
    (ax,) = fig.axes
    lines = ax.get_lines()
    assert [ln.get_label() for ln in lines] == [
        "channel.kind = scattering",
        "channel.kind = delayed",
    ]
    np.testing.assert_allclose(lines[0].get_xdata(), DELAYS)
    assert ax.get_yscale() == "linear"
    never, broke = _marks(ax)
    assert {x for x, _ in never} == {1.0, 4.0} and {x for x, _ in broke} == set(DELAYS)
    assert fig.get_suptitle() == "paper-delay: arrival_time, median over graph.a, sim.seed"
    # A measure over a wide span: a log axis; a key of words: one tick per word.
    fig = sweepmap.draw(sweepmap.load(swept), "channel.kind", None, "final_max_error")
    (ax,) = fig.axes
    assert ax.get_yscale() == "log"
    assert [t.get_text() for t in ax.get_xticklabels()] == ["scattering", "delayed"]
    assert [ln.get_xdata().tolist() for ln in ax.get_lines()] == [[0.0, 1.0]]  # by rank


def test_a_random_key_draws_every_run_as_a_point(tmp_path: Path) -> None:
    rows = [
        {
            "run": i,
            "hash": str(i),
            "graph.a": repr(0.1 + i / 7),
            "channel.kind": k,
            "arrival_time": "" if i == 2 else repr(10.0 + i),
            "passivity_excess": "1" if i == 4 else "0",
        }
        for i, k in enumerate(["delayed", "scattering"] * 3)
    ]
    folder = write_sweep(
        tmp_path / "r",
        grid={"channel.kind": KINDS},
        seeds=1,
        rows=rows,
        random={"graph.a": [0.1, 1.0], "samples": 3, "seed": 3},
    )
    r = sweepmap.load(folder)
    fig = sweepmap.draw(r, "graph.a", "channel.kind", "arrival_time")
    ax = fig.axes[0]
    never, broke = _marks(ax)
    # Runs 2 and 4 are delayed, the first kind in the rows: rank 0 up.
    assert never == {(0.1 + 2 / 7, 0.0)} and broke == {(0.1 + 4 / 7, 0.0)}
    assert fig.get_suptitle() == "paper-delay: arrival_time, every run"
    fig = sweepmap.draw(r, "graph.a", None, "arrival_time", "channel.kind")
    titles = [ax.get_title() for ax in fig.axes]
    assert titles == ["channel.kind = delayed", "channel.kind = scattering"]
    assert [len(ax.collections[0].get_offsets()) for ax in fig.axes] == [3, 3]  # its own runs
    # A run without a value sits on the floor of its panel (the least value drawn).
    never, broke = _marks(fig.axes[0])
    assert never == {(0.1 + 2 / 7, 10.0)} and broke == {(0.1 + 4 / 7, 14.0)}


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="hrn")
    plot.add_command(parser.add_subparsers(dest="command"))
    return parser.parse_args(["plot", *argv])


def test_hrn_plot_writes_the_map_beside_the_sweep_unless_told(
    swept: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ("--x", "channel.delay", "--y", "graph.a", "--measure", "arrival_time")
    assert plot.cmd_plot(parse(str(swept), *argv, "--facet", "channel.kind")) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{swept}: map of arrival_time in ")
    assert out[1] == f"  wrote {swept / 'map-arrival_time.png'}"
    h, w = imread(swept / "map-arrival_time.png").shape[:2]
    assert w > h > 100
    there = tmp_path / "figs" / "m.png"
    assert plot.cmd_plot(parse(str(swept), *argv, "--out", str(there))) == 0
    assert there.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sweepmap.default_out(swept, "x") == swept / "map-x.png"


def test_hrn_plot_errors_on_a_sweep_are_one_line(
    swept: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert plot.cmd_plot(parse(str(swept), "--x", "graph.b", "--measure", "arrival_time")) == 1
    assert capsys.readouterr().err == f"error: --x graph.b: not a swept key of this sweep; {KEYS}\n"
    assert plot.cmd_plot(parse(str(swept), "--compare", str(swept))) == 1
    assert capsys.readouterr().err == "error: --compare: only for trials, not a sweep's folder\n"
    assert not list(swept.glob("*.png"))
    trial = tmp_path / "trial"
    trial.mkdir()
    assert plot.cmd_plot(parse(str(trial), "--x", "a", "--facet", "b")) == 1
    assert capsys.readouterr().err == (
        "error: --x, --facet: only for a sweep's folder (one with sweep.json); "
        f"{trial} is a trial\n"
    )


def test_render_is_the_pngs_bytes(swept: Path) -> None:
    data = sweepmap.render(swept, "graph.a", None, "arrival_time")
    assert data[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_real_sweeps_folder_draws_its_map(tmp_path: Path) -> None:
    """hrn sweep's own output (server.sweep), not a synthetic one: its keys and measures
    are read, and the delayed scheme's runs are marked as breaking passivity."""
    from server.sweep import run_sweep, sweep_of

    doc = {
        "scenario": "why-scattering",
        "fixed": {"sim.duration": 20.0},
        "grid": {"channel.kind": ["scattering", "delayed"], "channel.delay": [0.5, 1.0]},
    }
    run_sweep(sweep_of(doc, "test", tmp_path), tmp_path / "out", workers=1)
    r = sweepmap.load(tmp_path / "out")
    assert r.keys == ("channel.kind", "channel.delay") and r.label == "why-scattering"
    assert {"arrival_time", "final_max_error", "passivity_excess", "path_length_6"} <= set(
        r.measures
    )
    assert not {"run", "hash", "path", "reason"} & set(r.measures)
    (scat, dela) = sweepmap.panels(r, "channel.delay", None, "final_max_error", "channel.kind")
    assert scat.broke.sum() == 0 and dela.broke.tolist() == [[1, 1]]
    assert scat.never.tolist() == [[1, 1]]  # 20 s is too short for anyone to arrive
    fig = sweepmap.draw(r, "channel.delay", "channel.kind", "passivity_excess")
    assert fig.axes[0].get_ylabel() == "channel.kind"


def test_choice_errors_carry_the_option_and_the_value(swept: Path) -> None:
    r = sweepmap.load(swept)
    cases = [
        ((None, None, "arrival_time", None), ("x", None)),
        (("graph.a", None, None, None), ("measure", None)),
        (("graph.b", None, "arrival_time", None), ("x", "graph.b")),
        (("graph.a", "nope", "arrival_time", None), ("y", "nope")),
        (("graph.a", None, "arrival_time", "nope"), ("facet", "nope")),
        (("graph.a", "graph.a", "arrival_time", None), ("y", "graph.a")),
        (("graph.a", None, "arrival_time", "graph.a"), ("facet", "graph.a")),
        (("graph.a", None, "run", None), ("measure", "run")),
    ]
    for args, (option, value) in cases:
        with pytest.raises(sweepmap.ChoiceError) as err:
            sweepmap.check(r, *args)
        assert (err.value.option, err.value.value) == (option, value), args
    rows = [{"run": i, "hash": "h", "sim.seed": i, "arrival_time": "1"} for i in range(13)]
    many = sweepmap.load(write_sweep(tmp := swept.parent / "many", grid={}, rows=rows))
    with pytest.raises(sweepmap.ChoiceError) as err:
        sweepmap.check(many, "sim.seed", None, "arrival_time", "sim.seed")
    assert (err.value.option, err.value.value) == ("facet", "sim.seed")
    assert tmp.is_dir()


def test_a_sweep_without_keys_says_none(tmp_path: Path) -> None:
    rows = [{"run": 0, "hash": "h", "arrival_time": "1"}]
    r = sweepmap.load(write_sweep(tmp_path / "s", grid={}, seeds=1, rows=rows))
    assert r.keys == ()
    with pytest.raises(FigureError, match=r"^--x a: not a swept key of this sweep; keys: none$"):
        sweepmap.check(r, "a", None, "arrival_time", None)


def test_a_title_names_only_the_keys_a_median_is_over(tmp_path: Path) -> None:
    rows = [
        {"run": i, "hash": "h", "graph.a": a, "graph.b": "1", "sim.seed": s, "arrival_time": "1"}
        for i, (a, s) in enumerate(itertools.product(["1", "2"], ["0", "1"]))
    ]
    grid = {"graph.a": [1, 2], "graph.b": [1]}
    r = sweepmap.load(write_sweep(tmp_path / "s", grid=grid, rows=rows))
    fig = sweepmap.draw(r, "graph.a", None, "arrival_time")
    assert fig.get_suptitle() == "paper-delay: arrival_time, median over sim.seed"  # not graph.b
    fig = sweepmap.draw(r, "graph.a", "sim.seed", "arrival_time")
    assert fig.get_suptitle() == "paper-delay: arrival_time, one run per cell"


def test_long_numbers_are_shortened_on_the_ticks_and_many_thinned() -> None:
    assert sweepmap._short("0.30000000000000004") == "0.3"
    assert sweepmap._short("0.1234") == "0.1234"  # six characters: as written
    assert sweepmap._short("0.12345") == "0.1235"
    assert sweepmap._short("scattering") == "scattering"
    at: list[list[int]] = []
    labels: list[list[str]] = []
    sweepmap._ticks(at.append, labels.append, [str(k) for k in range(25)])
    assert at == [list(range(0, 25, 3))] and labels[0][:3] == ["0", "3", "6"]
    sweepmap._ticks(at.append, labels.append, [str(k) for k in range(12)])
    assert at[1] == list(range(12))


def test_a_run_without_a_value_sits_on_the_floor_or_at_zero() -> None:
    got = sweepmap._floored(np.array([np.nan, 3.0]), np.array([2.0, np.nan, 5.0]))
    assert got.tolist() == [2.0, 3.0]
    assert sweepmap._floored(np.array([np.nan]), np.array([np.nan])).tolist() == [0.0]


def test_a_flat_scale_is_centred_on_its_value() -> None:
    flat = sweepmap.norm(np.array([2.0, 2.0]))
    assert (flat.vmin, flat.vmax) == (2.0 - 1.0 - 0.5, 2.0 + 1.0 + 0.5)
    neg = sweepmap.norm(np.array([-4.0]))
    assert (neg.vmin, neg.vmax) == (-4.0 - 2.0 - 0.5, -4.0 + 2.0 + 0.5)


def test_counts_are_integers_and_passivity_flags_booleans(swept: Path, tmp_path: Path) -> None:
    r = sweepmap.load(swept)
    (one,) = sweepmap.panels(r, "channel.delay", "graph.a", "arrival_time", None)
    assert one.runs.dtype == one.never.dtype == one.broke.dtype == np.int64
    rows = [{"run": 0, "hash": "h", "graph.a": "1", "arrival_time": "1"}]
    bare = sweepmap.load(write_sweep(tmp_path / "b", grid={"graph.a": [1]}, seeds=1, rows=rows))
    _, never, broke = sweepmap.flags(bare, "arrival_time")
    assert never.dtype == broke.dtype == np.bool_


def _one_run_cells(folder: Path) -> SweepResults:
    """Two delays x two gains, one run each: (0.1, 1) never arrived, (1.0, 2) broke."""
    rows = []
    for i, (d, a) in enumerate(itertools.product(["0.1", "1.0"], ["1", "2"])):
        rows.append(
            {
                "run": i,
                "hash": "h",
                "channel.delay": d,
                "graph.a": a,
                "arrival_time": "" if (d, a) == ("0.1", "1") else repr(10.0 + i),
                "passivity_excess": "0.5" if (d, a) == ("1.0", "2") else "0",
            }
        )
    grid = {"channel.delay": [0.1, 1.0], "graph.a": [1, 2]}
    return sweepmap.load(write_sweep(folder, grid=grid, seeds=1, rows=rows))


def test_a_heat_maps_cells_sit_on_their_values_with_a_colour_bar(tmp_path: Path) -> None:
    r = _one_run_cells(tmp_path / "s")
    fig = sweepmap.draw(r, "channel.delay", "graph.a", "arrival_time")
    ax, bar = fig.axes
    assert ax.get_xlim() == (-0.5, 1.5) and ax.get_ylim() == (-0.5, 1.5)
    (mesh,) = [c for c in ax.collections if isinstance(c, QuadMesh)]
    corners = mesh.get_coordinates()
    assert corners[0, 0].tolist() == [-0.5, -0.5] and corners[-1, -1].tolist() == [1.5, 1.5]
    assert mesh.get_cmap().name == sweepmap.CMAP
    assert bar.get_label() == "<colorbar>" and bar.get_ylabel() == "arrival_time"
    never, broke = _marks(ax)  # one run each is enough to mark a cell
    assert never == {(0.0, 0.0)} and broke == {(1.0, 1.0)}
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == [
        "a run never arrived",
        f"a run broke passivity (passivity_excess > {PASSIVITY_TOLERANCE:g})",
        "no run has a value",
    ]
    lines = sweepmap.draw(r, "channel.delay", None, "arrival_time", "graph.a")
    (ax,) = lines.axes
    assert [ln.get_marker() for ln in ax.get_lines()] == ["o", "o"]
    assert len({ln.get_color() for ln in ax.get_lines()}) == 2
    never, broke = _marks(ax)
    assert never == {(0.1, 12.0)} and broke == {(1.0, 13.0)}  # on the floor of its line
    assert len(lines.legends[0].get_texts()) == 2


def test_marks_are_drawn_up_to_max_marked_cells_an_axis(tmp_path: Path) -> None:
    def sweep(n: int) -> SweepResults:
        rows = [
            {"run": i, "hash": "h", "graph.a": str(i), "graph.b": "1", "arrival_time": ""}
            for i in range(n)
        ]
        grid = {"graph.a": list(range(n)), "graph.b": [1]}
        return sweepmap.load(write_sweep(tmp_path / str(n), grid=grid, seeds=1, rows=rows))

    n = sweepmap.MAX_MARKED
    never, _ = _marks(sweepmap.draw(sweep(n), "graph.a", "graph.b", "arrival_time").axes[0])
    assert len(never) == n
    never, _ = _marks(sweepmap.draw(sweep(n + 1), "graph.a", "graph.b", "arrival_time").axes[0])
    assert never == set()


def test_points_share_one_colour_scale_over_every_run(tmp_path: Path) -> None:
    rows = [
        {"run": i, "hash": str(i), "graph.a": repr(0.1 + i / 7), "channel.kind": k,
         "arrival_time": repr(10.0 + i)}
        for i, k in enumerate(["delayed", "scattering"] * 2)
    ]  # fmt: skip
    folder = write_sweep(
        tmp_path / "r",
        grid={"channel.kind": KINDS},
        seeds=1,
        rows=rows,
        random={"graph.a": [0.1, 1.0], "samples": 2, "seed": 3},
    )
    r = sweepmap.load(folder)
    fig = sweepmap.draw(r, "channel.kind", "graph.a", "arrival_time")  # the random key up
    assert fig.get_suptitle() == "paper-delay: arrival_time, every run"
    ax, bar = fig.axes
    (shown,) = [c for c in ax.collections if c.get_zorder() not in (3, 4)]
    assert shown.get_cmap().name == sweepmap.CMAP
    assert (shown.norm.vmin, shown.norm.vmax) == (10.0, 13.0)
    assert len(shown.get_offsets()) == 4 and bar.get_ylabel() == "arrival_time"


def test_render_draws_what_it_is_asked(swept: Path) -> None:
    args = ("channel.delay", "graph.a", "arrival_time", "channel.kind")
    from server.figures.canvas import png

    assert sweepmap.render(swept, *args) == png(sweepmap.draw(sweepmap.load(swept), *args))
    assert sweepmap.render(swept, *args[:3]) != sweepmap.render(swept, *args)
    assert sweepmap.render(swept, args[0], None, args[2]) != sweepmap.render(swept, *args[:3])
