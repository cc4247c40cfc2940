"""Delay traces: a CSV file of measured delays, read into rows that the scenario holds.

In: a scenario document (a dict, overrides applied) whose ``channel.trace`` names a file,
and the folder of the scenario file that names it. Out: the same document with the file's
rows inlined (``[[t, delay], ...]`` or ``[[t, "i-j", delay], ...]``), so that the validated
scenario, its resolved TOML and every trial that stores it hold the trace itself and replay
it without the file. The file is read only here, when a scenario is loaded from a file
(:func:`server.scenario.load`): its name is relative to that file's folder and stays inside
it. What the rows mean and how they are checked: server/linkchecks.py, docs/model.md.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

from server.limits import MAX_TRACE_ROWS
from server.problems import Problem, ScenarioError

#: The two headers a trace file may have.
HEADERS = (("t", "delay"), ("t", "edge", "delay"))
FIELD = "channel.trace"


def inline_trace(data: dict[str, Any], folder: Path, source: str) -> dict[str, Any]:
    """``data`` with a trace file named in ``channel.trace`` replaced by its rows; ``data``
    itself if it names none. Raises ScenarioError naming ``channel.trace`` and the file."""
    channel = data.get("channel")
    if not isinstance(channel, dict) or not isinstance(channel.get("trace"), str):
        return data
    name = channel["trace"]
    rows = read_trace(name, folder, source)
    return {**data, "channel": {**channel, "trace": rows}}


def read_trace(name: str, folder: Path, source: str = "scenario") -> list[list[Any]]:
    """The rows of the trace file ``name`` in ``folder``: ``[t, delay]`` or
    ``[t, "i-j", delay]`` (s). Times and delays are checked here only as numbers; the
    scenario's checks say what else they must be."""

    def fail(message: str) -> ScenarioError:
        return ScenarioError(source, [Problem(FIELD, name, message)])

    if (
        not name
        or PurePosixPath(name).is_absolute()
        or PureWindowsPath(name).is_absolute()
        or ".." in PurePosixPath(name.replace("\\", "/")).parts
    ):
        raise fail(
            "a trace file's name is relative to the scenario file's folder and stays inside "
            "it (no absolute path, no '..')"
        )
    root = folder.resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise fail(f"the trace file must lie inside the scenario's folder {root}")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            return _rows(csv.reader(f), fail)
    except OSError as exc:
        raise fail(f"cannot read the trace file: {exc}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise fail(f"not a CSV text file: {exc}") from None


def _rows(reader: Any, fail: Any) -> list[list[Any]]:
    header: tuple[str, ...] | None = None
    rows: list[list[Any]] = []
    for cells in reader:
        line = reader.line_num
        if not cells or all(not c.strip() for c in cells):
            continue
        if header is None:
            header = tuple(c.strip().lower() for c in cells)
            if header not in HEADERS:
                raise fail(
                    f"line {line}: the header must be 't,delay' or 't,edge,delay', got "
                    f"{','.join(cells)!r}"
                )
            continue
        if len(cells) != len(header):
            raise fail(
                f"line {line}: expected {len(header)} columns ({','.join(header)}), got "
                f"{len(cells)}"
            )
        if len(rows) == MAX_TRACE_ROWS:
            raise fail(f"more than MAX_TRACE_ROWS = {MAX_TRACE_ROWS:,} rows (the limit)")
        row: list[Any] = []
        for col, cell in zip(header, cells, strict=True):
            if col == "edge":
                row.append(cell.strip())
                continue
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise fail(f"line {line}: {col} must be a finite number, got {cell!r}")
            row.append(value)
        rows.append(row)
    if header is None:
        raise fail("the trace file is empty: expected a header 't,delay' or 't,edge,delay'")
    return rows
