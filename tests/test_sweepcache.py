"""The cache of finished runs and results.csv's text (server/sweepcache.py)."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path
from typing import Any

import pytest

from server import scenario as scenario_mod
from server import sweepcache
from server.operator import with_operator
from server.sweepcache import cell, entry, flatten, load, results_csv, run_hash, store

ROOT = Path(__file__).resolve().parents[1]


def base(*overrides: str) -> scenario_mod.Scenario:
    return scenario_mod.load(ROOT / "scenarios/paper-delay.toml", list(overrides))


def test_the_hash_is_sha256_of_the_canonical_resolved_scenario_and_duration() -> None:
    s = base()
    doc = {
        "cache_version": sweepcache.CACHE_VERSION,
        "duration": s.sim.duration,
        "scenario": s.resolved().model_dump(mode="json"),
    }
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    assert run_hash(s) == hashlib.sha256(text.encode()).hexdigest()[: sweepcache.HASH_CHARS]
    assert len(run_hash(s)) == 20
    # the same scenario written differently (offsets, edges spelled out or not) is one run
    assert run_hash(s.resolved()) == run_hash(s)


@pytest.mark.parametrize(
    "change",
    ["channel.delay=0.6", "sim.duration=599", "sim.seed=1", "graph.a=0.3", "name='other'"],
)
def test_any_change_of_the_scenario_is_another_hash(change: str) -> None:
    assert run_hash(base(change)) != run_hash(base())


def test_the_operator_is_in_the_hash() -> None:
    s = base()
    assert run_hash(with_operator(s, "proportional:gain=0.4")) != run_hash(s)
    assert run_hash(with_operator(s, "precision:gain=0.5")) != run_hash(s)


#: run_hash of paper-delay as shipped, and with a kinematic plant and a 0.7 s delay, computed
#: on main (951495b, 24 Dec 2026) before the kernel was in the hash: numpy's caches of then
#: must keep their keys (a changed literal here means every cache is computed again).
PINNED = {
    (): "16666a4d7fa8575aea3a",
    ("sim.plant='kinematic'", "channel.delay=0.7"): "f38499a628920d9da56f",
    # Text beyond ASCII is hashed as its \u escapes (computed 24 Dec 2026, round 16), so the
    # key does not hang on how a platform would encode it.
    ("description='Düsseldorf lab, Δ run'",): "8ecebe70809ac670af50",
}


@pytest.mark.parametrize("overrides", list(PINNED))
def test_the_numpy_hash_is_the_one_it_always_was(overrides: tuple[str, ...]) -> None:
    s = base(*overrides)
    assert run_hash(s) == PINNED[overrides]
    assert run_hash(s, "numpy") == PINNED[overrides]
    assert sweepcache.DEFAULT_KERNEL == "numpy"


def test_the_compiled_kernel_is_another_hash_naming_it() -> None:
    s = base("sim.plant='kinematic'")
    doc = {
        "cache_version": sweepcache.CACHE_VERSION,
        "duration": s.sim.duration,
        "kernel": "numba",
        "scenario": s.resolved().model_dump(mode="json"),
    }
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    assert run_hash(s, "numba") == hashlib.sha256(text.encode()).hexdigest()[:20]
    assert run_hash(s, "numba") != run_hash(s, "numpy")
    assert run_hash(s.resolved(), "numba") == run_hash(s, "numba")


def test_a_hash_of_an_unknown_kernel_is_refused_naming_the_valid_ones() -> None:
    with pytest.raises(ValueError, match=r"kernel: expected one of numpy, numba, got 'cuda'"):
        run_hash(base(), "cuda")


def test_the_cache_version_is_in_the_hash(monkeypatch: pytest.MonkeyPatch) -> None:
    before = run_hash(base())
    monkeypatch.setattr(sweepcache, "CACHE_VERSION", sweepcache.CACHE_VERSION + 1)
    assert run_hash(base()) != before


def summary(**metrics: Any) -> dict[str, Any]:
    return {"scenario": {}, "metrics": metrics}


def test_store_then_load_and_nothing_else_left_in_the_folder(tmp_path: Path) -> None:
    item = entry("abc", summary(x=1.5), "batch", None)
    store(tmp_path / "cache", item)
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["abc.json"]
    assert load(tmp_path / "cache", "abc") == item
    assert load(tmp_path / "cache", "abd") is None
    store(tmp_path / "cache", entry("abc", summary(x=2.5), "single", "why"))
    assert load(tmp_path / "cache", "abc") == entry("abc", summary(x=2.5), "single", "why")


@pytest.mark.parametrize(
    "text",
    [
        "",
        "[]",
        '{"cache_version": 1, "hash": "abc", "summary": {}}',
        '{"cache_version": 1, "hash": "abc", "summary": {"metrics": 3}}',
        '{"cache_version": 1, "hash": "abc", "summary": 3}',
        '{"cache_version": 1, "hash": "xyz", "summary": {"metrics": {}}}',
        '{"cache_version": 0, "hash": "abc", "summary": {"metrics": {}}}',
        '{"hash": "abc", "summary": {"metrics": {}}}',
    ],
)
def test_a_file_that_is_not_a_whole_entry_of_this_hash_is_none(tmp_path: Path, text: str) -> None:
    (tmp_path / "abc.json").write_text(text, encoding="utf-8")
    assert load(tmp_path, "abc") is None


def test_a_whole_entry_loads(tmp_path: Path) -> None:
    text = '{"cache_version": 1, "hash": "abc", "summary": {"metrics": {}}}'
    (tmp_path / "abc.json").write_text(text, encoding="utf-8")
    assert load(tmp_path, "abc") == json.loads(text)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "f.json"
    target.write_text("old", encoding="utf-8")

    with pytest.raises(TypeError):
        sweepcache.write_atomic(target, 3)  # type: ignore[arg-type]
    assert target.read_text(encoding="utf-8") == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]
    sweepcache.write_atomic(target, "new\n")
    assert target.read_text(encoding="utf-8") == "new\n"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


def test_flatten_names_lists_and_tables() -> None:
    out: dict[str, Any] = {}
    flatten("m", {"a": [1, [2, 3]], "b": {"c": None}, "d": []}, out)
    assert out == {"m.a_1": 1, "m.a_2_1": 2, "m.a_2_2": 3, "m.b.c": None}
    out = {}
    flatten("x", (0.5, 1.5), out)
    assert out == {"x_1": 0.5, "x_2": 1.5}


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (None, ""),
        (True, "true"),
        (False, "false"),
        (0.1, "0.1"),
        (1 / 3, "0.3333333333333333"),
        (1e-300, "1e-300"),
        (2.0, "2.0"),
        (3, "3"),
        ("delayed", "delayed"),
        ([[0.5, 0.6]], "[[0.5,0.6]]"),
        ({"a": 1}, '{"a":1}'),
    ],
)
def test_cells(value: Any, text: str) -> None:
    assert cell(value) == text


def test_results_csv_columns_are_the_union_in_order_of_first_appearance() -> None:
    rows = [
        (0, {"k": 1.0}, entry("h0", summary(a=1, b=[1.0]), "batch", None)),
        (1, {"k": 2.0}, entry("h1", summary(a=2, b=[1.0, 2.0], c={"x": None}), "single", "r")),
        (2, {"k": "a,b"}, entry("h2", summary(c={"x": 5}), "single", "r, too")),
    ]
    text = results_csv(["k"], rows)
    lines = text.split("\n")
    assert lines[0] == "run,hash,k,a,b_1,b_2,c.x,path,reason"
    assert lines[1] == "0,h0,1.0,1,1.0,,,batch,"
    assert lines[2] == "1,h1,2.0,2,1.0,2.0,,single,r"
    assert lines[3] == '2,h2,"a,b",,,,5,single,"r, too"'
    assert text.endswith("\n") and lines[4] == ""
    back = list(csv.DictReader(text.splitlines()))
    assert back[2]["k"] == "a,b" and back[2]["reason"] == "r, too"


def test_results_csv_of_no_rows_is_its_header() -> None:
    assert results_csv(["k", "j"], []) == "run,hash,k,j,path,reason\n"


def test_the_hash_of_a_scenario_with_non_ascii_text_is_of_ascii_json() -> None:
    s = base("description='Kraftfahrzeug-Haftpflicht: e = 0.5 \u00b1 0.1 m, \u00e9'")
    doc = {
        "cache_version": sweepcache.CACHE_VERSION,
        "duration": s.sim.duration,
        "scenario": s.resolved().model_dump(mode="json"),
    }
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    assert "\\u00e9" in text
    assert run_hash(s) == hashlib.sha256(text.encode("ascii")).hexdigest()[:20]


def test_store_makes_the_cache_folder_and_its_parents(tmp_path: Path) -> None:
    store(tmp_path / "a" / "b" / "cache", entry("abc", summary(), "batch", None))
    assert load(tmp_path / "a" / "b" / "cache", "abc") is not None


def test_the_temporary_file_is_beside_the_target_hidden_and_not_json(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    moves: list[tuple[str, str]] = []
    real = sweepcache.os.replace

    def replace(src: str, dst: str) -> None:
        moves.append((src, str(dst)))
        real(src, dst)

    monkeypatch.setattr(sweepcache.os, "replace", replace)
    store(tmp_path, entry("abc", summary(), "batch", None))
    ((src, dst),) = moves
    assert Path(dst) == tmp_path / "abc.json"
    assert Path(src).parent == tmp_path  # one file system: the rename is atomic
    assert Path(src).name.startswith(".abc.json.") and Path(src).name.endswith(".tmp")
