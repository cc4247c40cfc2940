"""A sweep's results (server/figures/sweepresults.py) from small synthetic sweep folders
(tests/sweepfolders.py): the swept keys, the measures and the label it reads, a key's
values in order, a measure's column, and what it says of a folder that is not a sweep's.
tests/test_sweepmap.py draws the maps of them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.figures import sweepresults
from server.figures.recorded import FigureError
from server.figures.sweepresults import SweepResults
from tests.sweepfolders import write_sweep


@pytest.fixture
def swept(tmp_path: Path) -> Path:
    return write_sweep(tmp_path / "sweep")


def test_it_reads_the_swept_keys_and_the_measures(swept: Path) -> None:
    r = sweepresults.load(swept)
    assert r.keys == ("channel.kind", "channel.delay", "graph.a", "sim.seed")
    assert r.measures == (
        "arrival_time",
        "final_max_error",
        "path_length_1",
        "contacts.total_events",
        "passivity_excess",
    )
    assert r.random == frozenset()
    assert len(r.rows) == 24 and r.rows[3]["graph.a"] == "2.0"
    assert r.label == "paper-delay"
    assert sweepresults.is_sweep(swept) and not sweepresults.is_sweep(swept.parent)


def test_a_scenario_path_labels_it_by_its_stem_and_no_name_by_the_folder(tmp_path: Path) -> None:
    a = write_sweep(tmp_path / "a")
    doc = json.loads((a / "sweep.json").read_text())
    doc["sweep"]["scenario"] = "../scenarios/why-scattering.toml"
    (a / "sweep.json").write_text(json.dumps(doc))
    assert sweepresults.load(a).label == "why-scattering"
    del doc["sweep"]["scenario"]
    (a / "sweep.json").write_text(json.dumps(doc))
    assert sweepresults.load(a).label == "a"


def test_a_random_key_is_a_swept_key_drawn_not_gridded(tmp_path: Path) -> None:
    rows = [
        {
            "run": i,
            "hash": str(i),
            "graph.a": repr(0.1 + i / 7),
            "channel.delay": repr(i / 3),
            "arrival_time": repr(10.0 + i),
            "passivity_excess": "0.0",
            "path": "batch",
            "reason": "",
        }
        for i in range(6)
    ]
    folder = write_sweep(
        tmp_path / "r",
        grid={},
        seeds=1,
        rows=rows,
        random={"graph.a": [0.1, 1.0], "channel.delay": [0, 2], "samples": 6, "seed": 3},
    )
    r = sweepresults.load(folder)
    assert r.keys == ("graph.a", "channel.delay")
    assert r.random == frozenset({"graph.a", "channel.delay"})
    assert r.measures == ("arrival_time", "passivity_excess")


@pytest.mark.parametrize(
    ("change", "said"),
    [
        (lambda d: (d / "sweep.json").unlink(), "no sweep.json: not a sweep's folder"),
        (lambda d: (d / "sweep.json").write_text("{"), "sweep.json: not JSON"),
        (
            lambda d: (d / "sweep.json").write_text("[1]"),
            "expected an object with a 'sweep' object",
        ),
        (lambda d: (d / "sweep.json").write_text('{"sweep": 3}'), "with a 'sweep' object"),
        (lambda d: (d / "results.csv").unlink(), "no results.csv yet"),
        (lambda d: (d / "results.csv").write_text(""), "expected a header starting with 'run'"),
        (lambda d: (d / "results.csv").write_text("hash,run\n1,2\n"), "starting with 'run'"),
        (lambda d: (d / "results.csv").write_text("run,a\n"), "results.csv: no runs yet"),
        (lambda d: (d / "results.csv").write_text("run,a\n0,1,2\n"), "run 0: expected 2 cells"),
        (lambda d: (d / "results.csv").write_text("run,a,b\n0,1\n"), "run 0: expected 3 cells"),
    ],
)
def test_a_folder_that_is_not_a_sweeps_says_what_is_wrong(
    swept: Path, change: Any, said: str
) -> None:
    change(swept)
    with pytest.raises(FigureError, match="^" + str(swept).replace(".", r"\.")) as err:
        sweepresults.load(swept)
    assert said in str(err.value)


def test_a_measure_that_is_not_a_number_names_the_run_and_the_value(tmp_path: Path) -> None:
    rows = [{"run": 0, "hash": "h", "graph.a": "1", "arrival_time": "soon"}]
    r = sweepresults.load(write_sweep(tmp_path / "s", grid={"graph.a": [1]}, seeds=1, rows=rows))
    with pytest.raises(FigureError, match=r"^results.csv: run 0: arrival_time = 'soon' is not"):
        r.column("arrival_time")


def test_values_are_ascending_numbers_or_in_the_grids_order(swept: Path) -> None:
    r = sweepresults.load(swept)
    assert r.values("channel.kind") == ["scattering", "delayed"]
    assert r.values("channel.delay") == ["0.25", "1.0", "4.0"]
    backwards = SweepResults(
        ("k",), frozenset(), (), tuple({"k": v} for v in ["10", "9", "1e-3", "9"]), "x"
    )
    assert backwards.values("k") == ["1e-3", "9", "10"]
    mixed = SweepResults(("k",), frozenset(), (), tuple({"k": v} for v in ["b", "1", "a"]), "x")
    assert mixed.values("k") == ["b", "1", "a"]


def test_a_column_is_nan_where_null(swept: Path) -> None:
    r = sweepresults.load(swept)
    col = r.column("arrival_time")
    assert col.shape == (24,)
    assert np.isnan(col).sum() == 5  # delayed: (1.0, 2.0) x 2, (4.0, 2.0) x 2, (1.0, 0.2) seed 1
    assert col[0] == 50.0 + 10 * 0.25 * 0.2 and col[1] == col[0] + 1
