"""A recorded trial, as the figures read it: samples.csv and summary.json, or stored rows,
into a typed :class:`Recorded`.

What flows in: the text of a trial's ``samples.csv`` (columns ``server.rows.RowLayout``'s)
and its ``summary.json`` (the resolved scenario and the metrics), from a folder written by
``hrn run`` (:func:`load`), from a running server's REST API (:func:`fetch`), or rows handed
over by the server itself (``Recorded(rows, summary, label, columns)``). What flows out: a
:class:`Recorded` whose rows have been checked against the scenario's robot count and their
columns (``server.rows.RowLayout``: a file from before the optional columns has those of
``RowLayout(n)``) and whose quantities are read by name (``t``,
``z``, ``u``, ``q``, ``storage``, ``supply``, ``q_r``, ``reference`` (q_r(t)),
``metrics``...). Anything else is a
:class:`FigureError` saying what was expected and what was found.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from server import export
from server.metrics import from_rows
from server.reference import rest_of
from server.rows import RowLayout
from server.scenario import Reference

FloatArray = NDArray[np.float64]

#: A trial id of the live server (``uuid4().hex[:12]``).
TRIAL_ID = re.compile(r"[0-9a-f]{12}")


class FigureError(ValueError):
    """A trial that cannot be drawn: says what was expected and what was found."""


@dataclass(frozen=True)
class Recorded:
    """A recorded trial, as the figures need it.

    Parameters
    ----------
    rows : array with shape (ticks, layout.width)
        One sample a tick, in the columns ``columns`` names.
    summary : dict
        The trial's summary.json: ``scenario`` (resolved), ``metrics``.
    label : str
        How legends and tables name the trial.
    columns : sequence of str, optional
        The rows' column names (``RowLayout.columns``); by default ``RowLayout(n)``'s.
    """

    rows: FloatArray
    summary: Mapping[str, Any]
    label: str
    columns: Sequence[str] | None = None
    n: int = field(init=False)
    layout: RowLayout = field(init=False)

    def __post_init__(self) -> None:
        scenario = self.summary.get("scenario")
        if not isinstance(scenario, Mapping):
            raise FigureError(
                f"{self.label}: summary.json has no 'scenario' table (the resolved scenario "
                "that hrn run and the server write)"
            )
        try:
            n = int(scenario["robots"]["count"])
        except (KeyError, TypeError, ValueError):
            raise FigureError(f"{self.label}: summary.json has no scenario.robots.count") from None
        try:
            layout = RowLayout(n) if self.columns is None else RowLayout.of_columns(self.columns)
        except ValueError as exc:
            raise FigureError(f"{self.label}: {exc}") from None
        if layout.n != n:  # said as for rows without their columns: by the width
            layout = RowLayout(n, layout.extras)
        if self.rows.ndim != 2 or self.rows.shape[1] != layout.width:
            need = f"server.export.columns({n})" if self.columns is None else "their columns"
            raise FigureError(
                f"{self.label}: samples have {self.rows.shape[-1]} columns, but the scenario's "
                f"{n} robots need {layout.width} ({need})"
            )
        if len(self.rows) == 0:
            raise FigureError(f"{self.label}: samples.csv has no rows: nothing to draw")
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "layout", layout)

    # Columns, by name (the symbols of docs/model.md, "The sample row").

    @property
    def scenario(self) -> Mapping[str, Any]:
        """The resolved scenario (a JSON document)."""
        s: Mapping[str, Any] = self.summary["scenario"]
        return s

    @property
    def t(self) -> FloatArray:
        """Sample times, shape (ticks,) (s)."""
        return self.rows[:, self.layout.t]

    @property
    def z(self) -> FloatArray:
        """z, shape (ticks, 2) (m)."""
        return self.rows[:, self.layout.z]

    @property
    def u(self) -> FloatArray:
        """u_h applied over each tick, shape (ticks, 2) (m/s)."""
        return self.rows[:, self.layout.u_h]

    @property
    def q(self) -> FloatArray:
        """Biased positions q_i, shape (ticks, n, 2) (m)."""
        return self.layout.positions(self.rows)

    @property
    def storage(self) -> FloatArray:
        """S = S_rob + S_ch, shape (ticks,)."""
        return self.rows[:, self.layout.S_rob] + self.rows[:, self.layout.S_ch]

    @property
    def supply(self) -> FloatArray:
        """W, the operator's supply so far, shape (ticks,)."""
        return self.rows[:, self.layout.W]

    @property
    def s0(self) -> float:
        """S(0): the summary's, else the first row's."""
        s0 = self.metrics.get("s0")
        return float(s0) if isinstance(s0, int | float) else float(self.storage[0])

    @property
    def q_r(self) -> FloatArray:
        """The reference's starting position ``reference.position``, shape (2,) (m): q_r
        itself when it does not move."""
        return np.asarray(self.scenario["reference"]["position"], dtype=np.float64)

    @property
    def moving(self) -> bool:
        """Whether the rows carry q_r(t) (``qr_x``, ``qr_y``: a moving reference)."""
        return self.layout.qr is not None

    @property
    def reference(self) -> FloatArray:
        """q_r(t) per sample, shape (ticks, 2) (m): the ``qr`` columns, else q_r repeated."""
        if self.layout.qr is not None:
            return self.rows[:, self.layout.qr]
        return np.broadcast_to(self.q_r, (len(self.rows), 2))

    @property
    def tolerance(self) -> float:
        return float(self.scenario["reference"]["tolerance"])

    @property
    def accessible(self) -> list[int]:
        """V_h, 1-based."""
        return [int(i) for i in self.scenario["robots"]["accessible"]]

    @property
    def metrics(self) -> Mapping[str, Any]:
        """The summary's measures, or measured from the rows when it has none."""
        m = self.summary.get("metrics")
        if isinstance(m, Mapping):
            return m
        dt = float(self.scenario["sim"]["dt"])
        try:
            rest = rest_of(Reference.model_validate(self.scenario["reference"]))
        except ValidationError as exc:
            raise FigureError(f"{self.label}: summary.json's scenario.reference: {exc}") from None
        return from_rows(self.rows, self.layout, self.q_r, self.tolerance, dt, rest)

    @property
    def error(self) -> FloatArray:
        """max_i |q_i - q_r(t)| per sample, shape (ticks,) (m)."""
        d = self.q - self.reference[:, None, :]
        return np.asarray(np.sqrt((d * d).sum(axis=2)).max(axis=1))


# -- loading ---------------------------------------------------------------------------------


def from_csv(samples: str | bytes, summary: Mapping[str, Any], label: str) -> Recorded:
    """A trial from the text of a samples.csv and a parsed summary.json."""
    text = samples.decode("utf-8") if isinstance(samples, bytes) else samples
    header, _, body = text.partition("\n")
    cols = header.strip().split(",")
    if not cols or cols[0] != "t":
        raise FigureError(
            f"{label}: samples.csv must start with a header 't,z_x,z_y,...', got {header[:60]!r}"
        )
    rows = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2) if body.strip() else None
    return _checked(cols, rows if rows is not None else np.empty((0, len(cols))), summary, label)


def load(path: str | Path, label: str | None = None) -> Recorded:
    """A trial from a folder holding ``samples.csv`` and ``summary.json`` (as ``hrn run``
    writes), or from a ``samples.csv`` with its ``summary.json`` beside it."""
    path = Path(path)
    folder = path.parent if path.is_file() else path
    samples = path if path.is_file() else path / "samples.csv"
    if not folder.is_dir():
        raise FigureError(
            f"{path}: no such folder (expected one with samples.csv and summary.json)"
        )
    if not samples.is_file():
        raise FigureError(f"{folder}: no samples.csv here (hrn run --out {folder} writes one)")
    summary_path = folder / "summary.json"
    if not summary_path.is_file():
        raise FigureError(f"{folder}: no summary.json beside samples.csv (hrn run writes both)")
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FigureError(f"{summary_path}: not valid JSON: {exc}") from None
    if not isinstance(summary, dict):
        raise FigureError(f"{summary_path}: expected a JSON object, got {type(summary).__name__}")
    with samples.open(encoding="utf-8") as f:
        header_line, first_row = f.readline(), f.readline()
    if not first_row.strip():  # numpy would warn; say it plainly
        return _checked(
            header_line.strip().split(","), np.empty((0, 0)), summary, label or folder.name
        )
    try:
        header, rows = export.read_samples(samples)
    except ValueError as exc:
        raise FigureError(f"{samples}: not a samples.csv of numbers: {exc}") from None
    return _checked(header, rows, summary, label or _label(summary, folder.name))


def fetch(url: str, token: str, trial: str, timeout: float = 60.0) -> Recorded:
    """A trial from a running server (``hrn serve``): its samples.csv and summary.json
    through the REST API, with the experimenter token."""
    base = url.rstrip("/")
    if not TRIAL_ID.fullmatch(trial):
        raise FigureError(f"trial id: expected 12 hex digits, got {trial!r}")

    def get(name: str) -> bytes:
        req = urllib.request.Request(
            f"{base}/api/trials/{trial}" + (f"/{name}" if name else ""),
            headers={"Authorization": f"Bearer {token}"},
        )
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                data: bytes = resp.read()
                return data
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode("utf-8", "replace")
            with contextlib.suppress(json.JSONDecodeError, AttributeError):
                detail = str(json.loads(detail).get("detail", detail))
            what = name or "the trial"
            raise FigureError(f"{base}: trial {trial}: {what}: HTTP {exc.code}: {detail}") from None
        except urllib.error.URLError as exc:
            raise FigureError(f"{base}: cannot reach the server: {exc.reason}") from None
        except TimeoutError:  # connected, but no answer (urlopen's timeout while reading)
            raise FigureError(
                f"{base}: the server did not answer within {timeout:g} s ({name or 'the trial'})"
            ) from None

    view = json.loads(get(""))
    summary = json.loads(get("summary.json"))
    label = trial_label(
        str(view.get("scenario") or _label(summary, trial)),
        view.get("participant"),
        view.get("condition"),
        trial,
    )
    return from_csv(get("samples.csv"), summary, label)


def trial_label(scenario: str, participant: str | None, condition: str | None, trial: str) -> str:
    """How a server's trial is named in figures: its condition and participant when it has
    them (``delay, p01``), else its scenario and id."""
    parts = [p for p in (condition, participant) if p]
    return ", ".join(parts) if parts else f"{scenario} {trial}"


def _label(summary: Mapping[str, Any], fallback: str) -> str:
    scenario = summary.get("scenario")
    name = scenario.get("name") if isinstance(scenario, Mapping) else None
    return str(name) if name else fallback


def _checked(
    header: Sequence[str], rows: FloatArray, summary: Mapping[str, Any], label: str
) -> Recorded:
    trial_rows = np.asarray(rows, dtype=np.float64).reshape(-1, len(header))
    try:
        columns: list[str] | None = RowLayout.of_columns(header).columns()
    except ValueError:  # not a layout at all: said below against the scenario's robots
        columns = None
    trial = Recorded(trial_rows, summary, label, columns)
    expected = trial.layout.columns()
    if list(header) != expected:
        diff = next(
            (
                f"column {i + 1} is {h!r}, expected {e!r}"
                for i, (h, e) in enumerate(zip(header, expected, strict=False))
                if h != e
            ),
            f"{len(header)} columns, expected {len(expected)}",
        )
        raise FigureError(f"{label}: samples.csv header does not match {trial.n} robots: {diff}")
    return trial
