"""Sweeps: one base scenario, many variants of it, each run once and cached.

What flows through here: a sweep document (a TOML file, or the same as JSON over the API) in,
a :class:`Sweep` out, whose :meth:`Sweep.runs` are the resolved, validated scenarios of every
run in a fixed order. :func:`run_sweep` (server/sweeprun.py, re-exported here) runs them.

The file::

    scenario = "paper-delay"          # a name (the sweep's folder, then scenarios/) or a path
    operator = "proportional:gain=0.5" # optional, as hrn run --operator
    seeds = 5                          # optional: sim.seed = base seed + s, s < 5
    [grid]                             # dotted key -> non-empty list: the product, in order
    "channel.delay" = [0.1, 0.5, 1.0]
    [random]                           # dotted key -> [lo, hi], drawn uniformly
    "graph.a" = [0.1, 2.0]
    samples = 20
    seed = 7
    [fixed]                            # dotted key -> value, for every run
    "sim.plant" = "kinematic"

Order: the grid's product with its first key slowest, then random sample j, then seed s
innermost; a run's index is its place in that order. Random key i (file order) draws
``default_rng([seed, i]).uniform(lo, hi, samples)``, so more samples keep the earlier ones.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.operator import with_operator
from server.overrides import apply_overrides, read_toml
from server.problems import Problem, ScenarioError
from server.scenario import Scenario
from server.sweepcache import DEFAULT_KERNEL, run_hash
from server.sweeprun import Progress, run_sweep
from server.traces import inline_trace

#: The most runs one sweep may expand to (grid product x samples x seeds).
SWEEP_LIMIT = 100_000
#: The keys a sweep document may have at its top level.
TOP_KEYS = ("scenario", "operator", "seeds", "grid", "random", "fixed")
#: The most seeds (``seeds = N``) and the largest ``[random] seed``.
MAX_SEEDS = SWEEP_LIMIT
MAX_RANDOM_SEED = 2**63 - 1
#: Where a scenario name is looked for after the sweep's own folder.
SHIPPED_SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
#: A run's id: its index, zero-padded to the widest index a sweep can have.
ID_WIDTH = len(str(SWEEP_LIMIT - 1))


class SweepError(ScenarioError):
    """A sweep that cannot be run; ``problems`` names each bad key and value."""


@dataclass(frozen=True)
class Run:
    """One run of a sweep: its place, its swept values and its resolved scenario."""

    index: int
    id: str
    values: dict[str, Any]
    """Swept key -> value (grid keys, random keys, ``sim.seed`` when ``seeds`` > 1)."""
    scenario: Scenario
    hash: str
    """The cache key (server.sweepcache.run_hash)."""

    def document(self) -> dict[str, Any]:
        """The scenario as a plain document, what a worker process is sent."""
        return self.scenario.model_dump(mode="json", exclude_none=True)


@dataclass(frozen=True)
class Sweep:
    """A validated sweep document. ``document``: the document with every default spelled out
    (what sweep.json records); ``keys``: the swept columns, in results.csv's order."""

    source: str
    document: dict[str, Any]
    keys: list[str]
    base: dict[str, Any] = field(repr=False)
    """The base scenario's document, the operator spec applied."""
    points: list[dict[str, Any]] = field(repr=False)
    """Each run's swept values, in run order."""

    def __len__(self) -> int:
        return len(self.points)

    def runs(self, kernel: str = DEFAULT_KERNEL) -> list[Run]:
        """Every run, validated; a SweepError naming the first bad run's values and the
        scenario's own problems (and how many runs in all are bad). ``kernel``: the batch
        tick's that will run them, which their hashes name (server.sweepcache.run_hash)."""
        fixed = self.document["fixed"]
        runs: list[Run] = []
        bad: list[tuple[int, dict[str, Any], ScenarioError]] = []
        for index, values in enumerate(self.points):
            try:
                # their problems are named below, with the sweep's source and the run
                scenario = Scenario.parse(apply_overrides(self.base, {**fixed, **values}))
            except ScenarioError as exc:
                bad.append((index, values, exc))
                continue
            runs.append(
                Run(index, f"{index:0{ID_WIDTH}d}", values, scenario, run_hash(scenario, kernel))
            )
        if bad:
            first, point, error = bad[0]
            where = ", ".join(f"{k} = {v!r}" for k, v in point.items()) or "no swept values"
            problems = [
                Problem(p.field, p.value, f"{p.message}; in run {first} ({where})")
                for p in error.problems
            ]
            if len(bad) > 1:
                problems.append(
                    Problem("runs", len(bad), f"{len(bad)} of {len(self)} runs are invalid")
                )
            raise SweepError(self.source, problems)
        return runs


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep TOML file; its ``scenario`` is found relative to the file's folder."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepError(source, [Problem("file", source, f"cannot read: {exc}")]) from None
    try:
        doc = read_toml(text)
    except ScenarioError as exc:
        raise SweepError(source, exc.problems) from None
    return sweep_of(doc, source, path.parent)


def sweep_of(doc: Mapping[str, Any], source: str, base: Path) -> Sweep:
    """Validate a sweep document (``source`` names it in errors; ``base``: the folder a
    scenario path is relative to, and the first folder a scenario name is looked for in)."""
    problems: list[Problem] = []
    for key, value in doc.items():
        if key not in TOP_KEYS:
            problems.append(
                Problem(key, value, f"unknown key in a sweep; allowed: {', '.join(TOP_KEYS)}")
            )
    scenario = doc.get("scenario")
    if not isinstance(scenario, str) or not scenario:
        problems.append(
            Problem("scenario", scenario, "the base scenario: a name in scenarios/ or a path")
        )
    operator = doc.get("operator")
    if operator is not None and (not isinstance(operator, str) or not operator):
        problems.append(
            Problem("operator", operator, "an operator spec, e.g. proportional:gain=0.5")
        )
    seeds = doc.get("seeds", 1)
    if not _is_int(seeds) or not 1 <= seeds <= MAX_SEEDS:
        problems.append(
            Problem("seeds", seeds, f"an integer from 1 to {MAX_SEEDS} (the limit MAX_SEEDS)")
        )
    grid = _table(doc, "grid", problems)
    random = _table(doc, "random", problems)
    fixed = _table(doc, "fixed", problems)
    samples, rseed = _random_options(random, problems)
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            problems.append(Problem(f"grid.{key}", values, "a non-empty list of values"))
    ranges = {k: _range(k, v, problems) for k, v in random.items()}
    _check_overlaps({"grid": grid, "random": random, "fixed": fixed}, problems)
    if _is_int(seeds) and seeds > 1 and "sim.seed" in {*grid, *random}:
        problems.append(
            Problem("seeds", seeds, "seeds > 1 sets sim.seed itself; do not also sweep sim.seed")
        )
    if problems:
        raise SweepError(source, problems)
    draws = samples if ranges else 1
    count = math.prod(len(v) for v in grid.values()) * draws * seeds
    if count > SWEEP_LIMIT:
        raise SweepError(
            source,
            [
                Problem(
                    "runs",
                    count,
                    f"a sweep has at most {SWEEP_LIMIT} runs (the limit SWEEP_LIMIT): "
                    "grid product x samples x seeds",
                )
            ],
        )
    data = _base(str(scenario), operator, source, base)
    base_seed = fixed.get("sim.seed", data["sim"]["seed"])
    if seeds > 1 and (not _is_int(base_seed) or base_seed < 0):
        raise SweepError(
            source,
            [Problem("fixed.sim.seed", base_seed, "seeds = N counts from it: an integer >= 0")],
        )
    document: dict[str, Any] = {"scenario": scenario}
    if operator is not None:
        document["operator"] = operator
    document |= {"seeds": seeds, "grid": grid, "random": {}, "fixed": fixed}
    if ranges:
        document["random"] = {**random, "samples": samples, "seed": rseed}
    keys = [*grid, *ranges] + (["sim.seed"] if seeds > 1 else [])
    points = _points(grid, ranges, draws, rseed, seeds, base_seed)
    return Sweep(source, document, keys, data, points)


def _points(
    grid: dict[str, Any],
    ranges: dict[str, tuple[float, float]],
    samples: int,
    rseed: int,
    seeds: int,
    base_seed: int,
) -> list[dict[str, Any]]:
    """Each run's swept values, in run order (grid product, then sample j, then seed s)."""
    draws = [
        np.random.default_rng([rseed, i]).uniform(lo, hi, samples).tolist()
        for i, (lo, hi) in enumerate(ranges.values())
    ]
    points: list[dict[str, Any]] = []
    for combo in itertools.product(*grid.values()):
        for j in range(samples):
            values = dict(zip(grid, combo, strict=True))
            values |= {k: draws[i][j] for i, k in enumerate(ranges)}
            for s in range(seeds):
                point = dict(values)
                if seeds > 1:
                    point["sim.seed"] = base_seed + s
                points.append(point)
    return points


def _base(scenario: str, operator: str | None, source: str, base: Path) -> dict[str, Any]:
    """The base scenario's document (trace inlined, the operator spec applied), validated:
    a SweepError names ``scenario`` or ``operator`` and the problem."""
    candidates = _candidates(scenario, base)
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        raise SweepError(
            source,
            [
                Problem(
                    "scenario",
                    scenario,
                    "no such scenario file: looked for " + ", ".join(map(str, candidates)),
                )
            ],
        )
    where = str(path)
    try:
        data = inline_trace(read_toml(path.read_text(encoding="utf-8"), where), path.parent, where)
        parsed = Scenario.parse(data, source=where)
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepError(source, [Problem("scenario", scenario, f"cannot read: {exc}")]) from None
    except ScenarioError as exc:
        raise SweepError(
            source,
            [Problem("scenario", scenario, f"the base scenario is invalid: {exc}")],
        ) from None
    try:
        parsed = with_operator(parsed, operator)
    except ScenarioError as exc:
        problems = "; ".join(f"{p.field}: {p.message} (got {p.value!r})" for p in exc.problems)
        raise SweepError(source, [Problem("operator", operator, problems)]) from None
    return parsed.model_dump(mode="json", exclude_none=True)


def _candidates(scenario: str, base: Path) -> list[Path]:
    """Where a scenario is looked for, in order: a path relative to the sweep's folder, a
    name in it (``NAME.toml``), a shipped scenario's name."""
    return [base / scenario, base / f"{scenario}.toml", SHIPPED_SCENARIOS / f"{scenario}.toml"]


def _table(doc: Mapping[str, Any], name: str, problems: list[Problem]) -> dict[str, Any]:
    """``[name]`` as dotted key -> value (nested TOML tables flattened), in file order."""
    table = doc.get(name, {})
    if not isinstance(table, dict):
        problems.append(Problem(name, table, "a table of dotted key = value"))
        return {}
    out: dict[str, Any] = {}
    _flatten(table, "", out)
    return out


def _flatten(table: Mapping[str, Any], prefix: str, out: dict[str, Any]) -> None:
    for key, value in table.items():
        if isinstance(value, dict) and value:
            _flatten(value, f"{prefix}{key}.", out)
        else:
            out[f"{prefix}{key}"] = value


def _random_options(random: dict[str, Any], problems: list[Problem]) -> tuple[Any, Any]:
    """``samples`` and ``seed`` (default 0) taken out of ``[random]``, checked."""
    samples = random.pop("samples", None)
    rseed = random.pop("seed", 0)
    if samples is None:
        if random:
            problems.append(
                Problem(
                    "random.samples", None, f"how many draws: an integer from 1 to {SWEEP_LIMIT}"
                )
            )
    elif not _is_int(samples) or not 1 <= samples <= SWEEP_LIMIT:
        problems.append(
            Problem("random.samples", samples, f"an integer from 1 to {SWEEP_LIMIT} (SWEEP_LIMIT)")
        )
    elif not random:
        problems.append(Problem("random.samples", samples, "[random] has no key to draw"))
    if not _is_int(rseed) or not 0 <= rseed <= MAX_RANDOM_SEED:
        problems.append(
            Problem(
                "random.seed", rseed, f"an integer from 0 to {MAX_RANDOM_SEED} (MAX_RANDOM_SEED)"
            )
        )
    return samples, rseed


def _range(key: str, value: Any, problems: list[Problem]) -> tuple[float, float]:
    """A ``[lo, hi]`` of finite numbers with lo < hi (its problem recorded, else)."""
    ok = (
        isinstance(value, list)
        and len(value) == 2
        and all(_is_number(v) and math.isfinite(v) for v in value)
    )
    if not ok:
        problems.append(Problem(f"random.{key}", value, "a range [lo, hi] of two finite numbers"))
    elif not value[0] < value[1]:
        problems.append(Problem(f"random.{key}", value, "a range [lo, hi] needs lo < hi"))
    return (float(value[0]), float(value[1])) if ok else (math.nan, math.nan)


def _check_overlaps(tables: dict[str, dict[str, Any]], problems: list[Problem]) -> None:
    """A key may be in one table only; nor may one table set a key inside another's."""
    seen: dict[str, str] = {}
    for name, table in tables.items():
        for key in table:
            for other, where in seen.items():
                if key == other or key.startswith(other + ".") or other.startswith(key + "."):
                    problems.append(
                        Problem(
                            f"{name}.{key}",
                            table[key],
                            f"{key!r} is also set in [{where}] as {other!r}; "
                            "a key belongs to one table",
                        )
                    )
            seen.setdefault(key, name)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


__all__ = [
    "SWEEP_LIMIT",
    "Progress",
    "Run",
    "Sweep",
    "SweepError",
    "load_sweep",
    "run_sweep",
    "sweep_of",
]
