"""Raw scenario documents: TOML text in, ``--set key=value`` overrides applied, a dict out.

What flows through here is not yet a scenario: a parsed TOML or JSON document (a plain dict),
and overrides given as ``key=value`` strings (the command line) or a mapping (the API). A
document nested too deeply to read is a :class:`ScenarioError`, not a ``RecursionError``.
The model (server/scenario.py) then validates the result.
"""

from __future__ import annotations

import argparse
import tomllib
from collections.abc import Mapping, Sequence
from typing import Any

from server.problems import Problem, ScenarioError, too_deep


def read_toml(text: str, source: str = "scenario") -> dict[str, Any]:
    """The document in a scenario's TOML text; a ScenarioError if it is not valid TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, [Problem("toml", None, f"not valid TOML: {exc}")]) from None
    except RecursionError:
        raise ScenarioError(source, [too_deep("toml")]) from None


def parse_override(item: str) -> tuple[str, Any]:
    """``"channel.delay=1.0"`` -> ``("channel.delay", 1.0)``; the value is read as TOML
    (numbers, strings, booleans, arrays), else taken as a bare string."""
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(
            "--set", [Problem("--set", item, "expected key=value, e.g. channel.delay=1.0")]
        )
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def apply_overrides(
    data: Mapping[str, Any], overrides: Sequence[str] | Mapping[str, Any], source: str = "--set"
) -> dict[str, Any]:
    """A copy of ``data`` with dotted-key overrides set. Unknown keys are left for the model
    to refuse, so the error names them like any other unknown key."""
    try:
        out: dict[str, Any] = _deepcopy(dict(data))
    except RecursionError:
        raise ScenarioError(source, [too_deep("scenario")]) from None
    items = (
        list(overrides.items())
        if isinstance(overrides, Mapping)
        else [parse_override(s) for s in overrides]
    )
    for key, value in items:
        parts = key.split(".")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ScenarioError(
                    source, [Problem(key, value, f"'{part}' is not a table, cannot set '{key}'")]
                )
            node = child
        node[parts[-1]] = value
    return out


def _deepcopy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _deepcopy(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_deepcopy(v) for v in value]
    return value


def add_scenario_args(
    p: argparse.ArgumentParser,
    what: str = "a scenario TOML file (see scenarios/)",
    example: str = "channel.delay=1.0",
) -> None:
    """The ``SCENARIO`` argument and the repeatable ``--set KEY=VALUE`` of every command that
    loads a scenario (``args.scenario``, ``args.overrides``)."""
    p.add_argument("scenario", help=what)
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override a scenario field, e.g. --set {example} (repeatable)",
    )
