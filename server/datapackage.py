"""The ``datapackage.json`` of a study's dataset: a Frictionless Data tabular data package
(https://specs.frictionlessdata.io), one resource per CSV of :mod:`server.dataset`, every
column with its ``type``, a ``description`` and, where one applies, its ``unit``.

What flows through it: :class:`server.dataset.Table` objects (their columns) in; the
descriptor, a JSON-ready dict, out.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from server.questionnaires import TLX_ITEMS

if TYPE_CHECKING:
    from server.dataset import Items, Table
#: What each fixed column holds: (type, unit or None, description).
FIELDS: Mapping[str, tuple[str, str | None, str]] = {
    "session": ("string", None, "the session's id"),
    "participant": ("string", None, "the participant's label, as enrolled"),
    "condition": ("string", None, "the condition's name in the study file"),
    "position": (
        "integer",
        None,
        "1-based place of the trial in the session's order; empty for the practice trial",
    ),
    "repetition": ("integer", None, "1-based count of this condition so far in the session"),
    "practice": ("boolean", None, "the practice trial (not analysed)"),
    "trial": ("string", None, "the trial's id (trials/ID/ in dataset.zip)"),
    "state": (
        "string",
        None,
        "the trial's state: created, running, paused, finished or interrupted",
    ),
    "attempt": ("integer", None, "1 for a step's first trial, 2 for its first repeat ..."),
    "repeat_of": ("string", None, "the interrupted trial this one repeats"),
    "scripted": ("boolean", None, "the session was driven by hrn operate, not a person"),
    "samples": ("integer", None, "samples recorded (one a tick)"),
    "duration": ("number", "s", "time covered by the samples"),
    "arrival_time": (
        "number",
        "s",
        "first time, at or after the reference's final rest, after which every robot stays "
        "within the tolerance of q_r; empty if the last sample is outside",
    ),
    "z_arrival_time": ("number", "s", "the same for z, the mean of the accessible robots"),
    "final_max_error": ("number", "m", "largest distance of a robot from q_r at the end"),
    "final_z_error": ("number", "m", "distance of z from q_r at the end"),
    "input_integral": ("number", "m", "sum over ticks of |u_h| h"),
    "input_variation": ("number", "m/s", "sum over ticks of |u_h[k] - u_h[k-1]|"),
    "input_reversals": ("integer", None, "times the command turned more than 90 degrees"),
    "passivity_excess": ("number", "m^2", "max over k of S[k] - S[0] - W[k]"),
    "tracking_rms": ("number", "m", "sqrt of the mean over ticks of |z - q_r(t)|^2"),
    "s0": ("number", "m^2", "the storage S[0] at the start"),
    "op_gain": ("number", "1/s", "the operator's gain K, the proportional model fitted"),
    "op_delay": ("number", "s", "the operator's reaction delay tau, fitted"),
    "op_lag": ("number", "s", "the operator's lag T, fitted"),
    "op_vaf": ("number", "%", "the variance of u_h the fit accounts for"),
    "passive_band_upper": (
        "number",
        "rad/s",
        "highest frequency up to which Re G(jw) >= 0 continuously, the estimate's",
    ),
    "shortage": ("number", "1/s", "max(0, -min Re G) over the coherent band"),
    "strict_index": ("number", "1/s", "min Re G over the coherent band"),
    "time_domain_index": (
        "number",
        None,
        "sum over ticks of e^T u_h / sum of |e|^2, e = q_r - z",
    ),
    "min_supply": ("number", "m^2/s", "the minimum over t of the running integral of e^T u_h"),
    "degraded": (
        "integer",
        None,
        "1: the trial's timing fell short of a threshold of the server's degraded rule "
        "(the reasons: summary.json timing.degraded), 0: it did not; empty: unknown",
    ),
    "lateness_p99": ("number", "s", "99th percentile of the real-time loop's tick lateness"),
    "overruns": ("integer", None, "ticks that started more than a period late"),
    "stale_share": (
        "number",
        None,
        "share of the ticks a human drove whose command the dead-man timeout zeroed",
    ),
    "tlx_raw": ("number", None, "raw NASA-TLX: the mean of the six subscales, 0 to 100"),
    "tlx_weighted": ("number", None, "weighted NASA-TLX: sum of weight x rating / 15, 0 to 100"),
    "id": ("string", None, "the session's id"),
    "number": ("integer", None, "1-based enrolment number within the study"),
    "row": ("integer", None, "0-based row of the design's order (empty for random order)"),
    "conditions": ("string", None, "the session's condition order, space-separated"),
    "created": ("number", "s", "enrolment time, since the epoch (1970-01-01 UTC)"),
    "updated": ("number", "s", "last activity, since the epoch (1970-01-01 UTC)"),
    "current": ("integer", None, "0-based index of the session's current step"),
    "step": ("integer", None, "0-based index of the questionnaire's step in the session"),
    "questionnaire": ("string", None, "the questionnaire's name in the study file"),
    "item": (
        "string",
        None,
        "the item's name (NASA-TLX: mental ... frustration; pairwise comparisons: first-second)",
    ),
    "value": (
        "string",
        None,
        "the answer: a number for NASA-TLX and Likert items, text for "
        "text items, the chosen subscale for a pairwise comparison",
    ),
}
#: Flattened measures, by pattern: (type, unit, description).
PATTERNS: tuple[tuple[re.Pattern[str], tuple[str, str | None, str]], ...] = (
    (re.compile(r"path_length_\d+"), ("number", "m", "path length of robot i (1-based)")),
    (
        re.compile(r"contacts_(robot|obstacle)_events_\d+"),
        ("integer", None, "contacts begun, of robot or obstacle i (1-based)"),
    ),
    (
        re.compile(r"contacts_(robot|obstacle)_time_\d+"),
        ("number", "s", "time in contact, of robot or obstacle i (1-based)"),
    ),
    (re.compile(r"contacts_\w+_events"), ("integer", None, "contacts begun")),
    (re.compile(r"contacts_\w+_time"), ("number", "s", "time in contact")),
)


def field(name: str, items: Items | None = None) -> dict[str, Any]:
    """The Frictionless field descriptor of a column: ``name``, ``type``, ``description``,
    and ``unit`` where one applies."""
    kind: str
    unit: str | None
    if name in FIELDS:
        kind, unit, text = FIELDS[name]
    elif name.startswith("tlx_") and name[4:] in TLX_ITEMS:
        kind, unit = "integer", None
        text = f"NASA-TLX {name[4:]}: 0 to 100 in steps of 5" + (
            " (0 good, 100 poor)" if name == "tlx_performance" else " (0 low, 100 high)"
        )
    elif items is not None and name in items.kinds:
        kind = "integer" if items.kinds[name] == "likert" else "string"
        unit, text = None, items.labels[name] or name
    else:
        kind, unit, text = next(
            (spec for pattern, spec in PATTERNS if pattern.fullmatch(name)),
            ("number", None, "a measure of summary.json"),
        )
    out: dict[str, Any] = {"name": name, "type": kind, "description": text}
    if unit is not None:
        out["unit"] = unit
    if kind == "boolean":
        out["trueValues"], out["falseValues"] = ["true"], ["false"]
    return out


def resource(
    name: str, table: Table, description: str, items: Items | None = None
) -> dict[str, Any]:
    """One tabular data resource: the CSV ``name``.csv with its schema."""
    return {
        "name": name,
        "path": f"{name}.csv",
        "profile": "tabular-data-resource",
        "format": "csv",
        "mediatype": "text/csv",
        "encoding": "utf-8",
        "description": description,
        "schema": {
            "fields": [field(c, items) for c in table.columns],
            "missingValues": [""],
        },
    }


def datapackage(
    study: Mapping[str, Any], trials: Table, sessions: Table, answers: Table, items: Items
) -> dict[str, Any]:
    """The ``datapackage.json`` of a study's dataset (Frictionless Data: a tabular data
    package, one resource per CSV, every column with its type and unit)."""
    name = re.sub(r"[^a-z0-9._-]", "-", str(study.get("name", "study")).lower())
    return {
        "profile": "tabular-data-package",
        "name": name,
        "title": str(study.get("title") or name),
        "description": str(study.get("description") or ""),
        "resources": [
            resource("trials", trials, "one row per trial, practice and repeats included", items),
            resource("sessions", sessions, "one row per session (participant)"),
            resource("answers", answers, "every questionnaire answer, one row per item"),
        ],
    }
