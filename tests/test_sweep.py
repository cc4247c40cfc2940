"""The sweep file: expansion order, ids, random draws, validation (server/sweep.py)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server import scenario as scenario_mod
from server.operator import with_operator
from server.sweep import (
    SWEEP_LIMIT,
    Run,
    Sweep,
    SweepError,
    load_sweep,
    run_sweep,
    sweep_of,
)
from server.sweepcache import run_hash

ROOT = Path(__file__).resolve().parents[1]
FAST = {"sim.plant": "kinematic", "sim.duration": 5}


def doc(**tables: Any) -> dict[str, Any]:
    """A sweep document on paper-delay, fast unless told otherwise."""
    out: dict[str, Any] = {"scenario": "paper-delay", "fixed": dict(FAST)}
    out.update(tables)
    return out


def make(d: dict[str, Any], base: Path = ROOT) -> Sweep:
    return sweep_of(d, "test.toml", base)


def problems(exc: pytest.ExceptionInfo[SweepError]) -> list[tuple[str, Any]]:
    return [(p.field, p.value) for p in exc.value.problems]


# -- expansion ---------------------------------------------------------------------------


def test_grid_product_first_key_slowest_then_samples_then_seeds() -> None:
    s = make(
        doc(
            grid={"channel.kind": ["delayed", "scattering"], "graph.a": [0.2, 2.0, 3.0]},
            random={"channel.delay": [0.1, 1.0], "samples": 2, "seed": 3},
            seeds=2,
        )
    )
    runs = s.runs()
    assert len(runs) == 2 * 3 * 2 * 2 == len(s)
    assert s.keys == ["channel.kind", "graph.a", "channel.delay", "sim.seed"]
    draws = np.random.default_rng([3, 0]).uniform(0.1, 1.0, 2).tolist()
    expected = [
        {"channel.kind": k, "graph.a": a, "channel.delay": d, "sim.seed": seed}
        for k in ["delayed", "scattering"]
        for a in [0.2, 2.0, 3.0]
        for d in draws
        for seed in [0, 1]
    ]
    assert [r.values for r in runs] == expected
    assert [r.index for r in runs] == list(range(len(runs)))
    assert [r.id for r in runs][:3] == ["00000", "00001", "00002"]
    assert len({r.id for r in runs}) == len(runs)
    r = runs[11]  # delayed, a = 3.0, second draw, seed 1
    assert r.scenario.channel.kind == "delayed"
    assert r.scenario.graph.a == 3.0
    assert r.scenario.channel.delay == draws[1]
    assert r.scenario.sim.seed == 1
    assert r.scenario.sim.plant == "kinematic"
    assert r.scenario.sim.duration == 5


def test_seeds_count_from_the_base_seed() -> None:
    s = make(doc(fixed={**FAST, "sim.seed": 40}, seeds=3))
    assert [r.scenario.sim.seed for r in s.runs()] == [40, 41, 42]
    assert s.keys == ["sim.seed"]


def test_one_seed_adds_no_column_and_keeps_the_scenarios_seed() -> None:
    s = make(doc(grid={"graph.a": [0.2]}))
    assert s.keys == ["graph.a"]
    (run,) = s.runs()
    assert run.values == {"graph.a": 0.2}
    assert run.scenario.sim.seed == scenario_mod.load(ROOT / "scenarios/paper-delay.toml").sim.seed


def test_a_run_is_the_base_scenario_with_its_values() -> None:
    s = make({**doc(grid={"channel.delay": [0.25]}), "operator": "proportional:gain=0.7,vmax=0.2"})
    (run,) = s.runs()
    base = scenario_mod.load(
        ROOT / "scenarios/paper-delay.toml",
        ["sim.plant='kinematic'", "sim.duration=5", "channel.delay=0.25"],
    )
    expected = with_operator(base, "proportional:gain=0.7,vmax=0.2")
    assert run.scenario == expected
    assert run.hash == run_hash(expected)
    # what a worker is sent parses back to the same scenario
    assert scenario_mod.Scenario.parse(run.document()) == run.scenario


def test_grid_values_override_the_operator_spec() -> None:
    s = make({**doc(grid={"operator.gain": [0.1, 0.9]}), "operator": "proportional:gain=0.5"})
    assert [r.scenario.operator.gain for r in s.runs()] == [0.1, 0.9]


def test_more_samples_keep_the_earlier_draws() -> None:
    def draws(n: int) -> list[tuple[float, float]]:
        s = make(doc(random={"channel.delay": [0.0, 1.0], "graph.a": [0.1, 3.0], "samples": n}))
        return [(r.values["channel.delay"], r.values["graph.a"]) for r in s.runs()]

    few, many = draws(3), draws(10)
    assert many[:3] == few
    assert len(set(many)) == 10
    assert all(0.0 <= d < 1.0 and 0.1 <= a < 3.0 for d, a in many)


def test_the_random_seed_changes_the_draws_and_each_key_has_its_own_stream() -> None:
    def delays(seed: int) -> list[float]:
        s = make(doc(random={"channel.delay": [0.0, 1.0], "samples": 4, "seed": seed}))
        return [r.values["channel.delay"] for r in s.runs()]

    assert delays(1) != delays(2)
    assert delays(1) == np.random.default_rng([1, 0]).uniform(0.0, 1.0, 4).tolist()


def test_nested_toml_tables_are_dotted_keys(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        'scenario = "paper-delay"\n'
        "[fixed]\nsim.plant = 'kinematic'\nsim.duration = 5\n"
        "[grid]\nchannel.delay = [0.1, 0.2]\n"
        '"graph.a" = [1.0]\n',
        encoding="utf-8",
    )
    s = load_sweep(path)
    assert s.keys == ["channel.delay", "graph.a"]
    assert s.document["fixed"] == FAST
    assert [r.scenario.channel.delay for r in s.runs()] == [0.1, 0.2]


def test_a_scenario_path_is_relative_to_the_sweep_file(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    text = (ROOT / "scenarios/paper-delay.toml").read_text(encoding="utf-8")
    (tmp_path / "sub" / "mine.toml").write_text(text.replace("a = 0.2", "a = 0.7"), "utf-8")
    (tmp_path / "s.toml").write_text('scenario = "sub/mine.toml"\n', encoding="utf-8")
    (run,) = load_sweep(tmp_path / "s.toml").runs()
    assert run.scenario.graph.a == 0.7
    # a bare name is looked for in the sweep's folder before scenarios/
    (tmp_path / "paper-delay.toml").write_text(text.replace("a = 0.2", "a = 0.9"), "utf-8")
    (run,) = make({"scenario": "paper-delay"}, tmp_path).runs()
    assert run.scenario.graph.a == 0.9


# -- validation --------------------------------------------------------------------------


def test_an_unknown_top_level_key_is_named_with_its_value() -> None:
    with pytest.raises(SweepError) as exc:
        make({**doc(), "grdi": {"graph.a": [1.0]}})
    assert problems(exc) == [("grdi", {"graph.a": [1.0]})]
    assert "unknown key" in str(exc.value) and "grid" in str(exc.value)


def test_an_unknown_scenario_key_names_the_run_and_the_key() -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"channel.dealy": [0.1, 0.2]})).runs()
    msg = str(exc.value)
    assert "channel.dealy" in msg and "unknown key" in msg
    assert "in run 0 (channel.dealy = 0.1)" in msg
    assert "2 of 2 runs are invalid" in msg


def test_an_invalid_value_names_the_runs_values_and_the_scenarios_problem() -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"graph.a": [0.2, -1.0], "channel.delay": [0.5]})).runs()
    (p, *rest) = exc.value.problems
    assert p.field == "graph.a" and p.value == -1.0
    assert "in run 1 (graph.a = -1.0, channel.delay = 0.5)" in p.message
    assert rest == []


def test_a_key_in_two_tables_is_refused() -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"graph.a": [0.2]}, random={"graph.a": [0.1, 1.0], "samples": 2}))
    assert ("random.graph.a", [0.1, 1.0]) in problems(exc)
    assert "[grid]" in str(exc.value)
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"sim.duration": [1.0, 2.0]}))
    assert problems(exc) == [("fixed.sim.duration", 5)]
    with pytest.raises(SweepError) as exc:
        make({**doc(grid={"channel": [1.0]}), "fixed": {"channel": {"delay": 1}}})
    assert problems(exc) == [("fixed.channel.delay", 1)]


@pytest.mark.parametrize("values", [[], 0.5, "0.5"])
def test_a_grid_key_needs_a_non_empty_list(values: Any) -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"graph.a": values}))
    assert problems(exc) == [("grid.graph.a", values)]


@pytest.mark.parametrize(
    "bad", [[1.0, 0.5], [0.5, 0.5], [0.1], [0.1, 0.2, 0.3], ["a", 1.0], [0.0, float("inf")], 3]
)
def test_a_bad_range_is_named(bad: Any) -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(random={"channel.delay": bad, "samples": 2}))
    assert problems(exc) == [("random.channel.delay", bad)]


@pytest.mark.parametrize(
    ("random", "field", "value"),
    [
        ({"graph.a": [0.1, 1.0]}, "random.samples", None),
        ({"graph.a": [0.1, 1.0], "samples": 0}, "random.samples", 0),
        ({"graph.a": [0.1, 1.0], "samples": 2.5}, "random.samples", 2.5),
        ({"graph.a": [0.1, 1.0], "samples": True}, "random.samples", True),
        ({"graph.a": [0.1, 1.0], "samples": 2, "seed": -1}, "random.seed", -1),
        ({"graph.a": [0.1, 1.0], "samples": 2, "seed": "x"}, "random.seed", "x"),
        ({"graph.a": [0.1, 1.0], "samples": 2, "seed": 2**63}, "random.seed", 2**63),
        ({"graph.a": [0.1, 1.0], "samples": SWEEP_LIMIT + 1}, "random.samples", SWEEP_LIMIT + 1),
        ({"samples": 2}, "random.samples", 2),
    ],
)
def test_bad_random_options_are_named(random: dict[str, Any], field: str, value: Any) -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(random=random))
    assert problems(exc) == [(field, value)]


@pytest.mark.parametrize("seeds", [0, -1, 1.5, "3", True, SWEEP_LIMIT + 1])
def test_bad_seeds_are_named(seeds: Any) -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(seeds=seeds))
    assert ("seeds", seeds) in problems(exc)


def test_seeds_and_a_swept_seed_together_are_refused() -> None:
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"sim.seed": [1, 2]}, seeds=2))
    assert problems(exc) == [("seeds", 2)]


def test_more_runs_than_the_limit_are_refused_naming_it() -> None:
    big = list(range(SWEEP_LIMIT // 10 + 1))
    with pytest.raises(SweepError) as exc:
        make(doc(grid={"sim.seed": big}, random={"graph.a": [0.1, 1.0], "samples": 10}))
    assert problems(exc) == [("runs", len(big) * 10)]
    assert "SWEEP_LIMIT" in str(exc.value) and str(SWEEP_LIMIT) in str(exc.value)


def test_the_limit_itself_is_allowed() -> None:
    s = make(doc(grid={"graph.a": [0.5] * (SWEEP_LIMIT // 4)}, seeds=4))
    assert len(s) == SWEEP_LIMIT


@pytest.mark.parametrize(
    ("d", "field"),
    [
        ({"fixed": FAST}, "scenario"),
        ({"scenario": 3}, "scenario"),
        ({"scenario": "no-such-scenario"}, "scenario"),
        ({"scenario": "paper-delay", "operator": "proportional:gain"}, "operator"),
        ({"scenario": "paper-delay", "operator": "wizard:gain=1"}, "operator"),
        ({"scenario": "paper-delay", "operator": 5}, "operator"),
        ({"scenario": "paper-delay", "grid": [1]}, "grid"),
        ({"scenario": "paper-delay", "fixed": "x"}, "fixed"),
    ],
)
def test_a_bad_scenario_or_operator_or_table_is_named(d: dict[str, Any], field: str) -> None:
    with pytest.raises(SweepError) as exc:
        make(d)
    assert [f for f, _ in problems(exc)] == [field]


def test_an_invalid_base_scenario_names_it(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text("[graph]\na = -1\n", encoding="utf-8")
    with pytest.raises(SweepError) as exc:
        make({"scenario": "bad.toml"}, tmp_path)
    assert problems(exc) == [("scenario", "bad.toml")]
    assert "graph.a" in str(exc.value)


def test_a_sweep_file_that_is_not_toml_or_missing_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text("scenario = \n", encoding="utf-8")
    with pytest.raises(SweepError, match="not valid TOML"):
        load_sweep(tmp_path / "s.toml")
    with pytest.raises(SweepError, match="cannot read"):
        load_sweep(tmp_path / "none.toml")


# -- running (serially: the engines are tests/test_engines.py) ---------------------------


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def test_run_sweep_writes_results_and_sweep_json(tmp_path: Path) -> None:
    s = make(doc(grid={"channel.kind": ["delayed", "scattering"]}, seeds=2))
    meta = run_sweep(s, tmp_path, workers=1)
    rows = read_csv(tmp_path / "results.csv")
    assert [r["run"] for r in rows] == ["0", "1", "2", "3"]
    assert [r["channel.kind"] for r in rows] == ["delayed"] * 2 + ["scattering"] * 2
    assert [r["sim.seed"] for r in rows] == ["0", "1", "0", "1"]
    runs: list[Run] = s.runs()
    assert [r["hash"] for r in rows] == [r.hash for r in runs]
    assert meta == json.loads((tmp_path / "sweep.json").read_text(encoding="utf-8"))
    assert meta["runs"] == 4 and meta["computed"] == 4 and meta["cached"] == 0
    assert meta["sweep"] == s.document
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == sorted(
        f"{r.hash}.json" for r in runs
    )


# -- every message in full -----------------------------------------------------------------


def message(d: dict[str, Any], base: Path = ROOT) -> str:
    with pytest.raises(SweepError) as exc:
        make(d, base).runs()
    assert exc.value.source == "test.toml"
    return str(exc.value)


def one(line: str) -> str:
    return f"test.toml: 1 problem(s)\n  - {line}"


@pytest.mark.parametrize(
    ("d", "line"),
    [
        (
            {**doc(), "grdi": 1},
            "grdi: unknown key in a sweep; allowed: scenario, operator, seeds, grid, random, "
            "fixed (got 1)",
        ),
        ({}, "scenario: the base scenario: a name in scenarios/ or a path (got None)"),
        ({"scenario": ""}, "scenario: the base scenario: a name in scenarios/ or a path (got '')"),
        ({"scenario": 3}, "scenario: the base scenario: a name in scenarios/ or a path (got 3)"),
        (doc(random=5), "random: a table of dotted key = value (got 5)"),
        (
            {**doc(), "fixed": {**FAST, "sim.seed": "x"}},
            "sim.seed: Input should be a valid integer, unable to parse string as an integer; "
            "in run 0 (no swept values) (got 'x')",
        ),
        (
            {**doc(), "operator": "proportional:gain=-1,vmax=-1"},
            "operator: operator.gain: must be > 0.0 (got -1); operator.vmax: must be > 0.0 "
            "(got -1) (got 'proportional:gain=-1,vmax=-1')",
        ),
        (
            {**doc(), "operator": ""},
            "operator: an operator spec, e.g. proportional:gain=0.5 (got '')",
        ),
        (doc(seeds=0), "seeds: an integer from 1 to 100000 (the limit MAX_SEEDS) (got 0)"),
        (doc(grid=[1]), "grid: a table of dotted key = value (got [1])"),
        (doc(grid={"graph.a": []}), "grid.graph.a: a non-empty list of values (got [])"),
        (
            doc(random={"graph.a": [1, 0], "samples": 2}),
            "random.graph.a: a range [lo, hi] needs lo < hi (got [1, 0])",
        ),
        (
            doc(random={"graph.a": [1], "samples": 2}),
            "random.graph.a: a range [lo, hi] of two finite numbers (got [1])",
        ),
        (
            doc(random={"graph.a": [0, 1]}),
            "random.samples: how many draws: an integer from 1 to 100000 (got None)",
        ),
        (
            doc(random={"graph.a": [0, 1], "samples": 0}),
            "random.samples: an integer from 1 to 100000 (SWEEP_LIMIT) (got 0)",
        ),
        (doc(random={"samples": 3}), "random.samples: [random] has no key to draw (got 3)"),
        (
            doc(random={"graph.a": [0, 1], "samples": 1, "seed": -1}),
            "random.seed: an integer from 0 to 9223372036854775807 (MAX_RANDOM_SEED) (got -1)",
        ),
        (
            doc(grid={"sim.seed": [1]}, seeds=2),
            "seeds: seeds > 1 sets sim.seed itself; do not also sweep sim.seed (got 2)",
        ),
        (
            doc(grid={"graph.a": [1.0]}, random={"graph.a": [0, 1], "samples": 1}),
            "random.graph.a: 'graph.a' is also set in [grid] as 'graph.a'; a key belongs to "
            "one table (got [0, 1])",
        ),
        (
            {**doc(grid={"channel.delay": [1.0]}), "fixed": {"channel": 5}},
            "fixed.channel: 'channel' is also set in [grid] as 'channel.delay'; a key belongs "
            "to one table (got 5)",
        ),
        (
            doc(grid={"sim.seed": list(range(SWEEP_LIMIT // 2 + 1))}, seeds=1)
            | {"random": {"graph.a": [0, 1], "samples": 2}},
            "runs: a sweep has at most 100000 runs (the limit SWEEP_LIMIT): grid product x "
            "samples x seeds (got 100002)",
        ),
        (
            {**doc(seeds=2), "fixed": {**FAST, "sim.seed": "x"}},
            "fixed.sim.seed: seeds = N counts from it: an integer >= 0 (got 'x')",
        ),
        (
            {**doc(seeds=2), "fixed": {**FAST, "sim.seed": -1}},
            "fixed.sim.seed: seeds = N counts from it: an integer >= 0 (got -1)",
        ),
        (
            {**doc(), "operator": "proportional:gain"},
            "operator: --operator: expected MODEL:key=value,key=value, e.g. "
            "proportional:gain=0.5 (bad item 'gain') (got 'proportional:gain') "
            "(got 'proportional:gain')",
        ),
    ],
)
def test_each_message_in_full(d: dict[str, Any], line: str) -> None:
    assert message(d) == one(line)


def test_a_missing_scenario_names_every_place_looked_in(tmp_path: Path) -> None:
    looked = [tmp_path / "nope", tmp_path / "nope.toml", ROOT / "scenarios" / "nope.toml"]
    assert message({"scenario": "nope"}, tmp_path) == one(
        "scenario: no such scenario file: looked for "
        + ", ".join(map(str, looked))
        + " (got 'nope')"
    )


def test_an_unreadable_scenario_says_so(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_bytes(b"\xff\xfe")
    text = message({"scenario": "bad.toml"}, tmp_path)
    assert text.startswith("test.toml: 1 problem(s)\n  - scenario: cannot read: ")
    assert text.endswith("(got 'bad.toml')")


def test_an_invalid_base_scenario_names_its_file_and_problem(tmp_path: Path) -> None:
    (tmp_path / "bad.toml").write_text("[graph]\na = -1\n", encoding="utf-8")
    text = message({"scenario": "bad.toml"}, tmp_path)
    assert text.startswith(
        f"test.toml: 1 problem(s)\n  - scenario: the base scenario is invalid: "
        f"{tmp_path / 'bad.toml'}: 1 problem(s)\n  - graph.a: must be > 0"
    )


def test_an_invalid_run_names_the_sweep_and_the_runs_values_in_full() -> None:
    text = message(doc(grid={"graph.a": [0.2, -1.0, -2.0]}))
    assert text == (
        "test.toml: 2 problem(s)\n"
        "  - graph.a: must be > 0.0; in run 1 (graph.a = -1.0) (got -1.0)\n"
        "  - runs: 2 of 3 runs are invalid (got 2)"
    )
    text = message({**doc(), "fixed": {**FAST, "sim.dt": -1}})
    assert "in run 0 (no swept values)" in text


def test_load_sweep_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text("scenario = 'paper-delay'\ngrdi = 1\n", encoding="utf-8")
    with pytest.raises(SweepError) as exc:
        load_sweep(path)
    assert exc.value.source == str(path)
    assert str(exc.value).startswith(f"{path}: 1 problem(s)\n  - grdi: unknown key")
    path.write_text("scenario = \n", encoding="utf-8")
    with pytest.raises(SweepError) as exc:
        load_sweep(path)
    assert exc.value.source == str(path) and exc.value.problems[0].field == "toml"
    path.with_name("latin.toml").write_bytes(b"scenario = '\xe9'\n")
    with pytest.raises(SweepError, match="cannot read"):
        load_sweep(path.with_name("latin.toml"))
    with pytest.raises(SweepError) as exc:
        load_sweep(tmp_path / "none.toml")
    assert exc.value.problems[0].field == "file"
    assert exc.value.problems[0].value == str(tmp_path / "none.toml")
    assert exc.value.source == str(tmp_path / "none.toml")
    path.write_text("scenario = 'paper-delay'\n[grid]\n'graph.a' = [-1.0]\n", encoding="utf-8")
    with pytest.raises(SweepError) as exc:
        load_sweep(path).runs()
    assert exc.value.source == str(path)


def test_the_document_spells_out_every_default() -> None:
    s = make(doc(random={"graph.a": [0, 1], "samples": 2}, grid={"channel.delay": [0.1]}))
    assert s.document == {
        "scenario": "paper-delay",
        "seeds": 1,
        "grid": {"channel.delay": [0.1]},
        "random": {"graph.a": [0, 1], "samples": 2, "seed": 0},
        "fixed": FAST,
    }
    assert s.source == "test.toml"
    s = make({**doc(), "operator": "precision:gain=1"})
    assert s.document == {
        "scenario": "paper-delay",
        "operator": "precision:gain=1",
        "seeds": 1,
        "grid": {},
        "random": {},
        "fixed": FAST,
    }
    assert len(s) == 1 and s.keys == []


def test_the_default_random_seed_is_zero() -> None:
    s = make(doc(random={"graph.a": [0.0, 1.0], "samples": 3}))
    assert [r.values["graph.a"] for r in s.runs()] == (
        np.random.default_rng([0, 0]).uniform(0.0, 1.0, 3).tolist()
    )


def test_the_edges_of_every_limit_are_allowed() -> None:
    s = make(doc(random={"graph.a": [0.1, 1.0], "samples": 1, "seed": 2**63 - 1}))
    assert len(s) == 1
    assert len(make(doc(random={"graph.a": [0.1, 1.0], "samples": SWEEP_LIMIT}))) == SWEEP_LIMIT
    assert len(make(doc(seeds=SWEEP_LIMIT))) == SWEEP_LIMIT
    assert make(doc(seeds=2, fixed={**FAST, "sim.seed": 0})).points[1]["sim.seed"] == 1


def test_a_random_range_of_ints_draws_floats() -> None:
    (run,) = make(doc(random={"graph.a": [1, 2], "samples": 1})).runs()
    assert isinstance(run.values["graph.a"], float) and 1 <= run.values["graph.a"] < 2


def test_a_runs_document_is_a_scenario_files_document() -> None:
    import tomli_w

    (run,) = make(doc(grid={"channel.delay": [0.3]})).runs()
    d = run.document()
    assert json.loads(json.dumps(d)) == d  # plain JSON types: lists, not tuples
    assert scenario_mod.loads(tomli_w.dumps(d)) == run.scenario  # no None: TOML has none


def test_a_base_scenarios_trace_file_is_read_from_its_own_folder(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "delays.csv").write_text("t,delay\n0,0.1\n5,0.3\n", encoding="utf-8")
    (tmp_path / "sub" / "s.toml").write_text(
        '[sim]\nplant = "kinematic"\n[channel]\ndelay_model = "trace"\ntrace = "delays.csv"\n',
        encoding="utf-8",
    )
    (run,) = make({"scenario": "sub/s.toml"}, tmp_path).runs()
    assert run.scenario.channel.trace == [(0.0, 0.1), (5.0, 0.3)]


def test_a_base_scenario_that_is_not_toml_or_names_a_missing_trace_names_its_file(
    tmp_path: Path,
) -> None:
    (tmp_path / "bad.toml").write_text("[graph\n", encoding="utf-8")
    text = message({"scenario": "bad.toml"}, tmp_path)
    assert f"the base scenario is invalid: {tmp_path / 'bad.toml'}: 1 problem(s)" in text
    assert "toml: not valid TOML" in text
    (tmp_path / "t.toml").write_text(
        '[channel]\ndelay_model = "trace"\ntrace = "gone.csv"\n', encoding="utf-8"
    )
    text = message({"scenario": "t.toml"}, tmp_path)
    assert f"the base scenario is invalid: {tmp_path / 't.toml'}: 1 problem(s)" in text
    assert "channel.trace" in text and "gone.csv" in text


def test_each_runs_hash_names_the_kernel_it_is_for() -> None:
    s = sweep_of(
        {"scenario": "paper-delay", "grid": {"graph.a": [0.2, 2.0]}},
        "kernels.toml",
        ROOT,
    )
    numpy, numba = s.runs(), s.runs("numba")
    assert [r.hash for r in numpy] == [run_hash(r.scenario, "numpy") for r in numpy]
    assert [r.hash for r in numba] == [run_hash(r.scenario, "numba") for r in numba]
    assert all(a.hash != b.hash for a, b in zip(numpy, numba, strict=True))
