"""A sweep's cache and its results table: finished runs in, ``results.csv`` out.

What flows through here: each finished run's summary (``headless.summarize``'s structure),
stored as ``DIR/cache/<hash>.json`` the moment it arrives, and read back, in run order, into
``DIR/results.csv``. A run's hash covers everything that decides its numbers (the resolved
scenario, its operator table among it, and the duration), so a rerun, or a bigger sweep over
the same folder, computes only what no file holds yet.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from server.batchkernel import KERNELS
from server.export import cell
from server.scenario import Scenario

#: Bumped when a cached result would no longer be what a run gives (a changed measure).
CACHE_VERSION = 1
#: Hex digits of sha256 kept as a run's hash.
HASH_CHARS = 20
#: The columns of results.csv before the swept keys, and after the measures.
HEAD_COLUMNS = ("run", "hash")
TAIL_COLUMNS = ("path", "reason")
#: The batch tick's kernel that a hash leaves unnamed: the reference, so that the caches
#: filled before kernels existed keep their hashes.
DEFAULT_KERNEL = "numpy"


def run_hash(scenario: Scenario, kernel: str = DEFAULT_KERNEL) -> str:
    """The cache key of a run: sha256 of the canonical JSON of the resolved scenario, its
    duration and CACHE_VERSION (and ``kernel`` unless it is DEFAULT_KERNEL), first
    HASH_CHARS hex digits. The kernel is in it because the compiled one agrees with numpy
    to 1e-12, not bit for bit: a cache must give back only what its own kernel computes."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {', '.join(KERNELS)}, got {kernel!r}")
    doc: dict[str, Any] = {
        "cache_version": CACHE_VERSION,
        "duration": scenario.sim.duration,
        "scenario": scenario.resolved().model_dump(mode="json"),
    }
    if kernel != DEFAULT_KERNEL:
        doc["kernel"] = kernel
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:HASH_CHARS]


def entry(hash_: str, summary: dict[str, Any], path: str, reason: str | None) -> dict[str, Any]:
    """What a cache file holds for one finished run."""
    return {
        "cache_version": CACHE_VERSION,
        "hash": hash_,
        "path": path,
        "reason": reason,
        "summary": summary,
    }


def cache_path(cache: Path, hash_: str) -> Path:
    return cache / f"{hash_}.json"


def store(cache: Path, item: Mapping[str, Any]) -> None:
    """Write one entry atomically: a temporary file in the same folder, then a rename, so a
    kill leaves either the whole file or none (and a stray ``.tmp`` that no read takes)."""
    cache.mkdir(parents=True, exist_ok=True)
    write_atomic(cache_path(cache, str(item["hash"])), json.dumps(item) + "\n")


def write_atomic(path: Path, text: str) -> None:
    """``path`` holds ``text`` whole, or keeps what it held: write beside it, fsync, rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load(cache: Path, hash_: str) -> dict[str, Any] | None:
    """The entry of ``hash_``; None when there is none, or one that is not a whole entry of
    this CACHE_VERSION for this hash (it is then computed again and replaced)."""
    try:
        item = json.loads(cache_path(cache, hash_).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (
        not isinstance(item, dict)
        or item.get("cache_version") != CACHE_VERSION
        or item.get("hash") != hash_
        or not isinstance(item.get("summary"), dict)
        or not isinstance(item["summary"].get("metrics"), dict)
    ):
        return None
    return item


def flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    """A measure as columns: a scalar as ``name``, a list as ``name_1..name_n``, a dict as
    ``name.key``, nested alike."""
    if isinstance(value, dict):
        for key, item in value.items():
            flatten(f"{prefix}.{key}", item, out)
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value, 1):
            flatten(f"{prefix}_{i}", item, out)
    else:
        out[prefix] = value


def results_csv(
    keys: Sequence[str], rows: Iterable[tuple[int, Mapping[str, Any], Mapping[str, Any]]]
) -> str:
    """results.csv's text: one row per ``(index, values, cache entry)``, in the order given;
    columns ``run``, ``hash``, the swept ``keys``, every measure (in the order they first
    appear), ``path``, ``reason``. A run without some measure's column has it empty."""
    table: list[dict[str, Any]] = []
    measures: dict[str, None] = {}
    for index, values, item in rows:
        flat: dict[str, Any] = {}
        for name, value in item["summary"]["metrics"].items():
            flatten(name, value, flat)
        measures |= dict.fromkeys(flat)
        table.append(
            {
                "run": index,
                "hash": item["hash"],
                **{f"key:{k}": values[k] for k in keys},
                **{f"measure:{m}": v for m, v in flat.items()},
                "path": item["path"],
                "reason": item["reason"],
            }
        )
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([*HEAD_COLUMNS, *keys, *measures, *TAIL_COLUMNS])
    for row in table:
        writer.writerow(
            [
                cell(row["run"]),
                cell(row["hash"]),
                *(cell(row[f"key:{k}"]) for k in keys),
                *(cell(row.get(f"measure:{m}")) for m in measures),
                cell(row["path"]),
                cell(row["reason"]),
            ]
        )
    return out.getvalue()
