"""A study's data as tables: ``trials.csv``, ``sessions.csv``, ``answers.csv``, the
``datapackage.json`` that describes them, and ``dataset.zip`` that holds them with every
trial's ``samples.csv`` and ``summary.json`` and the study file.

What flows through it: a read connection to the trial database (its ``trials`` table and the
session tables of :mod:`server.tables`: ``sessions``, ``steps``, ``session_trials``,
``answers``) and a study's name in; :class:`Table` objects (CSV text), a Frictionless Data
package descriptor (a dict) and a zip file out. No HTTP here: ``server.api.datasets`` serves
these, ``server.studycli`` writes them.

``trials.csv`` has one row per trial a session of the study made, practice and repeats
included, ordered by session number, then step, then attempt. Its columns, in order:
:data:`ID_COLUMNS`; every measure of ``summary.json``'s ``metrics`` in that file's order,
lists and tables flattened (``path_length`` -> ``path_length_1`` .. ``path_length_n``,
``contacts.total_events`` -> ``contacts_total_events``); the operator analysis' numbers
(``server.identify.STUDY_COLUMNS``, empty where it cannot back them); the NASA-TLX scores of
the trial (:data:`TLX_COLUMNS` when the study has the TLX, plus ``tlx_weighted`` when it
weights); the study's own items of ``after = "trial"`` questionnaires, by their names; then
:data:`TIMING_COLUMNS`, how the trial kept time (its stored ``timing``, ``server.degraded``).
Missing values are empty cells, booleans ``true``/``false``, floats written so that they
read back exactly (``repr``).
"""

from __future__ import annotations

import csv
import io
import json
import sqlite3
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import IO, Any

import numpy as np
import tomli_w

from server import datapackage, degraded, export, identify, summary, tables
from server.errors import Invalid
from server.export import cell
from server.questionnaires import TLX_ITEMS, TLX_PAIRS, answer_columns, tlx_scores, tlx_weights
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation
from server.study import Questionnaire

#: A cell of a table: empty (None), a boolean, a number or text.
Cell = str | int | float | bool | None

#: The first columns of ``trials.csv``: which trial of which session this is.
ID_COLUMNS = (
    "session",
    "participant",
    "condition",
    "position",
    "repetition",
    "practice",
    "trial",
    "state",
    "attempt",
    "repeat_of",
    "scripted",
)
#: The last columns of ``trials.csv``: how the trial kept time, from its stored timing.
#: ``degraded`` is 1 when ``server.degraded`` gives a reason (the reasons are in the trial's
#: summary.json ``timing.degraded``), 0 when none; empty, as the others, when the trial has
#: no timing (not ended, never started); ``stale_share`` is empty for a trial recorded
#: before it was measured.
TIMING_COLUMNS = ("degraded", "lateness_p99", "overruns", "stale_share")
#: The NASA-TLX columns of ``trials.csv`` (raw scores), when the study has the TLX.
TLX_COLUMNS = (*(f"tlx_{item}" for item in TLX_ITEMS), "tlx_raw")
#: The column added when a questionnaire of the study is weighted.
TLX_WEIGHTED = "tlx_weighted"
#: The scalar measures of ``summary.json`` in its order: the columns of a study with no trial.
METRIC_COLUMNS = (
    "samples",
    "duration",
    "arrival_time",
    "z_arrival_time",
    "final_max_error",
    "final_z_error",
    "input_integral",
    "input_variation",
    "input_reversals",
    "passivity_excess",
    "tracking_rms",
    "s0",
)
#: Measures that are tables or lists: a null one (contacts of a trial cut by a crash) adds no
#: column of its own.
NESTED_METRICS = frozenset({"path_length", "contacts"})
SESSION_COLUMNS = (
    "id",
    "participant",
    "number",
    "row",
    "conditions",
    "state",
    "scripted",
    "created",
    "updated",
    "current",
)
ANSWER_COLUMNS = ("session", "participant", "step", "questionnaire", "trial", "item", "value")


@dataclass(frozen=True)
class Table:
    """Rows under named columns (a row lacking a column has an empty cell there)."""

    columns: tuple[str, ...]
    rows: tuple[Mapping[str, Cell], ...]

    def csv(self) -> str:
        """The table as CSV text: a header line, then a line per row (``\\n`` ends each)."""
        out = io.StringIO()
        w = csv.writer(out, lineterminator="\n")
        w.writerow(self.columns)
        for row in self.rows:
            w.writerow([cell(row.get(c)) for c in self.columns])
        return out.getvalue()


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Cell]]:
    """``summary.json``'s metrics as (column, value) in their order: a list's items as
    ``name_1..name_n``, a table's keys as ``name_key``; a null nested measure is left out."""
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from flatten(value, name + "_")
        elif isinstance(value, list):
            for i, v in enumerate(value, start=1):
                yield f"{name}_{i}", v
        elif value is None and not prefix and key in NESTED_METRICS:
            continue
        else:
            yield name, value


def _union(orders: Iterable[Sequence[str]]) -> list[str]:
    """Every name of ``orders`` once: the longest order first, then names it lacks."""
    lists = sorted(orders, key=len, reverse=True)
    seen: dict[str, None] = {}
    for names in lists:
        for n in names:
            seen.setdefault(n)
    return list(seen)


def _cursor(conn: sqlite3.Connection) -> sqlite3.Cursor:
    cur = conn.cursor()
    cur.row_factory = sqlite3.Row
    return cur


@dataclass(frozen=True)
class Items:
    """What a study asks after each trial: its answer columns of trials.csv (the TLX scores
    when it has the TLX, ``tlx_weighted`` when weighted, then its own items) and its own
    items' labels and kinds."""

    columns: tuple[str, ...]
    labels: Mapping[str, str]
    kinds: Mapping[str, str]

    @property
    def weighted(self) -> bool:
        return TLX_WEIGHTED in self.columns

    @property
    def names(self) -> tuple[str, ...]:
        """The study's own items (the columns that are not TLX scores)."""
        return tuple(c for c in self.columns if c not in TLX_COLUMNS and c != TLX_WEIGHTED)


def items_of(docs: Iterable[Mapping[str, Any]]) -> Items:
    """The after-trial answer columns of one or more versions of a study
    (``Study.model_dump`` dicts, as the ``sessions.study_doc`` column holds them), each once
    in the order they first come (``questionnaires.answer_columns``)."""
    columns: dict[str, None] = {}
    labels: dict[str, str] = {}
    kinds: dict[str, str] = {}
    for doc in docs:
        qs = [Questionnaire.model_validate(q) for q in doc.get("questionnaires") or ()]
        for c in answer_columns(qs):
            columns.setdefault(c)
        for item in (i for q in qs if q.after == "trial" for i in q.items):
            labels.setdefault(item.name, item.label)
            kinds.setdefault(item.name, item.kind)
    return Items(tuple(columns), labels, kinds)


def study_docs(conn: sqlite3.Connection, study: str) -> list[dict[str, Any]]:
    """Every version of the study its sessions were enrolled in, oldest first."""
    rows = _cursor(conn).execute(
        "SELECT study_doc FROM sessions WHERE study = ? ORDER BY number", (study,)
    )
    docs: list[dict[str, Any]] = []
    for r in rows:
        doc = json.loads(r["study_doc"])
        if doc not in docs:
            docs.append(doc)
    return docs


def trial_summary(conn: sqlite3.Connection, row: Mapping[str, Any]) -> dict[str, Any] | None:
    """A session trial's ``summary.json``: the stored one of a finished trial; else, when it
    has samples, one measured now from them (contacts unknown); else None."""
    if row["summary"] is not None:
        out: dict[str, Any] = json.loads(row["summary"])
        return out
    (ticks,) = conn.execute(
        "SELECT COALESCE(SUM(rows), 0) FROM samples WHERE trial = ?", (row["trial"],)
    ).fetchone()
    if not ticks:
        return None
    scenario = Scenario.parse(json.loads(row["scenario"]), source=f"trial {row['trial']}")
    s0 = Simulation(scenario).s0
    timing = json.loads(row["timing"]) if row["timing"] else None
    layout = tables.trial_layout(conn, row["trial"])
    text = summary.measure(conn, row["trial"], layout, scenario, None, s0, int(ticks), timing)
    measured: dict[str, Any] = json.loads(text)
    return measured


_TRIALS_SQL = """
SELECT s.id AS session, s.participant, s.number, s.scripted, st.trial, st.step, st.attempt,
       st.repeat_of, sp.spec, t.state, t.summary, t.scenario, t.n, t.timing
FROM session_trials st
JOIN sessions s ON s.id = st.session
JOIN steps sp ON sp.session = st.session AND sp.idx = st.step
JOIN trials t ON t.id = st.trial
WHERE s.study = ?
ORDER BY s.number, st.step, st.attempt
"""


def _answers(conn: sqlite3.Connection, study: str) -> list[sqlite3.Row]:
    return list(
        _cursor(conn).execute(
            "SELECT a.session, s.participant, a.step, a.questionnaire, a.trial, a.item, a.value "
            "FROM answers a JOIN sessions s ON s.id = a.session WHERE s.study = ? "
            "ORDER BY s.number, a.step, a.rowid",
            (study,),
        )
    )


def trials_table(
    conn: sqlite3.Connection, study: str, docs: Sequence[Mapping[str, Any]] = ()
) -> Table:
    """``trials.csv`` of a study (module docstring). ``docs``: versions of the study beside
    those its sessions hold (the file as it is now), for the columns of its items."""
    items = items_of([*docs, *study_docs(conn, study)])
    answers = _answers(conn, study)
    by_trial: dict[str, dict[str, Any]] = {}
    pairs: dict[str, dict[str, str]] = {}
    tlx = set(TLX_ITEMS)
    for a in answers:
        value = json.loads(a["value"])
        if a["item"] in TLX_PAIRS:
            pairs.setdefault(a["session"], {})[a["item"]] = value
        elif a["trial"] is not None:
            by_trial.setdefault(a["trial"], {})[a["item"]] = value
    rows: list[dict[str, Cell]] = []
    metric_orders: list[list[str]] = [list(METRIC_COLUMNS)]
    for r in _cursor(conn).execute(_TRIALS_SQL, (study,)):
        spec = json.loads(r["spec"])
        row: dict[str, Cell] = {
            "session": r["session"],
            "participant": r["participant"],
            "condition": spec.get("condition"),
            "position": spec.get("position"),
            "repetition": spec.get("repetition"),
            "practice": spec.get("kind") == "practice",
            "trial": r["trial"],
            "state": r["state"],
            "attempt": r["attempt"],
            "repeat_of": r["repeat_of"],
            "scripted": bool(r["scripted"]),
        }
        summ = trial_summary(conn, r)
        if summ is not None:
            flat = dict(flatten(summ.get("metrics") or {}))
            metric_orders.append(list(flat))
            row.update(flat)
            row.update(operator_row(conn, r["trial"], json.loads(r["scenario"])))
        given = by_trial.get(r["trial"], {})
        scores = {k: v for k, v in given.items() if k in tlx}
        if len(scores) == len(TLX_ITEMS):
            weights = _weights(pairs.get(r["session"])) if items.weighted else None
            row.update(_tlx(scores, weights))
        for name in items.names:
            row[name] = given.get(name)
        row.update(timing_row(json.loads(r["timing"]) if r["timing"] else None))
        rows.append(row)
    columns = (
        *ID_COLUMNS,
        *_union(metric_orders),
        *identify.STUDY_COLUMNS,
        *items.columns,
        *TIMING_COLUMNS,
    )
    return Table(tuple(columns), tuple(rows))


def timing_row(timing: Mapping[str, Any] | None) -> dict[str, Cell]:
    """The :data:`TIMING_COLUMNS` of a trial of this stored ``timing`` (None: unknown)."""
    if timing is None:
        return dict.fromkeys(TIMING_COLUMNS)
    reasons = degraded.of_record(timing)
    return {
        "degraded": None if reasons is None else int(bool(reasons)),
        "lateness_p99": timing.get("lateness_p99"),
        "overruns": timing.get("overruns"),
        "stale_share": timing.get("stale_share"),
    }


def operator_row(
    conn: sqlite3.Connection, trial: str, scenario: Mapping[str, Any]
) -> dict[str, Cell]:
    """The operator analysis' columns of a trial with samples (``identify.study_row``)."""
    layout = tables.trial_layout(conn, trial)
    chunks = [
        np.frombuffer(data, dtype="<f8").reshape(count, layout.width)
        for count, data in conn.execute(
            "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
        )
    ]
    rows = np.concatenate(chunks) if chunks else layout.empty(0)
    sim = scenario["sim"]
    signals = identify.Signals.of_rows(
        rows, layout, scenario["reference"]["position"], float(sim.get("dt", 0.01))
    )
    return dict(identify.study_row(signals))


def _weights(pair_answers: Mapping[str, str] | None) -> dict[str, int] | None:
    """The session's TLX weights from its 15 pairwise comparisons, None until it has made
    them all."""
    try:
        return dict(tlx_weights(pair_answers or {}))
    except Invalid:
        return None


def _tlx(ratings: Mapping[str, Any], weights: Mapping[str, int] | None) -> dict[str, Cell]:
    """The TLX columns of a trial: the six ratings as integers (0..100 in steps of 5), the
    raw and weighted scores."""
    scores: dict[str, Cell] = dict(tlx_scores(ratings, weights))
    for item in TLX_ITEMS:
        scores[f"tlx_{item}"] = int(ratings[item])
    return scores


def sessions_table(conn: sqlite3.Connection, study: str) -> Table:
    """``sessions.csv``: one row per session of the study, in enrolment order."""
    rows: list[dict[str, Cell]] = []
    for r in _cursor(conn).execute(
        "SELECT * FROM sessions WHERE study = ? ORDER BY number", (study,)
    ):
        rows.append(
            {
                "id": r["id"],
                "participant": r["participant"],
                "number": r["number"],
                "row": r["row"],
                "conditions": " ".join(json.loads(r["conditions"])),
                "state": r["state"],
                "scripted": bool(r["scripted"]),
                "created": float(r["created"]),
                "updated": float(r["updated"]),
                "current": r["current"],
            }
        )
    return Table(SESSION_COLUMNS, tuple(rows))


def answers_table(conn: sqlite3.Connection, study: str) -> Table:
    """``answers.csv``: every answer given in the study's sessions, one row an item."""
    rows: list[dict[str, Cell]] = []
    for a in _answers(conn, study):
        value = json.loads(a["value"])
        rows.append(
            {
                "session": a["session"],
                "participant": a["participant"],
                "step": a["step"],
                "questionnaire": a["questionnaire"],
                "trial": a["trial"],
                "item": a["item"],
                "value": value if isinstance(value, str | int | float) else json.dumps(value),
            }
        )
    return Table(ANSWER_COLUMNS, tuple(rows))


def study_toml(study: Mapping[str, Any]) -> str:
    """The study file as TOML (None values left out: TOML has no null)."""
    return tomli_w.dumps(_no_none(dict(study)))


def _no_none(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _no_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_no_none(v) for v in value]
    return value


def write_zip(
    target: IO[bytes], conn: sqlite3.Connection, study: Mapping[str, Any], toml: str | None = None
) -> None:
    """``dataset.zip`` of a study into ``target``: ``trials.csv``, ``sessions.csv``,
    ``answers.csv``, ``trials/{trial}/samples.csv`` and ``summary.json`` for every trial
    with samples, ``study.toml`` (``toml``, else the study as TOML) and ``datapackage.json``.
    """
    name = str(study["name"])
    items = items_of([study, *study_docs(conn, name)])
    trials = trials_table(conn, name, [study])
    sessions = sessions_table(conn, name)
    answers = answers_table(conn, name)
    with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("trials.csv", trials.csv())
        z.writestr("sessions.csv", sessions.csv())
        z.writestr("answers.csv", answers.csv())
        for r in _cursor(conn).execute(
            "SELECT st.trial, t.summary, t.scenario, t.n, t.timing FROM session_trials st "
            "JOIN sessions s ON s.id = st.session JOIN trials t ON t.id = st.trial "
            "WHERE s.study = ? ORDER BY s.number, st.step, st.attempt",
            (name,),
        ):
            summ = trial_summary(conn, r)
            if summ is None:
                continue
            with z.open(f"trials/{r['trial']}/samples.csv", "w") as f:
                _write_samples(f, conn, r["trial"], tables.trial_layout(conn, r["trial"]))
            z.writestr(f"trials/{r['trial']}/summary.json", export.summary_json(summ))
        z.writestr("study.toml", toml if toml is not None else study_toml(study))
        package = datapackage.datapackage(study, trials, sessions, answers, items)
        z.writestr("datapackage.json", json.dumps(package, indent=2) + "\n")


def _write_samples(f: IO[bytes], conn: sqlite3.Connection, trial: str, layout: RowLayout) -> None:
    """A trial's stored rows (of ``layout``) as the samples.csv that ``hrn run`` writes."""
    width = layout.width
    f.write(export.csv_header(layout).encode())
    for count, data in conn.execute(
        "SELECT rows, data FROM samples WHERE trial = ? ORDER BY k0", (trial,)
    ):
        rows = np.frombuffer(data, dtype="<f8").reshape(count, width)
        f.write(export.csv_rows(rows).encode())
