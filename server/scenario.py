"""Scenario files: the pydantic model of a scenario, and reading one from TOML.

A scenario is everything that defines a trial: the field, the robots, the graph, the channel,
the reference, the time step, the default operator model, what the participant sees and the
obstacles. Every field has a default that reproduces the paper's experiment (6 robots on a
ring, T = 0.5 s, scattering), so an empty file is a valid scenario.

In: a TOML file or text, or a parsed document (a dict), with ``--set`` overrides
(server/overrides.py). Out: a validated, frozen :class:`Scenario` and its resolved views
(edges, offsets, initial positions, per-edge values), or one :class:`ScenarioError`.
Validation happens in two passes, both reported together as one ScenarioError: the model's
own field checks (types, ranges, unknown keys; translated in server/problems.py), then the
cross-field checks (server/checks.py: graph connectivity, counts, obstacles inside the field,
robots clear of obstacles, the allocation budgets of server/limits.py).
Every problem names the field (dotted path, robot ids 1-based), the value that arrived and
what is allowed.

The models of its tables ([field], [robots], ..., [display]) are server/sections.py. The names
other modules import from here (the tables, Problem, ScenarioError, apply_overrides, the MAX_*
limits...) are re-exported in ``__all__``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import tomli_w
from pydantic import BaseModel, ValidationError

from server.drivertable import Driver
from server.fieldtypes import FROZEN, DelayModel, Point, Policy, ReferenceMotion
from server.limits import (
    MAX_DELAY_SLOTS,
    MAX_GAIN,
    MAX_LENGTH,
    MAX_REACTION_TICKS,
    MAX_SAMPLE_VALUES,
    MAX_SEED,
    MAX_SPEED,
    MAX_TICKS,
    MAX_TOPIC_WIDTH,
)
from server.obstacles import Box, Circle, Obstacle, Polygon, Segment
from server.overrides import apply_overrides, parse_override, read_toml
from server.problems import ECHO_DEPTH, Problem, ScenarioError, problems_from_pydantic, too_deep
from server.sections import (
    CHANNEL_LINK_KEYS,
    DISPLAY_LINK_KEYS,
    REFERENCE_KEYS,
    REFERENCE_MOTION_KEYS,
    Channel,
    Display,
    FieldSize,
    Graph,
    Operator,
    Reference,
    Robots,
    Sim,
)
from server.traces import inline_trace

__all__ = [
    "CHANNEL_LINK_KEYS",
    "DISPLAY_LINK_KEYS",
    "ECHO_DEPTH",
    "MAX_DELAY_SLOTS",
    "MAX_GAIN",
    "MAX_LENGTH",
    "MAX_REACTION_TICKS",
    "MAX_SAMPLE_VALUES",
    "MAX_SEED",
    "MAX_SPEED",
    "MAX_TICKS",
    "MAX_TOPIC_WIDTH",
    "PAPER_OFFSETS",
    "REFERENCE_KEYS",
    "REFERENCE_MOTION_KEYS",
    "Box",
    "Channel",
    "Circle",
    "DelayModel",
    "Display",
    "Driver",
    "FieldSize",
    "Graph",
    "Obstacle",
    "Operator",
    "Point",
    "Policy",
    "Polygon",
    "Problem",
    "Reference",
    "ReferenceMotion",
    "Robots",
    "Scenario",
    "ScenarioError",
    "Segment",
    "Sim",
    "apply_overrides",
    "load",
    "loads",
    "parse_override",
]


#: The paper's formation offsets d_1..d_6 (m), Section V-A.
PAPER_OFFSETS: tuple[Point, ...] = (
    (0.35, 0.175),
    (0.0, 0.175),
    (-0.35, 0.175),
    (-0.35, -0.175),
    (0.0, -0.175),
    (0.35, -0.175),
)


X = TypeVar("X")


class Scenario(BaseModel):
    model_config = FROZEN

    name: str = "paper-delay"
    description: str = ""
    field: FieldSize = FieldSize()
    robots: Robots = Robots()
    graph: Graph = Graph()
    channel: Channel = Channel()
    reference: Reference = Reference()
    sim: Sim = Sim()
    operator: Operator = Operator()
    display: Display = Display()
    obstacles: list[Obstacle] = []
    driver: Driver | None = None

    # Resolved views: what the defaults mean for this robot count.

    def edge_list(self) -> list[tuple[int, int]]:
        """The graph's edges (1-based pairs); the ring when none are given."""
        if self.graph.edges is not None:
            return [(int(a), int(b)) for a, b in self.graph.edges]
        n = self.robots.count
        if n == 1:
            return []
        if n == 2:
            return [(1, 2)]
        return [(i, i % n + 1) for i in range(1, n + 1)]

    def offset_list(self) -> list[Point]:
        if self.robots.offsets is not None:
            return list(self.robots.offsets)
        n = self.robots.count
        if n == len(PAPER_OFFSETS):
            return list(PAPER_OFFSETS)
        cols = math.ceil(math.sqrt(n))
        rows = math.ceil(n / cols)
        s = 3.0 * self.robots.radius
        return [
            ((i % cols - (cols - 1) / 2) * s, ((rows - 1) / 2 - i // cols) * s) for i in range(n)
        ]

    def initial_list(self) -> list[Point]:
        init = self.robots.initial
        if isinstance(init, tuple):
            return [init] * self.robots.count
        return list(init)

    def per_edge(self, value: float | list[float]) -> list[float]:
        if isinstance(value, list):
            return [float(v) for v in value]
        return [float(value)] * len(self.edge_list())

    def edge_values(self, value: X | list[X]) -> list[X]:
        """One value per edge, of any type: the list as given, or the value repeated."""
        if isinstance(value, list):
            return list(value)
        return [value] * len(self.edge_list())

    def resolved(self) -> Scenario:
        """The same scenario with every default spelled out (what a summary records)."""
        return self.model_copy(
            update={
                "robots": self.robots.model_copy(update={"offsets": self.offset_list()}),
                "graph": self.graph.model_copy(update={"edges": self.edge_list()}),
            }
        )

    @classmethod
    def parse(cls, data: Mapping[str, Any], source: str = "scenario") -> Scenario:
        """Validate raw data (a parsed TOML or JSON document); raise ScenarioError listing
        every problem found."""
        try:
            scenario = cls.model_validate(dict(data))
        except ValidationError as exc:
            raise ScenarioError(source, problems_from_pydantic(exc, Scenario)) from None
        except RecursionError:
            raise ScenarioError(source, [too_deep("scenario")]) from None
        # Imported here, not at the top: the checks read these models (isinstance on the
        # obstacle kinds, Driver's defaults), so server.checks imports this module.
        from server.checks import check

        problems = check(scenario)
        if problems:
            raise ScenarioError(source, problems)
        return scenario

    def to_toml(self) -> str:
        return tomli_w.dumps(_tomlable(self.model_dump(mode="json", exclude_none=True)))


# -- loading ---------------------------------------------------------------------------------


def load(path: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Read a scenario TOML file, apply ``key=value`` overrides, validate. A trace file it
    names (``channel.trace``) is read from the file's folder and inlined as rows."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(source, [Problem("file", source, f"cannot read: {exc}")]) from None
    data = apply_overrides(read_toml(text, source), overrides, source)
    return Scenario.parse(inline_trace(data, path.parent, source), source=source)


def loads(text: str, source: str = "scenario", overrides: Sequence[str] = ()) -> Scenario:
    return Scenario.parse(
        apply_overrides(read_toml(text, source), overrides, source), source=source
    )


def _tomlable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _tomlable(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_tomlable(v) for v in value]
    return value
