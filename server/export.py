"""What a trial leaves as files: ``samples.csv`` and ``summary.json``.

One writer for the headless run and the server's exports, so the two are byte-for-byte the
same for the same rows. Numbers are written with 12 significant digits: far below a
micrometre for positions, and enough for a replay to reproduce a command to 1e-12 m/s.

This module imports only numpy (and ``server.rows``, which does too), so that
``CsvWriter``'s second process starts fast.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

import numpy as np

from server.rows import FloatArray, RowLayout, layout_of

FORMAT = "%.12g"


def columns(layout: RowLayout | int) -> list[str]:
    """The CSV header of a sample row of ``layout`` (an int n: ``RowLayout(n)``, no
    extras)."""
    return layout_of(layout).columns()


def csv_header(layout: RowLayout | int) -> str:
    return ",".join(columns(layout)) + "\n"


def csv_rows(rows: FloatArray) -> str:
    """Sample rows (k, RowLayout.width) as CSV lines (no header)."""
    if len(rows) == 0:
        return ""
    line = ",".join([FORMAT] * rows.shape[1]) + "\n"
    return "".join([line % tuple(r) for r in rows.tolist()])


def write_samples(
    target: str | Path | IO[str], chunks: Iterable[FloatArray], layout: RowLayout | int
) -> None:
    """Write ``samples.csv`` from chunks of sample rows (k, layout.width)."""
    if isinstance(target, str | Path):
        with Path(target).open("w", encoding="utf-8", newline="") as f:
            write_samples(f, chunks, layout)
        return
    target.write(csv_header(layout))
    for chunk in chunks:
        target.write(csv_rows(chunk))


class CsvWriter:
    """Writes ``samples.csv`` in a second process while the caller goes on simulating.

    Formatting numbers as text costs about as much as simulating them; on a machine with two
    cores the two overlap. Chunks are written in the order they are put. ``close`` waits for
    the file to be complete and raises if the writer failed.
    """

    def __init__(self, path: str | Path, layout: RowLayout | int) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # no fork: the caller may have threads
        recv, self._send = ctx.Pipe(duplex=False)
        self._layout = rl = layout_of(layout)
        self._proc = ctx.Process(target=_write_from_pipe, args=(str(path), rl, recv), daemon=True)
        self._proc.start()
        recv.close()

    def put(self, rows: FloatArray) -> None:
        """Queue sample rows (k, layout.width) for writing."""
        self._layout.check(rows)
        if len(rows):
            self._send.send_bytes(np.ascontiguousarray(rows, dtype=np.float64).tobytes())

    def close(self) -> None:
        self._send.send_bytes(b"")
        self._send.close()
        self._proc.join()
        if self._proc.exitcode != 0:
            raise OSError(f"the CSV writer process failed (exit code {self._proc.exitcode})")


def _write_from_pipe(path: str, layout: RowLayout | int, recv: Any) -> None:
    layout = layout_of(layout)
    cols = layout.width
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(csv_header(layout))
        while True:
            data = recv.recv_bytes()
            if not data:
                break
            f.write(csv_rows(np.frombuffer(data, dtype=np.float64).reshape(-1, cols)))


def cell(value: Any) -> str:
    """A value as a CSV cell (trials.csv, a study's tables, a sweep's results.csv): None
    empty, booleans ``true``/``false``, floats by ``repr`` (they read back exactly), a list
    or table as compact JSON."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple | dict):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def summary_json(summary: dict[str, Any]) -> str:
    return json.dumps(summary, indent=2, sort_keys=False, allow_nan=False) + "\n"


def read_samples(path: str | Path) -> tuple[list[str], FloatArray]:
    """Read a samples.csv back: (header, rows of shape (k, columns))."""
    path = Path(path)
    with path.open(encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        empty = not f.readline().strip()
    if empty:  # a header-only file (a trial with no ticks): no rows, and no numpy warning
        return header, np.empty((0, len(header)))
    rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return header, rows.reshape(-1, len(header))
