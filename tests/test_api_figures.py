"""``/api/trials/{id}/figures`` in the test process (tests/apps.py): which figures, PNGs of
a finished and of a live trial, the comparison, and the cache of finished trials' PNGs."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from server.api.figures import Renderer, get_renderer
from tests.apps import App, in_process

NAMES = ["trajectories", "positions", "input", "energy", "operator"]
SHORT = {"sim.duration": 0.3}


@pytest.fixture
def app(tmp_path: Path) -> Iterator[App]:
    with in_process(tmp_path) as running:
        yield running


def _finished(app: App) -> str:
    tid: str = app.create(overrides=SHORT, operator="proportional")["id"]
    app.act(tid, "start")
    app.wait_state(tid, "finished")
    end = 50
    while app.server.trials.live(tid) is not None and end:  # its stored view, once forgotten
        time.sleep(0.05)
        end -= 1
    return tid


def _renderer(app: App) -> Renderer:
    renderer: Renderer = app.http.app.state.figure_renderer  # type: ignore[attr-defined]
    return renderer


def test_the_figures_of_a_trial_are_listed_with_their_urls(app: App) -> None:
    tid = app.create()["id"]
    r = app.http.get(f"/api/trials/{tid}/figures")
    assert r.json() == [{"name": n, "url": f"/api/trials/{tid}/figures/{n}.png"} for n in NAMES]
    r = app.http.get("/api/trials/nope/figures")
    assert (r.status_code, r.json()) == (404, {"detail": "no trial with id 'nope'"})


def test_an_unknown_figure_is_404_naming_the_known_ones(app: App) -> None:
    tid = app.create()["id"]
    r = app.http.get(f"/api/trials/{tid}/figures/pie.png")
    assert r.status_code == 404
    assert r.json() == {
        "detail": "no figure named 'pie'; there are trajectories, positions, input, energy, "
        "operator"
    }
    r = app.http.get("/api/trials/nope/figures/input.png")
    assert (r.status_code, r.json()) == (404, {"detail": "no trial with id 'nope'"})


def test_a_trial_without_samples_has_no_figure_yet(app: App) -> None:
    tid = app.create()["id"]
    r = app.http.get(f"/api/trials/{tid}/figures/input.png")
    assert r.status_code == 409
    assert r.json() == {"detail": f"trial {tid} has no samples yet: start it first"}
    r = app.http.get(f"/api/trials/{tid}/compare/{tid}.png")
    assert r.status_code == 409


def test_a_finished_trials_figure_is_a_png_drawn_once(app: App) -> None:
    tid = _finished(app)
    r = app.http.get(f"/api/trials/{tid}/figures/input.png")
    assert r.status_code == 200 and r.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert r.headers["content-type"] == "image/png"
    assert r.headers["content-disposition"] == f'inline; filename="{tid}-input.png"'
    assert r.headers["cache-control"] == "no-store"
    renderer = _renderer(app)
    assert list(renderer._cache) == [(tid, "input")]
    again = app.http.get(f"/api/trials/{tid}/figures/input.png")
    assert again.content == r.content
    r = app.http.get(f"/api/trials/{tid}/compare/{tid}.png")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"
    assert r.headers["content-disposition"] == f'inline; filename="{tid}-vs-{tid}.png"'
    assert list(renderer._cache) == [(tid, "input"), ("compare", tid, tid)]
    r = app.http.get(f"/api/trials/{tid}/compare/nope.png")
    assert (r.status_code, r.json()) == (404, {"detail": "no trial with id 'nope'"})


def test_a_live_trials_figure_is_drawn_from_its_rows_so_far_and_not_kept(app: App) -> None:
    tid = app.create(overrides={"sim.duration": 30})["id"]
    app.act(tid, "start")
    app.server.recorder.flush()
    end = 100
    while not app.server.recorder.sample_count(tid) and end:
        time.sleep(0.05)
        end -= 1
    r = app.http.get(f"/api/trials/{tid}/figures/positions.png")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"
    assert _renderer(app)._cache == {}
    app.act(tid, "stop")


def test_the_renderer_keeps_the_newest_used_pngs() -> None:
    drawn: list[str] = []

    def draw(name: str) -> bytes:
        drawn.append(name)
        return name.encode()

    r = Renderer(size=2)
    assert r.get(("a",), lambda: draw("a")) == b"a"
    assert r.get(("b",), lambda: draw("b")) == b"b"
    assert r.get(("a",), lambda: draw("a")) == b"a"  # kept: not drawn again, now newest
    assert r.get(("c",), lambda: draw("c")) == b"c"  # b is the oldest used: out
    assert r.get(("a",), lambda: draw("a")) == b"a"
    assert r.get(("b",), lambda: draw("b")) == b"b"
    assert drawn == ["a", "b", "c", "b"]
    assert r.get(None, lambda: draw("x")) == b"x"
    assert r.get(None, lambda: draw("x")) == b"x"
    assert drawn[-2:] == ["x", "x"] and len(r._cache) == 2


def test_each_app_has_its_own_renderer(tmp_path: Path) -> None:
    with in_process(tmp_path / "a") as a, in_process(tmp_path / "b") as b:
        for app in (a, b):
            app.http.get(f"/api/trials/{app.create()['id']}/figures/input.png")
        assert _renderer(a) is not _renderer(b)
        conn = type("Conn", (), {"app": a.http.app})()
        assert get_renderer(conn) is _renderer(a)  # type: ignore[arg-type]


def _stored(app: App, tid: str, **fields: object) -> str:
    """A finished trial of the database whose summary.json lost its scenario table, with
    rows stored (as a file from another version, or edited by hand, would be)."""
    rec = app.server.recorder.trial(tid)
    assert rec is not None
    old = dataclasses.replace(
        rec,
        id=f"old-{tid}",
        state="finished",
        token=f"t-{tid}",
        observer_token=f"o-{tid}",
        summary='{"metrics": {}}',
        columns=None,  # a trial from before the columns were stored: rows of RowLayout(n)
        **fields,  # type: ignore[arg-type]
    )
    app.server.recorder.create_trial(old)
    app.server.recorder.update_trial(old.id, summary=old.summary)
    app.server.recorder.samples(old.id, 0, np.zeros((3, 8 + 4 * rec.n)))
    app.server.recorder.flush()
    return old.id


def test_a_summary_that_cannot_be_drawn_is_409_naming_the_trial(app: App) -> None:
    tid = app.create()["id"]
    named = _stored(app, tid, participant="p01", condition="delay")
    r = app.http.get(f"/api/trials/{named}/figures/input.png")
    assert r.status_code == 409
    assert r.json()["detail"] == (
        "delay, p01: summary.json has no 'scenario' table (the resolved scenario that hrn run "
        "and the server write)"
    )
    bare = _stored(app, app.create()["id"], participant=None, condition=None)
    r = app.http.get(f"/api/trials/{bare}/figures/input.png")
    assert r.status_code == 409
    assert r.json()["detail"].startswith(f"fast {bare}: summary.json has no 'scenario' table")
