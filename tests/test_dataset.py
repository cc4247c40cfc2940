"""A study's dataset: trials.csv, sessions.csv, answers.csv, datapackage.json, dataset.zip,
from a database of real (headless) trials tied to sessions by the session tables."""

from __future__ import annotations

import csv
import io
import json
import tomllib
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from server import dataset, export
from server.questionnaires import TLX_ITEMS, TLX_PAIRS
from tests.studydb import DOC, TLX, StudyDb, full_session


@pytest.fixture
def db(tmp_path: Path) -> Iterator[StudyDb]:
    d = StudyDb(tmp_path / "hrn.db")
    yield d
    d.close()


def rows_of(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def trials_csv(db: StudyDb, study: str = "demo") -> str:
    with db.connect() as c:
        return dataset.trials_table(c, study).csv()


def test_columns_come_in_the_contracts_order() -> None:
    """Ids, then the measures in summary.json's order (lists and tables flattened), then the
    TLX scores, then the study's own items."""
    metrics = {
        "samples": 3,
        "duration": 0.03,
        "arrival_time": None,
        "path_length": [1.0, 2.0],
        "passivity_excess": 1e-5,
        "contacts": {"robot_events": [0, 1], "wall_time": 0.5, "total_events": 1},
        "s0": 0.2,
    }
    assert list(dataset.flatten(metrics)) == [
        ("samples", 3),
        ("duration", 0.03),
        ("arrival_time", None),
        ("path_length_1", 1.0),
        ("path_length_2", 2.0),
        ("passivity_excess", 1e-5),
        ("contacts_robot_events_1", 0),
        ("contacts_robot_events_2", 1),
        ("contacts_wall_time", 0.5),
        ("contacts_total_events", 1),
        ("s0", 0.2),
    ]
    # Contacts unknown (a trial cut by a crash): no column of its own.
    assert list(dataset.flatten({"contacts": None, "s0": 1.0})) == [("s0", 1.0)]


def test_cells_are_empty_for_missing_true_false_for_booleans_and_floats_exact() -> None:
    assert [dataset.cell(v) for v in (None, True, False, 3, "a,b", 0.1 + 0.2)] == [
        "",
        "true",
        "false",
        "3",
        "a,b",
        "0.30000000000000004",
    ]
    t = dataset.Table(("a", "b"), ({"a": 1}, {"b": "x,y"}))
    assert t.csv() == 'a,b\n1,\n,"x,y"\n'


def test_trials_csv_has_a_row_per_trial_with_its_measures_and_answers(db: StudyDb) -> None:
    s1, made1 = full_session(db, "p01", ["slow", "quick"], {"slow": 0.5, "quick": 2.0})
    s2, made2 = full_session(
        db, "p02", ["quick", "slow"], {"slow": 0.6, "quick": 2.5}, row=1, sure=6
    )
    text = trials_csv(db)
    header = text.splitlines()[0].split(",")
    n = made1["slow"].n
    assert header[:11] == list(dataset.ID_COLUMNS)
    assert header[11:20] == [
        "samples",
        "duration",
        "arrival_time",
        "z_arrival_time",
        "final_max_error",
        "final_z_error",
        "input_integral",
        "input_variation",
        "input_reversals",
    ]
    assert header.index("path_length_1") == header.index("input_reversals") + 1
    assert f"path_length_{n}" in header and f"path_length_{n + 1}" not in header
    assert header.index("contacts_total_events") < header.index("s0")
    assert header[-12:-4] == [*(f"tlx_{i}" for i in TLX_ITEMS), "tlx_raw", "sure"]
    assert header[-4:] == ["degraded", "lateness_p99", "overruns", "stale_share"]  # appended
    rows = rows_of(text)
    # Ordered by session number, then step: practice first, then the order of the session.
    assert [(r["session"], r["condition"], r["position"], r["practice"]) for r in rows] == [
        (s1, "slow", "", "true"),
        (s1, "slow", "1", "false"),
        (s1, "quick", "2", "false"),
        (s2, "slow", "", "true"),
        (s2, "quick", "1", "false"),
        (s2, "slow", "2", "false"),
    ]
    by_trial = {r["trial"]: r for r in rows}
    for made in (*made1.values(), *made2.values()):
        r = by_trial[made.id]
        m = made.summary["metrics"]
        assert r["state"] == "finished" and r["attempt"] == "1" and r["repeat_of"] == ""
        assert r["scripted"] == "false"
        assert r["repetition"] == ("" if r["practice"] == "true" else "1")
        assert r["participant"] == ("p01" if r["session"] == s1 else "p02")
        # Every measure reads back exactly as summary.json has it.
        for key in (
            "final_max_error",
            "input_integral",
            "input_variation",
            "passivity_excess",
            "s0",
            "duration",
        ):
            assert float(r[key]) == m[key], key
        assert int(r["samples"]) == m["samples"] == 50
        assert int(r["input_reversals"]) == m["input_reversals"]
        assert [float(r[f"path_length_{i + 1}"]) for i in range(n)] == m["path_length"]
        assert r["arrival_time"] == ("" if m["arrival_time"] is None else repr(m["arrival_time"]))
        assert int(r["contacts_total_events"]) == m["contacts"]["total_events"]
        assert [int(r[f"tlx_{i}"]) for i in TLX_ITEMS] == [TLX[i] for i in TLX_ITEMS]
        assert float(r["tlx_raw"]) == sum(TLX.values()) / 6
    assert [r["sure"] for r in rows] == ["1", "4", "4", "1", "6", "6"]
    # The operator's gain differs per condition: the rows are the trials they say they are.
    assert (
        by_trial[made1["quick"].id]["input_integral"]
        != by_trial[made1["slow"].id]["input_integral"]
    )


def test_repeats_interrupted_and_unstarted_trials_have_rows(db: StudyDb) -> None:
    """An interrupted trial's measures are measured from its stored samples; its repeat is
    attempt 2 naming it; a trial never started has empty measures."""
    sid = db.session("p01", ["slow", "quick"], state="active", scripted=True)
    db.step(sid, 0, "trial", {"condition": "slow", "position": 1, "repetition": 1})
    cut = db.trial(sid, 0, "slow", state="interrupted")
    again = db.trial(sid, 0, "slow", attempt=2, repeat_of=cut.id)
    db.step(
        sid, 1, "trial", {"condition": "quick", "position": 2, "repetition": 1}, state="current"
    )
    waiting = db.trial(sid, 1, "quick", state="created")
    rows = rows_of(trials_csv(db))
    assert [(r["trial"], r["state"], r["attempt"], r["repeat_of"]) for r in rows] == [
        (cut.id, "interrupted", "1", ""),
        (again.id, "finished", "2", cut.id),
        (waiting.id, "created", "1", ""),
    ]
    assert all(r["scripted"] == "true" for r in rows)
    # Measured now from the samples: the same numbers as the run that made them.
    for key in ("final_max_error", "input_integral", "input_variation", "s0", "samples"):
        assert float(rows[0][key]) == cut.summary["metrics"][key]
    assert rows[0]["contacts_total_events"] == ""  # unknown after a crash
    assert rows[2]["samples"] == rows[2]["input_integral"] == rows[2]["tlx_raw"] == ""


def test_only_the_studys_own_sessions_count(db: StudyDb) -> None:
    full_session(db, "p01", ["slow", "quick"], {"slow": 0.5, "quick": 2.0})
    other = {**DOC, "name": "other"}
    sid = db.session("p09", ["slow"], doc=other)
    db.step(sid, 0, "trial", {"condition": "slow", "position": 1, "repetition": 1})
    db.trial(sid, 0, "slow")
    assert len(rows_of(trials_csv(db))) == 3
    assert len(rows_of(trials_csv(db, "other"))) == 1
    with db.connect() as c:
        empty = dataset.trials_table(c, "nobody", [DOC])
    assert empty.rows == () and "sure" in empty.columns and "samples" in empty.columns


def test_weighted_tlx_uses_the_sessions_pairwise_comparisons(db: StudyDb) -> None:
    doc = {**DOC, "questionnaires": [{**DOC["questionnaires"][0], "weighted": True}]}
    sid = db.session("p01", ["slow"], doc=doc)
    db.step(sid, 0, "trial", {"condition": "slow", "position": 1, "repetition": 1})
    made = db.trial(sid, 0, "slow")
    db.step(sid, 1, "questionnaire", {"questionnaire": "q0", "for_step": 0})
    db.answer(sid, 1, made.id, {**TLX, "sure": 3})
    # mental wins every comparison it is in (5), then physical (4), ... frustration 0.
    pairs = {p: p.split("-")[0] for p in TLX_PAIRS}
    db.step(sid, 2, "questionnaire", {"questionnaire": "tlx-weights"})
    db.answer(sid, 2, None, pairs, questionnaire="tlx-weights")
    with db.connect() as c:
        table = dataset.trials_table(c, "demo")
    assert "tlx_weighted" in table.columns
    weights = dict(zip(TLX_ITEMS, (5, 4, 3, 2, 1, 0), strict=True))
    (row,) = rows_of(table.csv())
    assert float(row["tlx_weighted"]) == pytest.approx(
        sum(weights[i] * TLX[i] for i in TLX_ITEMS) / 15, rel=1e-15
    )


def test_sessions_and_answers_tables(db: StudyDb) -> None:
    s1, made = full_session(db, "p01", ["slow", "quick"], {"slow": 0.5, "quick": 2.0})
    s2 = db.session("p02", ["quick", "slow"], row=1, state="declined")
    with db.connect() as c:
        sessions = rows_of(dataset.sessions_table(c, "demo").csv())
        answers = rows_of(dataset.answers_table(c, "demo").csv())
    assert [
        (r["id"], r["participant"], r["number"], r["row"], r["conditions"], r["state"],
         r["scripted"], r["current"])
        for r in sessions
    ] == [
        (s1, "p01", "1", "0", "slow quick", "finished", "false", "0"),
        (s2, "p02", "2", "1", "quick slow", "declined", "false", "0"),
    ]  # fmt: skip
    assert float(sessions[0]["updated"]) - float(sessions[0]["created"]) == 1.5
    assert len(answers) == 3 * 7
    first = answers[0]
    assert (
        first["session"],
        first["participant"],
        first["step"],
        first["questionnaire"],
        first["trial"],
        first["item"],
        first["value"],
    ) == (s1, "p01", "3", "q0", made["practice"].id, "mental", "40")
    assert {a["item"] for a in answers} == {*TLX_ITEMS, "sure"}


def test_datapackage_describes_every_column_with_its_unit(db: StudyDb) -> None:
    full_session(db, "p01", ["slow", "quick"], {"slow": 0.5, "quick": 2.0})
    with db.connect() as c:
        t, s, a = (
            dataset.trials_table(c, "demo"),
            dataset.sessions_table(c, "demo"),
            dataset.answers_table(c, "demo"),
        )
    pkg = dataset.datapackage.datapackage(DOC, t, s, a, dataset.items_of([DOC]))
    assert pkg["profile"] == "tabular-data-package" and pkg["name"] == "demo"
    res = {r["name"]: r for r in pkg["resources"]}
    assert [res[k]["path"] for k in ("trials", "sessions", "answers")] == [
        "trials.csv",
        "sessions.csv",
        "answers.csv",
    ]
    for r, table in ((res["trials"], t), (res["sessions"], s), (res["answers"], a)):
        fields = r["schema"]["fields"]
        assert [f["name"] for f in fields] == list(table.columns)
        assert all(
            f["type"] in ("string", "integer", "number", "boolean") and f["description"]
            for f in fields
        )
    f = {x["name"]: x for x in res["trials"]["schema"]["fields"]}
    units = {k: v.get("unit") for k, v in f.items()}
    assert units["arrival_time"] == units["duration"] == units["contacts_wall_time"] == "s"
    assert units["final_max_error"] == units["input_integral"] == units["path_length_1"] == "m"
    assert units["input_variation"] == "m/s" and units["passivity_excess"] == "m^2"
    assert units["tlx_mental"] is None and units["samples"] is None
    assert f["practice"]["type"] == "boolean" and f["practice"]["trueValues"] == ["true"]
    assert f["input_reversals"]["type"] == f["samples"]["type"] == "integer"
    assert f["contacts_robot_events_1"]["type"] == "integer"
    assert f["contacts_total_events"]["type"] == f["contacts_wall_events"]["type"] == "integer"
    assert units["contacts_robot_time_1"] == "s" and f["contacts_robot_time_1"]["type"] == "number"
    assert f["s0"]["unit"] == "m^2" and f["tlx_raw"].get("unit") is None
    head = {k: v for k, v in res["trials"].items() if k != "schema"}
    assert head == {
        "name": "trials",
        "path": "trials.csv",
        "profile": "tabular-data-resource",
        "format": "csv",
        "mediatype": "text/csv",
        "encoding": "utf-8",
        "description": "one row per trial, practice and repeats included",
    }
    assert res["trials"]["schema"]["missingValues"] == [""]
    assert (pkg["title"], pkg["description"]) == ("Demo study", "two gains")
    assert dataset.datapackage.datapackage({"name": "My Study!"}, t, s, a, None)["name"] == (
        "my-study-"
    )
    s_fields = {x["name"]: x for x in res["sessions"]["schema"]["fields"]}
    assert s_fields["created"]["unit"] == "s" and s_fields["row"]["type"] == "integer"
    a_fields = {x["name"]: x for x in res["answers"]["schema"]["fields"]}
    assert a_fields["value"]["type"] == "string" and a_fields["step"]["type"] == "integer"
    assert f["tlx_mental"]["type"] == "integer" and f["tlx_raw"]["type"] == "number"
    assert "poor" in f["tlx_performance"]["description"]
    assert f["sure"] == {"name": "sure", "type": "integer", "description": "How sure were you?"}
    # Every cell of every column reads as its declared type.
    for r, table in ((res["trials"], t), (res["sessions"], s)):
        for fd in r["schema"]["fields"]:
            for row in rows_of(table.csv()):
                v = row[fd["name"]]
                if v == "":
                    continue
                if fd["type"] == "integer":
                    int(v)
                elif fd["type"] == "number":
                    float(v)
                elif fd["type"] == "boolean":
                    assert v in ("true", "false")


def test_dataset_zip_holds_the_tables_every_trials_files_and_the_study(db: StudyDb) -> None:
    # p00's session comes first and made a trial that never started, then one cut by a crash.
    sid = db.session("p00", ["quick", "slow"], row=1, state="active")
    db.step(sid, 0, "trial", {"condition": "quick", "position": 1, "repetition": 1})
    unstarted = db.trial(sid, 0, "quick", state="created")
    db.step(sid, 1, "trial", {"condition": "slow", "position": 2, "repetition": 1})
    cut = db.trial(sid, 1, "slow", state="interrupted", participant="p00")
    _, made = full_session(db, "p01", ["slow", "quick"], {"slow": 0.5, "quick": 2.0})
    buf = io.BytesIO()
    with db.connect() as c:
        dataset.write_zip(buf, c, DOC)
        tables = {
            "trials.csv": dataset.trials_table(c, "demo", [DOC]).csv(),
            "sessions.csv": dataset.sessions_table(c, "demo").csv(),
            "answers.csv": dataset.answers_table(c, "demo").csv(),
        }
    z = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    names = set(z.namelist())
    for m in (*made.values(), cut):
        assert f"trials/{m.id}/samples.csv" in names
        samples = z.read(f"trials/{m.id}/samples.csv").decode()
        assert samples == export.csv_header(m.n) + export.csv_rows(m.rows)
    for m in made.values():
        assert json.loads(z.read(f"trials/{m.id}/summary.json")) == m.summary
    # The interrupted trial's summary is measured from its samples: contacts unknown.
    measured = json.loads(z.read(f"trials/{cut.id}/summary.json"))
    assert measured["ticks"] == cut.summary["ticks"] == 50 and measured["timing"] is None
    assert measured["metrics"] == {**cut.summary["metrics"], "contacts": None}
    assert not any(unstarted.id in n for n in names)
    assert len(names) == 5 + 2 * (len(made) + 1)
    for name, text in tables.items():
        assert z.read(name).decode() == text, name
    assert len(tables["sessions.csv"].splitlines()) == 3
    assert tomllib.loads(z.read("study.toml").decode())["conditions"][1]["name"] == "quick"
    text = z.read("datapackage.json").decode()
    pkg = json.loads(text)
    assert text == json.dumps(pkg, indent=2) + "\n"
    assert [r["path"] for r in pkg["resources"]] == ["trials.csv", "sessions.csv", "answers.csv"]
    fields = {f["name"]: f for f in pkg["resources"][0]["schema"]["fields"]}
    assert fields["sure"]["description"] == "How sure were you?"
    # A study no one is enrolled in yet: its columns, and the study file given.
    empty = io.BytesIO()
    with db.connect() as c:
        dataset.write_zip(empty, c, {**DOC, "name": "later"}, toml="# as written\n")
    z = zipfile.ZipFile(io.BytesIO(empty.getvalue()))
    assert (
        z.read("trials.csv")
        .decode()
        .splitlines()[0]
        .endswith(",tlx_raw,sure," + ",".join(dataset.TIMING_COLUMNS))
    )
    assert z.read("study.toml") == b"# as written\n"


def test_a_study_without_the_tlx_has_no_tlx_columns(db: StudyDb) -> None:
    doc = {**DOC, "questionnaires": [{**DOC["questionnaires"][0], "nasa_tlx": False}]}
    sid = db.session("p01", ["slow"], doc=doc)
    db.step(sid, 0, "trial", {"condition": "slow", "position": 1, "repetition": 1})
    made = db.trial(sid, 0, "slow")
    db.answer(sid, 1, made.id, {"sure": 2})
    with db.connect() as c:
        table = dataset.trials_table(c, "demo")
    assert not any(col.startswith("tlx_") for col in table.columns)
    assert table.columns[-5:] == ("sure", *dataset.TIMING_COLUMNS)
    assert table.rows[0]["sure"] == 2


def test_each_kind_of_column_has_its_descriptor() -> None:
    items = dataset.items_of(
        [{**DOC, "questionnaires": [{**DOC["questionnaires"][0], "items": [
            {"kind": "likert", "name": "sure", "label": "How sure?", "points": 5},
            {"kind": "text", "name": "note", "label": ""}]}]}]
    )  # fmt: skip
    field = dataset.datapackage.field
    assert field("note", items) == {"name": "note", "type": "string", "description": "note"}
    assert field("sure", items)["type"] == "integer"
    assert field("tlx_mental")["description"] == (
        "NASA-TLX mental: 0 to 100 in steps of 5 (0 low, 100 high)"
    )
    assert field("tlx_performance")["description"].endswith("(0 good, 100 poor)")
    assert field("tlx_raw")["type"] == "number" and field("tlx_x")["type"] == "number"
    assert field("something_new") == {
        "name": "something_new", "type": "number", "description": "a measure of summary.json"
    }  # fmt: skip
    flag = field("practice")
    assert (flag["trueValues"], flag["falseValues"]) == (["true"], ["false"])
    assert "unit" not in flag
    empty = dataset.Table((), ())
    pkg = dataset.datapackage.datapackage({}, empty, empty, empty, None)
    assert (pkg["name"], pkg["title"], pkg["description"]) == ("study", "study", "")
    assert [r["description"] for r in pkg["resources"]] == [
        "one row per trial, practice and repeats included",
        "one row per session (participant)",
        "every questionnaire answer, one row per item",
    ]


def test_trials_csv_ends_with_how_each_trial_kept_time(db: StudyDb) -> None:
    """degraded (0/1), lateness_p99, overruns, stale_share from the stored timing; a timing
    of an older database is judged by what it has; no timing: empty cells."""
    kept = {"ticks": 50, "overruns": 0, "resyncs": 0, "lateness_p99": 1.5e-4}
    sid = db.session("p01", ["slow", "quick"])
    trials = []
    timings: list[dict[str, object] | None] = [
        {**kept, "stale_share": 0.0, "degraded": []},
        {**kept, "lateness_p99": 4.3e-3, "stale_share": 0.02, "degraded": ["recorded"]},
        {**kept, "overruns": 5},  # an older database's: no stale share, no reasons
        None,
    ]
    for step, timing in enumerate(timings):
        db.step(sid, step, "trial", {"condition": "slow", "position": step + 1})
        trials.append(db.trial(sid, step, "slow", timing=timing).id)
    text = trials_csv(db)
    assert text.splitlines()[0].split(",")[-4:] == list(dataset.TIMING_COLUMNS)
    by_trial = {r["trial"]: r for r in rows_of(text)}
    got = [tuple(by_trial[t][c] for c in dataset.TIMING_COLUMNS) for t in trials]
    assert got == [
        ("0", "0.00015", "0", "0.0"),
        ("1", "0.0043", "0", "0.02"),
        ("1", "0.00015", "5", ""),  # 5 of 50 ticks overran: over DEGRADED_OVERRUN_SHARE
        ("", "", "", ""),
    ]
    with db.connect() as c:
        pkg = dataset.datapackage.datapackage(
            DOC,
            dataset.trials_table(c, "demo"),
            dataset.sessions_table(c, "demo"),
            dataset.answers_table(c, "demo"),
            dataset.items_of([DOC]),
        )
    fields = {f["name"]: f for f in pkg["resources"][0]["schema"]["fields"]}
    assert [fields[c]["type"] for c in dataset.TIMING_COLUMNS] == [
        "integer",
        "number",
        "integer",
        "number",
    ]
    assert fields["lateness_p99"]["unit"] == "s" and "degraded" in fields["degraded"]["description"]


def test_no_item_of_a_study_can_take_a_timing_column() -> None:
    from server.study import RESERVED_NAMES

    assert set(dataset.TIMING_COLUMNS) <= set(RESERVED_NAMES)


def test_the_columns_of_trials_of_different_sizes_come_longest_first() -> None:
    assert dataset._union([["b"], ["a", "c"], []]) == ["a", "c", "b"]


def test_trials_csv_has_the_operator_analysis_after_the_measures(db: StudyDb) -> None:
    """identify.STUDY_COLUMNS follow the measures; a trial long enough is analysed (its
    operator's gain recovered), a short one has empty cells."""
    from server import identify

    sid = db.session("p01", ["slow", "quick"])
    db.step(sid, 0, "trial", {"condition": "slow", "position": 1, "repetition": 1})
    db.step(sid, 1, "trial", {"condition": "quick", "position": 2, "repetition": 1})
    long = db.trial(sid, 0, "slow", gain=2.0, duration=8.0)
    short = db.trial(sid, 1, "quick", gain=2.0)
    text = trials_csv(db)
    header = text.splitlines()[0].split(",")
    at = header.index("s0") + 1
    assert header[at : at + len(identify.STUDY_COLUMNS)] == list(identify.STUDY_COLUMNS)
    by_trial = {r["trial"]: r for r in rows_of(text)}
    analysed = by_trial[long.id]
    assert float(analysed["op_gain"]) == pytest.approx(2.0, rel=0.02)
    assert float(analysed["op_delay"]) == 0.0 and float(analysed["op_vaf"]) > 99
    assert float(analysed["time_domain_index"]) == pytest.approx(2.0, rel=0.02)
    assert float(analysed["min_supply"]) == 0.0
    assert [by_trial[short.id][c] for c in identify.STUDY_COLUMNS] == [""] * 9
