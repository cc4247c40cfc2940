"""``hrn analyze``: an ``hrn run`` folder and a server trial (its database, read only) in,
operator.json and operator.png out; the same analysis served by the API
(``/api/trials/{id}/operator.json``, the figure ``operator``); errors on one line."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest

from server import headless
from server.analyze import from_db, of_trial, operator_json
from server.cli import main
from server.figures.recorded import FigureError, load
from server.operator import with_operator
from server.scenario import Scenario
from tests.apps import App, in_process
from tests.servers import FAST

PNG = b"\x89PNG\r\n\x1a\n"
OPERATOR = "proportional:gain=0.8,vmax=2,reaction_delay=0.3,lag=0.2,noise=0.005"


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """FAST with a steps reference (a jump every 5 s), 40 s headless: an hrn run folder."""
    data = {**FAST, "name": "steps"}
    data["reference"] = {**FAST["reference"], "motion": "steps", "interval": 5.0, "moves": 7}
    sc = with_operator(Scenario.parse(data), OPERATOR)
    out = tmp_path_factory.mktemp("run") / "steps"
    headless.run_to(sc, out, duration=40.0)
    return out


def test_a_run_folder_gets_its_operator_files(
    folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["analyze", str(folder)]) == 0
    said = capsys.readouterr().out.splitlines()
    assert said[0].startswith("steps: K = 0.8 1/s, tau = 0.3 s, T = 0.2 s (VAF ")
    assert said[1:] == [f"  wrote {folder / 'operator.json'}", f"  wrote {folder / 'operator.png'}"]
    data = json.loads((folder / "operator.json").read_text())
    assert data["conclusive"] and data["estimator"] == "instrumental"
    assert data["fit"]["gain"] == pytest.approx(0.8, rel=0.05)
    assert (folder / "operator.png").read_bytes()[:8] == PNG
    assert (folder / "operator.json").read_text() == operator_json(of_trial(load(folder)))


def test_the_precision_model_and_another_folder(
    folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "prec"
    assert (
        main(["analyze", str(folder / "samples.csv"), "--model", "precision", "--out", str(out)])
        == 0
    )
    data = json.loads((out / "operator.json").read_text())
    assert data["model"] == "precision" and set(data["fit"]) >= {"lead", "neuromuscular"}
    assert data["fit"]["delay"] == pytest.approx(0.3, abs=0.05)
    capsys.readouterr()


def test_bad_trials_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", str(tmp_path / "none")]) == 1
    assert capsys.readouterr().err.startswith(f"error: {tmp_path / 'none'}: no such folder")
    db = tmp_path / "nope.db"
    assert main(["analyze", "0123456789ab", "--db", str(db)]) == 1
    assert capsys.readouterr().err == (
        f"error: {db}: no such database (give --db PATH or set HRN_DB)\n"
    )


def _finished(app: App) -> str:
    tid: str = app.create(overrides={"sim.duration": 0.3}, operator="proportional")["id"]
    app.act(tid, "start")
    app.wait_state(tid, "finished")
    end = 50
    while app.server.trials.live(tid) is not None and end:
        time.sleep(0.05)
        end -= 1
    return tid


def test_a_server_trial_read_from_its_database_and_served(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with in_process(tmp_path) as app:
        tid = _finished(app)
        other = app.create()["id"]
        app.server.recorder.flush()
        db = tmp_path / "hrn.db"
        monkeypatch.chdir(tmp_path)
        assert main(["analyze", tid, "--db", str(db)]) == 0
        said = capsys.readouterr().out
        assert said.startswith("fast " + tid + ": not conclusive: too few samples: 30 ticks")
        written = tmp_path / f"{tid}-figures" / "operator.json"
        data = json.loads(written.read_text())
        assert not data["conclusive"] and data["fit"] is None and data["samples"] == 30
        r = app.http.get(f"/api/trials/{tid}/operator.json")
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        assert r.text == written.read_text()
        r = app.http.get(f"/api/trials/{tid}/operator.json", params={"model": "precision"})
        assert r.json()["model"] == "precision"
        r = app.http.get(f"/api/trials/{tid}/operator.json", params={"model": "crossover"})
        assert r.status_code == 422
        r = app.http.get(f"/api/trials/{tid}/figures/operator.png")
        assert r.status_code == 200 and r.content[:8] == PNG
        cache = app.http.app.state.figure_renderer._cache  # type: ignore[attr-defined]
        assert ("operator.json", tid, "proportional") in cache
        assert (tid, "operator", "proportional") in cache
        assert app.http.get(f"/api/trials/{other}/operator.json").status_code == 409
        assert app.http.get("/api/trials/nope/operator.json").status_code == 404
        with pytest.raises(FigureError, match=f"trial {other} has no samples yet"):
            from_db(db, other)
        with pytest.raises(FigureError, match="no trial with id 'ffffffffffff'"):
            from_db(db, "ffffffffffff")


def test_a_samples_file_writes_beside_it_and_out_may_be_deep(
    folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (folder / "operator.json").unlink(missing_ok=True)
    assert main(["analyze", str(folder / "samples.csv")]) == 0
    assert (folder / "operator.json").is_file() and (folder / "operator.png").is_file()
    deep = tmp_path / "a" / "b"
    assert main(["analyze", str(folder), "--out", str(deep)]) == 0
    text = (deep / "operator.json").read_text(encoding="utf-8")
    assert text.endswith("}\n") and text.splitlines()[1].startswith('  "model": ')
    assert json.loads(text) == of_trial(load(folder)).as_json()
    capsys.readouterr()


def test_a_file_that_is_not_a_database_is_a_one_line_error(tmp_path: Path) -> None:
    db = tmp_path / "garbage.db"
    db.write_bytes(b"not a database, " * 64)
    said = re.escape(f"{db}: cannot read trial 0123456789ab: file is not a database")
    with pytest.raises(FigureError, match="^" + said):
        from_db(db, "0123456789ab")
