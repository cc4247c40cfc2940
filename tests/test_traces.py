"""Trace files (server/traces.py): read only by scenario.load, next to the scenario file,
inlined so that the scenario and its resolved TOML hold the rows."""

from __future__ import annotations

from pathlib import Path

import pytest

from server import scenario, traces
from server.links import LinkSpec, Schedule, seed
from server.problems import Problem
from server.scenario import ScenarioError

SCENARIO = """
[sim]
plant = "kinematic"

[channel]
delay_model = "trace"
trace = "{name}"
"""


def write(folder: Path, csv: str, name: str = "delays.csv") -> Path:
    (folder / name).parent.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(csv)
    path = folder / "s.toml"
    path.write_text(SCENARIO.format(name=name))
    return path


def refused(path: Path, overrides: tuple[str, ...] = ()) -> Problem:
    with pytest.raises(ScenarioError) as exc:
        scenario.load(path, overrides)
    (problem,) = exc.value.problems
    assert problem.field == "channel.trace"
    return problem


def test_a_trace_file_is_inlined_and_replayed(tmp_path: Path) -> None:
    path = write(tmp_path, "t,delay\n0.0,0.2\n1.5,0.35\n\n3,0.1\n")
    s = scenario.load(path)
    assert s.channel.trace == [(0.0, 0.2), (1.5, 0.35), (3.0, 0.1)]
    # The resolved scenario holds the rows: it loads again without the file.
    (tmp_path / "delays.csv").unlink()
    again = scenario.loads(s.resolved().to_toml())
    assert again == s.resolved()
    sch = Schedule(LinkSpec.for_channel(again), 0.01, seed(again, "channel"))
    assert [int(sch.emit(k)[0][0]) for k in (0, 149, 150, 299, 300)] == [20, 20, 35, 35, 10]


def test_per_edge_columns_and_spaces(tmp_path: Path) -> None:
    rows = "".join(f"0, {i}-{i % 6 + 1} ,{0.1 * i:.1f}\n" for i in range(1, 7))
    s = scenario.load(write(tmp_path, " T , Edge , Delay \n" + rows))
    assert s.channel.trace is not None
    assert s.channel.trace[0] == (0.0, "1-2", 0.1)
    assert LinkSpec.for_channel(s).table[5].tolist() == [[0.0, 0.6]]


def test_the_file_is_found_next_to_the_scenario_in_a_subfolder(tmp_path: Path) -> None:
    s = scenario.load(write(tmp_path, "t,delay\n0,0.3\n", name="traces/lab.csv"))
    assert s.channel.trace == [(0.0, 0.3)]


def test_an_override_can_name_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, "t,delay\n0,0.3\n")
    (tmp_path / "other.csv").write_text("t,delay\n0,0.4\n")
    s = scenario.load(path, ["channel.trace=other.csv"])
    assert s.channel.trace == [(0.0, 0.4)]


@pytest.mark.parametrize(
    "name",
    [
        "../delays.csv",
        "/etc/passwd",
        "a/../../b.csv",
        "",
        "C:\\x",
        "..\\delays.csv",
        "a\\..\\..\\b",
    ],
)
def test_the_file_stays_inside_the_scenarios_folder(tmp_path: Path, name: str) -> None:
    folder = tmp_path / "inner"
    folder.mkdir()
    (tmp_path / "delays.csv").write_text("t,delay\n0,0.1\n")
    (folder / "s.toml").write_text(SCENARIO.format(name=name.replace("\\", "\\\\")))
    got = refused(folder / "s.toml")
    assert got.value == name
    assert got.message == (
        "a trace file's name is relative to the scenario file's folder and stays inside it "
        "(no absolute path, no '..')"
    )


def test_a_link_out_of_the_folder_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "inner"
    folder.mkdir()
    (tmp_path / "secret.csv").write_text("t,delay\n0,0.1\n")
    (folder / "link.csv").symlink_to(tmp_path / "secret.csv")
    (folder / "s.toml").write_text(SCENARIO.format(name="link.csv"))
    got = refused(folder / "s.toml")
    assert got.message.startswith("the trace file must lie inside the scenario's folder ")


@pytest.mark.parametrize(
    ("csv", "message"),
    [
        ("", "the trace file is empty: expected a header 't,delay' or 't,edge,delay'"),
        (
            "time,delay\n0,1\n",
            "line 1: the header must be 't,delay' or 't,edge,delay', got 'time,delay'",
        ),
        ("t,delay\n0,0.1\n1\n", "line 3: expected 2 columns (t,delay), got 1"),
        ("t,edge,delay\n0,1-2\n", "line 2: expected 3 columns (t,edge,delay), got 2"),
        ("t,delay\n0,fast\n", "line 2: delay must be a finite number, got 'fast'"),
        ("t,delay\nnan,0.1\n", "line 2: t must be a finite number, got 'nan'"),
        ("t,delay\n0,inf\n", "line 2: delay must be a finite number, got 'inf'"),
    ],
)
def test_a_bad_file_says_where(tmp_path: Path, csv: str, message: str) -> None:
    got = refused(write(tmp_path, csv))
    assert got.value == "delays.csv"
    assert got.message.startswith(message)


def test_a_missing_or_binary_file(tmp_path: Path) -> None:
    path = write(tmp_path, "t,delay\n")
    (tmp_path / "delays.csv").unlink()
    assert refused(path).message.startswith("cannot read the trace file: ")
    (tmp_path / "delays.csv").write_bytes(b"t,delay\n\xff\xfe\n")
    assert refused(path).message.startswith("not a CSV text file: ")


def test_the_files_rows_are_checked_as_inline_rows(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as exc:
        scenario.load(write(tmp_path, "t,delay\n1,0.1\n0.5,0.2\n"))
    assert [p.field for p in exc.value.problems] == ["channel.trace[1]"]
    with pytest.raises(ScenarioError) as exc:
        scenario.load(write(tmp_path, "t,delay\n0,-0.1\n"))
    assert [p.field for p in exc.value.problems] == ["channel.trace[0][1]"]


def test_a_file_has_at_most_max_trace_rows(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(traces, "MAX_TRACE_ROWS", 2)
    path = write(tmp_path, "t,delay\n0,0.1\n1,0.2\n2,0.3\n")
    assert refused(path).message == "more than MAX_TRACE_ROWS = 2 rows (the limit)"
    assert scenario.load(write(tmp_path, "t,delay\n0,0.1\n1,0.2\n")).channel.trace


def test_a_document_without_a_trace_file_is_left_as_it_is(tmp_path: Path) -> None:
    data = {"channel": {"trace": [[0.0, 0.1]]}}
    assert traces.inline_trace(data, tmp_path, "x") is data
    assert traces.inline_trace({"channel": 3}, tmp_path, "x") == {"channel": 3}
    assert traces.inline_trace({}, tmp_path, "x") == {}


def test_the_error_names_the_scenario_file(tmp_path: Path) -> None:
    path = write(tmp_path, "t,delay\n0,x\n")
    with pytest.raises(ScenarioError) as exc:
        scenario.load(path)
    assert exc.value.source == str(path)
    assert str(exc.value).startswith(f"{path}: 1 problem(s)")


def test_a_trace_read_directly_names_a_scenario_by_default(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as exc:
        traces.read_trace("missing.csv", tmp_path)
    assert exc.value.source == "scenario"


def test_a_line_of_blanks_is_skipped_like_an_empty_one(tmp_path: Path) -> None:
    s = scenario.load(write(tmp_path, "t,delay\n0,0.2\n   \n , \n1,0.3\n"))
    assert s.channel.trace == [(0.0, 0.2), (1.0, 0.3)]
