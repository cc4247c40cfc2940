"""Problems: what is wrong with a scenario, and the one error that carries them.

In: a pydantic ``ValidationError`` from the model's field checks, or the problems found by the
cross-field checks (server/checks.py), the budgets (server/limits.py) and the readers of raw
documents (server/overrides.py). Out: :class:`Problem` (field, value that arrived, what is
allowed) and :class:`ScenarioError` (a 422 listing every problem). Pydantic's errors are
translated here, naming the field by its dotted path and, for a bound, the limit behind it.
"""

from __future__ import annotations

import math
import typing
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from server.errors import Invalid


def too_deep(field: str) -> Problem:
    """The problem of a document nested deeper than Python can read (a RecursionError)."""
    return Problem(field, None, "nested too deeply to read (a scenario is a few tables deep)")


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a scenario: where, what arrived, what is allowed."""

    field: str
    value: Any
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message} (got {self.value!r})"

    def as_dict(self) -> dict[str, Any]:
        return {"field": self.field, "value": _jsonable(self.value), "message": self.message}


class ScenarioError(Invalid):
    """A scenario that cannot be run; ``problems`` lists every reason."""

    def __init__(self, source: str, problems: Sequence[Problem]) -> None:
        self.source = source
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{source}: {len(self.problems)} problem(s)\n{lines}")

    def detail(self) -> list[dict[str, Any]]:
        """One ``{"field", "value", "message"}`` per problem (the 422 body's ``detail``)."""
        return [p.as_dict() for p in self.problems]


# -- error formatting ----------------------------------------------------------------------


def problems_from_pydantic(exc: ValidationError, root: type[BaseModel]) -> list[Problem]:
    """One problem per field of a ``ValidationError`` of the model ``root`` (the Scenario)."""
    # A union (number | list) reports once per member; the first member's reason is the
    # one a person needs, so keep one problem per field.
    out: dict[str, Problem] = {}
    for err in exc.errors():
        p = _problem_from_pydantic(err, root)
        out.setdefault(p.field, p)
    return list(out.values())


def _problem_from_pydantic(err: Mapping[str, Any], root: type[BaseModel]) -> Problem:
    loc = [p for p in err.get("loc", ()) if not _is_union_tag(p)]
    field = ""
    for part in loc:
        if isinstance(part, int):
            field += f"[{part}]"
        else:
            field += ("." if field else "") + str(part)
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    if kind == "extra_forbidden":
        parent = field.rpartition(".")[0] or "the top level"
        allowed = _allowed_keys(loc[:-1], root)
        msg = f"unknown key in {parent}" + (f"; allowed: {', '.join(allowed)}" if allowed else "")
    elif kind == "finite_number":
        msg = "must be a finite number (no inf or nan)"
    elif kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        sym = {
            "greater_than": ">",
            "greater_than_equal": ">=",
            "less_than": "<",
            "less_than_equal": "<=",
        }[kind]
        bound = next(iter(ctx.values()), "?")
        msg = f"must be {sym} {bound}"
        limit = _limit_name(loc, bound, root)
        if limit is not None:
            msg += f" (the limit {limit})"
    elif kind == "literal_error":
        msg = f"must be one of {ctx.get('expected', '?')}"
    elif kind == "union_tag_invalid":
        msg = f"obstacle kind must be one of {ctx.get('expected_tags', '?')}"
    else:
        msg = str(err.get("msg", "invalid"))
    return Problem(field or "scenario", _shallow(err.get("input")), msg)


def _is_union_tag(part: Any) -> bool:
    # pydantic puts the union member's name into loc ("float", "list[...]", "box"...).
    return isinstance(part, str) and (
        part
        in {
            "float",
            "int",
            "str",
            "bool",
            "box",
            "circle",
            "segment",
            "polygon",
            "constrained-float",
            "constrained-int",
        }
        or part.startswith(("list[", "tuple[", "function-", "literal["))
    )


def _limit_name(loc: Sequence[Any], bound: Any, root: type[BaseModel]) -> str | None:
    """The name of the limit constant (MAX_SPEED...) behind a bound that ``loc`` broke."""
    model: type[BaseModel] | None = root
    info: FieldInfo | None = None
    for part in loc:
        if model is None or isinstance(part, int):
            continue
        info = model.model_fields.get(str(part))
        if info is None:
            return None
        model = _model_of(info.annotation)
    if info is None:
        return None
    names = {
        f.json_schema_extra["limit"]
        for f in _field_infos(info, depth=0)
        if isinstance(f.json_schema_extra, dict)
        and any(bound in (getattr(m, "le", None), getattr(m, "ge", None)) for m in f.metadata)
    }
    return ", ".join(sorted(map(str, names))) or None


def _field_infos(ann: Any, depth: int) -> Iterator[FieldInfo]:
    """Every FieldInfo in an annotation (through unions, lists, tuples and Annotated)."""
    if depth > 8:
        return
    if isinstance(ann, FieldInfo):
        yield ann
        ann = ann.annotation
    for arg in typing.get_args(ann):
        yield from _field_infos(arg, depth + 1)


def _allowed_keys(loc: Sequence[Any], root: type[BaseModel]) -> list[str]:
    model: type[BaseModel] | None = root
    for part in loc:
        if model is None or isinstance(part, int):
            continue
        info = model.model_fields.get(str(part))
        if info is None:
            return []
        model = _model_of(info.annotation)
    return sorted(model.model_fields) if model is not None else []


def _model_of(ann: Any) -> type[BaseModel] | None:
    """The table model behind an annotation: ``Robots``, or ``Driver`` in ``Driver | None``;
    for a list of obstacles, none (their keys depend on the kind)."""
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    members = [m for m in typing.get_args(ann) if isinstance(m, type) and issubclass(m, BaseModel)]
    return members[0] if len(members) == 1 else None


#: How deep a value that arrived is echoed in a problem; deeper parts become "...".
ECHO_DEPTH = 8


def _shallow(value: Any, depth: int = ECHO_DEPTH) -> Any:
    """``value`` with what is nested deeper than ``depth`` replaced by ``"..."``, so that a
    hostile document cannot make the error itself recurse without end."""
    if isinstance(value, dict | list | tuple):
        if depth <= 0:
            return "..."
        if isinstance(value, dict):
            return {k: _shallow(v, depth - 1) for k, v in value.items()}
        return [_shallow(v, depth - 1) for v in value]
    return value


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)
