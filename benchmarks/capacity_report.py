"""The capacity benchmark's verdicts and tables (``bench_capacity.py``): whether a run holds
issue 14's targets, the medians of runs, the Markdown table, and the reports beside a traced
or profiled server."""

from __future__ import annotations

import asyncio
import pstats
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson

#: Issue 14's targets.
TARGET_P99 = 2e-3
TARGET_SHARE = 0.97
TARGET_ESTOP = 50e-3


# -- one run's measures ----------------------------------------------------------------------


def pct(values: list[float] | np.ndarray, p: float) -> float | None:
    return float(np.percentile(values, p)) if len(values) else None


def lost_frames(ts: np.ndarray, period: float) -> int:
    """Frames missing between those received (``ts`` sorted): a gap of n periods is n - 1."""
    if len(ts) < 2:
        return 0
    gaps = np.rint(np.diff(ts) / period).astype(int) - 1
    return int(gaps[gaps > 0].sum())


async def timings(http: httpx.AsyncClient, ids: list[str]) -> list[dict[str, Any]]:
    views = await asyncio.gather(*(http.get(f"/api/trials/{i}") for i in ids))
    return [v.raise_for_status().json()["timing"] for v in views]


def holds(r: dict[str, Any]) -> bool:
    """Issue 14's targets at this K (``r``: one run's measures or their medians)."""
    return bool(
        r["lateness_p99_worst"] < TARGET_P99
        and r["observer_share_min"] is not None
        and r["observer_share_min"] >= TARGET_SHARE
        and r["participant_missing"] <= 1  # the window's edges may cut one
        and r["estop_http"] < TARGET_ESTOP
        and r["estop_observer"] is not None
        and r["estop_observer"] < TARGET_ESTOP
    )


def medians(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Each measure's median over the runs (None when a run has none)."""
    out: dict[str, Any] = {
        "k": runs[0]["k"],
        "slow_observer": runs[0]["slow_observer"],
        "root": runs[0].get("root", 0),
    }
    for key, value in runs[0].items():
        if key in out or key in ("holds", "repeat") or isinstance(value, bool | str | list | tuple):
            continue
        values = [r[key] for r in runs if r[key] is not None]
        out[key] = statistics.median(values) if values else None
    out["holds"] = holds(out)
    out["runs"] = len(runs)
    out["holds_runs"] = sum(bool(r["holds"]) for r in runs)
    return out


# -- the table -----------------------------------------------------------------------------------


def _ms(v: float | None) -> str:
    if v == float("inf"):
        return "never"  # the status did not arrive before the clients closed
    return "n/a" if v is None else f"{1e3 * v:.2f}"


def _share(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.1f}%"


COLUMNS: list[tuple[str, Callable[[dict[str, Any]], str]]] = [
    (
        "K",
        lambda r: (
            f"{r['k']}{' slow' if r['slow_observer'] else ''}"
            + (f" [{r['root']}]" if r.get("root") else "")
        ),
    ),
    ("late p50", lambda r: _ms(r["lateness_p50"])),
    ("p99 med/worst", lambda r: f"{_ms(r['lateness_p99'])} / {_ms(r['lateness_p99_worst'])}"),
    ("max", lambda r: _ms(r["lateness_max"])),
    ("overruns med/worst", lambda r: f"{r['overruns']:g} / {r['overruns_worst']:g}"),
    ("frame p50/p99", lambda r: f"{_ms(r['frame_latency_p50'])} / {_ms(r['frame_latency_p99'])}"),
    ("trip p50/p99", lambda r: f"{_ms(r['round_trip_p50'])} / {_ms(r['round_trip_p99'])}"),
    ("obs min", lambda r: _share(r["observer_share_min"])),
    ("slow obs", lambda r: _share(r["slow_share"])),
    (
        "srv obs published/skipped",
        lambda r: f"{_share(r['observer_published'])} / {_share(r['observer_skipped'])}",
    ),
    (
        "unpublished late/no tick",
        lambda r: f"{_share(r['unpublished_late'])} / {_share(r['unpublished_idle'])}",
    ),
    (
        "part gaps/missing",
        lambda r: f"{r['participant_lost']:g} / {r.get('participant_missing', '-')}",
    ),
    ("estop http/obs", lambda r: f"{_ms(r['estop_http'])} / {_ms(r['estop_observer'])}"),
    (
        "CPU api/wk/cl/other",
        lambda r: (
            f"{r['cpu_api']:.2f}/{r['cpu_workers']:.2f}/{r['cpu_clients']:.2f}/{r['cpu_other']:.2f}"
        ),
    ),
    ("msgs/s", lambda r: f"{r['frames_per_s'] + r['commands_per_s']:.0f}"),
    ("API us/msg", lambda r: f"{r['api_us_per_message']:.0f}"),
    ("load", lambda r: f"{r['load_start']:.1f}-{r['load_end']:.1f}"),
    ("holds", lambda r: ("yes" if r["holds"] else "no") + f" ({r.get('holds_runs', '-')})"),
]


def table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of ``rows`` (times in ms, CPU in cores)."""
    cells = [[name for name, _ in COLUMNS]] + [[f(r) for _, f in COLUMNS] for r in rows]
    lines = ["| " + " | ".join(row) + " |" for row in cells]
    lines.insert(1, "|" + "---|" * len(COLUMNS))
    return "\n".join(lines)


def trace_report(path: Path, r: dict[str, Any]) -> str:
    """What the server's trace (``traced.py``) saw around each of the participants' gaps
    of run ``r``: the trial's own missed periods, the event loop's lags (with the main
    thread's CPU and run-queue wait over them) and the garbage collections, within the gap
    (from the frame before it to the frame after it); then the window's totals."""
    trace = orjson.loads(path.read_bytes())
    t0, t1 = r["window"]
    lines = [
        f"trace {path.name}: {len(r['participant_gaps_at'])} participant gaps, "
        f"{r.get('participant_skipped')} participant frames skipped on the wire"
    ]

    def near(kind: str, a: float, b: float) -> list[list[Any]]:
        return [e for e in trace[kind] if a - 0.005 <= e[0] <= b + 0.005]

    kinds: dict[str, int] = {}
    for trial, a, b in r["participant_gaps_at"]:
        missed = [e for e in near("missed", a, b) if e[2] == trial]
        for e in missed:
            kinds[e[1]] = kinds.get(e[1], 0) + e[3]
        if not missed:
            kinds["none"] = kinds.get("none", 0) + 1
        lags = near("lag", a, b)
        worst = max(lags, key=lambda e: e[1]) if lags else None
        lines.append(
            f"  {a - t0:7.3f} s +{1e3 * (b - a):5.1f} ms {trial[:8]}: "
            + (", ".join(_miss(e) for e in missed) or "no miss traced")
            + (
                f"; loop lag {1e3 * worst[1]:.1f} ms (cpu {1e3 * worst[2]:.1f}, "
                f"run-queue {1e3 * worst[3]:.1f} ms)"
                if worst
                else ""
            )
            + "".join(f"; gc{e[1]} {1e3 * e[2]:.1f} ms" for e in near("gc", a, b))
        )
        for e in [e for e in trace.get("turns", []) if a - 0.01 <= e[0] <= b + 0.005]:
            lines.append(
                f"      turn ends {1e3 * (e[0] - a):+6.1f} ms: {e[1]:.1f} ms wall, cpu {e[2]:.1f},"
                f" {e[3]} callbacks; " + ", ".join(f"{n} {d:.1f}" for n, d in e[4])
            )
    lines.append(f"  gaps by kind (periods): {kinds}")
    inside = [e for e in trace["lag"] if t0 <= e[0] < t1]
    late = sum(e[3] for e in trace["missed"] if t0 <= e[0] < t1 and e[1] == "late")
    idle = sum(e[3] for e in trace["missed"] if t0 <= e[0] < t1 and e[1] == "idle")
    gcs = [e for e in trace["gc"] if t0 <= e[0] < t1]
    lines.append(
        f"  window: {len(inside)} loop lags > 4 ms (longest "
        f"{1e3 * max((e[1] for e in inside), default=0):.1f} ms; run-queue wait "
        f"{1e3 * sum(e[3] for e in inside):.0f} ms, cpu {1e3 * sum(e[2] for e in inside):.0f} ms "
        f"over them), periods missed late {late}, idle {idle}; {len(gcs)} collections "
        f"(gen2 {sum(1 for e in gcs if e[1] == 2)}, longest "
        f"{1e3 * max((e[2] for e in gcs), default=0):.1f} ms)"
    )
    return "\n".join(lines)


def _miss(e: list[Any]) -> str:
    """One traced miss: its kind and periods, how late the loop was (late), the trial's
    last looks (ms after their frame's deadline, tick, new) and, for idle, how late the
    awaited tick landed against its due time and after the frame's deadline."""
    text = f"{e[1]} {e[3]}"
    if e[1] == "late":
        text += f" (behind {1e3 * e[4]:.1f} ms)"
    if len(e) > 5:
        text += " looks " + " ".join(f"{d:+.1f}/{k}{'*' if new else ''}" for d, k, new in e[5][-4:])
    if len(e) > 6 and e[6] is not None:
        text += f"; next tick {e[6][0]} landed {e[6][1]:.1f} ms after due, seen {e[6][2]:+.1f}"
    return text


def profile_text(prof: Path) -> None:
    """Beside a profile: its top functions by own time and by cumulative time."""
    with prof.with_suffix(".txt").open("w") as out:
        stats = pstats.Stats(str(prof), stream=out)
        stats.sort_stats("tottime").print_stats(40)
        stats.sort_stats("cumulative").print_stats(60)
