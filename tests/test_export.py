"""What a trial leaves as files: the samples.csv layout and number format, the CSV writer
process, summary.json."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from server import export


def test_columns_are_the_documented_layout() -> None:
    """t, z, u_h, q_1..q_n, xi_1..xi_n (x then y each, ids 1-based), S_rob, S_ch, W."""
    assert export.columns(2) == [
        "t",
        "z_x",
        "z_y",
        "uh_x",
        "uh_y",
        "q1_x",
        "q1_y",
        "q2_x",
        "q2_y",
        "xi1_x",
        "xi1_y",
        "xi2_x",
        "xi2_y",
        "S_rob",
        "S_ch",
        "W",
    ]
    for n in (1, 6, 11):
        cols = export.columns(n)
        assert len(cols) == 8 + 4 * n and len(set(cols)) == len(cols)
        assert cols[5 + 2 * (n - 1)] == f"q{n}_x" and cols[5 + 2 * n] == "xi1_x"
    assert export.csv_header(1) == "t,z_x,z_y,uh_x,uh_y,q1_x,q1_y,xi1_x,xi1_y,S_rob,S_ch,W\n"


def test_numbers_have_twelve_significant_digits() -> None:
    rows = np.array([[1 / 3, -2 / 3, 1e-13, 123456789.123456, 0.0, -0.0, 2.0, 1e20, 0.1] + [0] * 3])
    line = export.csv_rows(rows)
    assert line == ("0.333333333333,-0.666666666667,1e-13,123456789.123,0,-0,2,1e+20,0.1,0,0,0\n")
    assert export.csv_rows(np.zeros((0, 12))) == ""
    two = export.csv_rows(np.arange(24.0).reshape(2, 12))
    assert two.count("\n") == 2 and two.splitlines()[1].split(",")[0] == "12"


def chunks(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    return [rng.standard_normal((k, 8 + 4 * n)) for k in (3, 0, 1, 7)]


def test_write_samples_to_a_path_and_a_stream_are_the_same(tmp_path: Path) -> None:
    n = 3
    path = tmp_path / "samples.csv"
    export.write_samples(path, chunks(n), n)
    stream = io.StringIO()
    export.write_samples(stream, chunks(n), n)
    text = path.read_text()
    assert text == stream.getvalue()
    lines = text.splitlines()
    assert lines[0] == ",".join(export.columns(n)) and len(lines) == 1 + 11
    header, rows = export.read_samples(path)
    assert header == export.columns(n)
    np.testing.assert_allclose(rows, np.concatenate(chunks(n)), rtol=1e-11, atol=0)


def test_read_samples_of_one_row(tmp_path: Path) -> None:
    path = tmp_path / "one.csv"
    export.write_samples(path, [np.ones((1, 12))], 1)
    header, rows = export.read_samples(path)
    assert rows.shape == (1, 12) and len(header) == 12


def test_the_writer_process_writes_the_same_bytes(tmp_path: Path) -> None:
    n = 2
    writer = export.CsvWriter(tmp_path / "bg.csv", n)
    for chunk in chunks(n):
        writer.put(chunk)
    with pytest.raises(ValueError, match=r"expected shape \(k, 16\) .*got \(2, 15\)"):
        writer.put(np.zeros((2, 15)))
    with pytest.raises(ValueError, match="expected shape"):
        writer.put(np.zeros(16))
    writer.put(np.arange(32).reshape(2, 16))  # integers and float32 are numbers too
    writer.put(np.full((1, 16), 0.5, dtype=np.float32))
    writer.close()
    more = [np.arange(32.0).reshape(2, 16), np.full((1, 16), 0.5)]
    export.write_samples(tmp_path / "fg.csv", [*chunks(n), *more], n)
    assert (tmp_path / "bg.csv").read_bytes() == (tmp_path / "fg.csv").read_bytes()


def test_the_writers_loop_in_this_process(tmp_path: Path) -> None:
    """What the writer's process runs, run here (so mutation testing sees it run): chunks
    until an empty message, each as CSV lines under the header."""
    import multiprocessing

    n = 1
    recv, send = multiprocessing.Pipe(duplex=False)
    data = chunks(n)
    for chunk in data:
        if len(chunk):
            send.send_bytes(chunk.tobytes())
    send.send_bytes(b"")
    export._write_from_pipe(str(tmp_path / "loop.csv"), n, recv)
    export.write_samples(tmp_path / "ref.csv", data, n)
    assert (tmp_path / "loop.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()


def test_the_writer_says_when_its_process_failed(tmp_path: Path) -> None:
    writer = export.CsvWriter(tmp_path / "missing" / "dir" / "x.csv", 1)
    writer.put(np.ones((1, 12)))
    with pytest.raises(OSError, match="CSV writer process failed"):
        writer.close()


def test_summary_json_is_indented_ordered_and_strict() -> None:
    text = export.summary_json({"b": 1, "a": [1.5, None]})
    assert text == '{\n  "b": 1,\n  "a": [\n    1.5,\n    null\n  ]\n}\n'
    assert json.loads(text) == {"b": 1, "a": [1.5, None]}
    with pytest.raises(ValueError):
        export.summary_json({"x": math.nan})


def test_read_samples_of_a_header_only_file_is_no_rows(tmp_path: Path) -> None:
    # A trial stopped before its first tick leaves a header and no rows: read back as
    # (0, columns), with no numpy warning (warnings are errors here).
    path = tmp_path / "empty.csv"
    export.write_samples(path, [], 1)
    header, rows = export.read_samples(path)
    assert header == export.columns(1) and rows.shape == (0, 12)


def test_the_writer_process_writes_the_columns_of_its_layout(tmp_path: Path) -> None:
    from server.rows import RowLayout

    rl = RowLayout(2, ("D", "zshown"))
    rows = np.random.default_rng(2).normal(size=(5, rl.width))
    writer = export.CsvWriter(tmp_path / "x.csv", rl)
    writer.put(rows)
    with pytest.raises(ValueError, match=r"\(k, 19\) for 2 robots with D, zshown"):
        writer.put(np.zeros((1, 16)))
    writer.close()
    header, back = export.read_samples(tmp_path / "x.csv")
    assert header == rl.columns() and RowLayout.of_columns(header) == rl
    np.testing.assert_allclose(back, rows, rtol=1e-11)
