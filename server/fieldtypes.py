"""The value types scenario fields are made of: bounded numbers whose error names the limit,
points, probabilities, the shape-picked unions of per-edge values and traces, and the pydantic
config of every scenario table (server/scenario.py)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import ConfigDict, Discriminator, Field, Tag

from server.limits import MAX_GAIN, MAX_LENGTH, MAX_SPEED, MAX_TICKS


def limited(name: str, value: float) -> dict[str, Any]:
    """Field arguments of an upper bound that the error message names (see
    server/problems.py: _limit_name)."""
    return {"le": value, "json_schema_extra": {"limit": name}}


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Length = Annotated[float, Field(gt=0, allow_inf_nan=False, **limited("MAX_LENGTH", MAX_LENGTH))]
Coordinate = Annotated[
    float, Field(ge=-MAX_LENGTH, allow_inf_nan=False, **limited("MAX_LENGTH", MAX_LENGTH))
]
Speed = Annotated[float, Field(gt=0, allow_inf_nan=False, **limited("MAX_SPEED", MAX_SPEED))]
Gain = Annotated[float, Field(gt=0, allow_inf_nan=False, **limited("MAX_GAIN", MAX_GAIN))]
Point = tuple[Coordinate, Coordinate]
#: A probability below 1 (a link that loses every message is no link).
Probability = Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]
#: A mean burst length of losses, in messages.
Burst = Annotated[float, Field(ge=1, allow_inf_nan=False, **limited("MAX_TICKS", MAX_TICKS))]
#: A count of ticks between two messages.
Every = Annotated[int, Field(ge=1, **limited("MAX_TICKS", MAX_TICKS))]
DelayModel = Literal["constant", "uniform", "steps", "random-walk", "trace"]
Policy = Literal["hold", "zero", "passive-hold"]
#: A row [t, T] of delay_steps: from t (s) on, messages are sent with delay T (s).
Step = tuple[NonNegative, NonNegative]
#: How the reference moves (issue 12).
ReferenceMotion = Literal["none", "steps", "multisine", "path"]
#: A jump length of a steps reference (m).
JumpLength = Annotated[float, Field(ge=0, allow_inf_nan=False, **limited("MAX_LENGTH", MAX_LENGTH))]
#: A multisine's amplitude (m): one for both axes, or [ax, ay].
Amplitude = Annotated[
    Annotated[Length, Tag("float")] | Annotated[tuple[Length, Length], Tag("tuple[ax, ay]")],
    Discriminator(lambda v: "tuple[ax, ay]" if isinstance(v, list | tuple) else "float"),
]
#: The keys of [reference] that belong to each motion (the others are refused with it).


# The unions below pick their member by the value's shape, so that a bad value is told
# what is wrong with it as what it looks like, not as every member; the tags look like the
# member names that server/problems.py leaves out of a field's path.


def _rows_or_edges(value: Any) -> str:
    nested = isinstance(value, list) and value and isinstance(value[0], list | tuple)
    per_edge = nested and value[0] and isinstance(value[0][0], list | tuple)
    return "list[per edge]" if per_edge else "list[rows]"


def _row_width(value: Any) -> str:
    return (
        "tuple[t, edge, delay]"
        if isinstance(value, list | tuple) and len(value) == 3
        else ("tuple[t, delay]")
    )


def _file_or_rows(value: Any) -> str:
    return "str" if isinstance(value, str) else "list[rows]"


#: delay_steps: rows for every edge, or one list of rows per edge.
Steps = Annotated[
    Annotated[list[Step], Tag("list[rows]")] | Annotated[list[list[Step]], Tag("list[per edge]")],
    Discriminator(_rows_or_edges),
]
#: A row of a delay trace: [t, delay] for every edge, or [t, "i-j", delay] for one edge.
TraceRow = Annotated[
    Annotated[tuple[NonNegative, NonNegative], Tag("tuple[t, delay]")]
    | Annotated[tuple[NonNegative, str, NonNegative], Tag("tuple[t, edge, delay]")],
    Discriminator(_row_width),
]
#: A trace: a file name (read by load), or its rows.
Trace = Annotated[
    Annotated[str, Tag("str")] | Annotated[list[TraceRow], Tag("list[rows]")],
    Discriminator(_file_or_rows),
]
#: A topic template, made once per robot: short, and with a short field width.
Topic = Annotated[str, Field(max_length=200)]


#: Every scenario table's pydantic config: unknown keys are refused and a validated value
#: never changes. Each module keeps its own base class with it, so that linters see the
#: tables as pydantic models (ruff does not follow a base class across files).
FROZEN = ConfigDict(extra="forbid", frozen=True)
