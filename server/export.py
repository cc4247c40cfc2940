"""What a trial leaves as files: ``samples.csv`` and ``summary.json``.

One writer for the headless run and the server's exports, so the two are byte-for-byte the
same for the same rows. Numbers are written with 12 significant digits: far below a
micrometre for positions, and enough for a replay to reproduce a command to 1e-12 m/s.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from server.simulation import columns

FloatArray = NDArray[np.float64]

FORMAT = "%.12g"


def csv_header(n: int) -> str:
    return ",".join(columns(n)) + "\n"


def csv_rows(rows: FloatArray) -> str:
    """Rows of shape (k, 8 + 4n) as CSV lines (no header)."""
    if len(rows) == 0:
        return ""
    line = ",".join([FORMAT] * rows.shape[1]) + "\n"
    return "".join([line % tuple(r) for r in rows.tolist()])


def write_samples(target: str | Path | IO[str], chunks: Iterable[FloatArray], n: int) -> None:
    """Write ``samples.csv`` from chunks of rows, each of shape (k, 8 + 4n)."""
    if isinstance(target, str | Path):
        with Path(target).open("w", encoding="utf-8", newline="") as f:
            write_samples(f, chunks, n)
        return
    target.write(csv_header(n))
    for chunk in chunks:
        target.write(csv_rows(chunk))


def summary_json(summary: dict[str, Any]) -> str:
    return json.dumps(summary, indent=2, sort_keys=False, allow_nan=False) + "\n"


def read_samples(path: str | Path) -> tuple[list[str], FloatArray]:
    """Read a samples.csv back: (header, rows of shape (k, columns))."""
    path = Path(path)
    with path.open(encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return header, rows.reshape(-1, len(header))
