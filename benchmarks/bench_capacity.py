"""Capacity benchmark (issue 14), run by hand: ``.venv/bin/python benchmarks/bench_capacity.py``.

For each K of ``--k`` (default 1, 5, 10, 20, 40) and each of ``--repeat`` runs, it starts a
fresh ``python -m server serve`` on a free loopback port (tmp database; ``--workers`` and
``--max-trials`` passed through), creates K trials of the shipped ``paper-delay`` scenario
(pymunk plant, dt = 10 ms), and connects to each one scripted participant (a command every
1/60 s, as the page sends a held input) and ``--observers`` observers (default 5). The K * 6
sockets live in ``--procs`` client processes on this machine (asyncio, with websockets'
sans-I/O protocol by default, ``--client lean``, or its asyncio client, ``--client
websockets``): the participants in one, the observers spread over the others, so that
decoding the observers' frames does not delay the participants' round trips. Once every
socket has its ``hello`` the trials are started; after ``--warmup`` s the measured window of
``--seconds`` begins. At its end each trial's ``timing`` is read (``GET /api/trials/{id}``),
and, while the load goes on, trial 0 gets an emergency stop.

Per K it reports (medians over the repeats):

- tick lateness p50 (median trial), p99 (median and worst trial), max (worst trial), and
  overruns in the window (median and worst trial): the server's own runner statistics (the
  lateness percentiles are over each trial's whole run, warm-up included);
- frame latency p50/p99 over every regular observer's frames (arrival wall time minus the
  frame's ``ts``; one machine, one clock), and the command -> frame round trip p50/p99 (from
  sending command seq k to the first frame echoing a seq >= k);
- the observers' frames: the worst observer's share of the expected frames (display rate x
  window), and the participants' frames: the worst participant's gaps (frames missing
  between those received: a gap of n display periods is n - 1; a frame encoded more than
  half a period late counts as one) and missing frames (expected minus received: a late
  frame is not missing; this is what the target counts, with one for the window's edges);
- the estop at that load: time to the HTTP answer of ``POST /api/trials/{id}/estop``, and
  to its ``status`` message at the last of that trial's regular observers;
- where the CPU went during the window (cores): the API process, its worker processes,
  the client processes, and everything else on the machine (other users' work), and the
  1-minute load average at the window's end;
- whether K holds issue 14's targets: worst trial's lateness p99 < 2 ms, every observer
  >= 97 % of its frames, no participant frame missing, estop (both times) < 50 ms.

The trials' timing is read at the window's start, inside it (K requests, each of which
waits for a worker's answer on the server's event loop); ``--early-snapshot`` reads it
EARLY_SNAPSHOT s before (the overruns then count from there).

``--root`` (repeatable) serves another checkout with the same clients: each repeat runs every
root in turn, for A/B runs in one invocation. ``--trace DIR`` runs each server under
``traced.py`` and prints, for each participant gap, what the server saw meanwhile.

``--slow-observer`` adds a second run beside each one, in which one of each trial's
observers reads one message every SLOW_READ s through a small receive buffer (so that the
server's sends to it block): its own share is shown, and the other figures show whether it
delays the participant or the other trials. ``--json`` prints every run and the medians as
JSON. ``--profile DIR`` profiles each server (``profiled.py``: its main
thread, i.e. the event loop, the fan-out, the REST, during the window only; in-process
runner threads are not seen; stack samples, or ``--profile-how cpu|wall`` for cProfile) and
writes each run's profile to DIR, with the top functions as text beside it. Every run is
bounded in time (RUN_TIMEOUT beyond its own length). Not collected by pytest (outside
tests/).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import pstats
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
import orjson
from serving import (
    ROOT,
    TOKEN,
    Seen,
    observe,
    observe_lean,
    participate,
    participate_lean,
    serve_options,
    served,
)

#: Seconds a slow observer waits after each message it reads.
SLOW_READ = 0.2
#: Its socket's receive buffer (bytes): small, so that the server's sends block soon.
SLOW_RCVBUF = 4096
#: Seconds after the window's end at which trial 0 gets its emergency stop, and after which
#: the clients close.
ESTOP_AFTER = 0.5
CLIENTS_AFTER = 3.0
#: Seconds a run may take beyond its warm-up, window and estop (connecting, starting).
RUN_TIMEOUT = 120.0
#: With --early-snapshot, seconds before the window at which the trials' timing is read
#: (GET /api/trials/{id} for each: each waits for a worker's answer on the event loop).
EARLY_SNAPSHOT = 1.0
#: Times a failed run (a server error) is tried again before it is counted as failed.
RETRIES = 1
#: Issue 14's targets.
TARGET_P99 = 2e-3
TARGET_SHARE = 0.97
TARGET_ESTOP = 50e-3


@dataclass(frozen=True)
class Job:
    """One client socket: its trial (index), role and URL."""

    trial: int
    role: str  # "participant", "observer" or "slow" (a slow observer)
    url: str


def clients_process(jobs: list[Job], nice: int, client: str, conn: Connection) -> None:
    """Run ``jobs``' sockets: connect, say ``ready`` once each has its hello, take the
    schedule (window start, end, clients' end; wall clock), and send back what each saw and
    this process's CPU seconds in the window."""
    if nice:
        os.nice(nice)

    async def run() -> tuple[list[Seen], float]:
        seen = [Seen() for _ in jobs]
        stop = asyncio.Event()
        tasks = []
        for job, s in zip(jobs, seen, strict=True):
            if job.role == "participant":
                lean = client == "lean"
                coro = (participate_lean if lean else participate)(job.url, stop, s)
            elif job.role == "slow":
                coro = observe(job.url, stop, s, SLOW_READ, SLOW_RCVBUF)
            elif client == "lean":
                coro = observe_lean(job.url, stop, s)
            else:
                coro = observe(job.url, stop, s)
            tasks.append(asyncio.create_task(coro))
        while any(s.rate is None for s in seen):
            failed = [t for t in tasks if t.done()]
            if failed:
                failed[0].result()
                raise RuntimeError("a client ended before its hello")
            await asyncio.sleep(0.05)
        conn.send(("ready", None))
        t0, t1, end = await asyncio.to_thread(conn.recv)
        await asyncio.sleep(max(0.0, t0 - time.time()))
        cpu0 = time.process_time()
        await asyncio.sleep(max(0.0, t1 - time.time()))
        cpu = time.process_time() - cpu0
        await asyncio.sleep(max(0.0, end - time.time()))
        stop.set()
        await asyncio.gather(*tasks)
        return seen, cpu

    try:
        conn.send(("done", asyncio.run(run())))
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    conn.close()


# -- CPU on this machine -----------------------------------------------------------------------


def _stat(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def tree_cpu(pid: int) -> tuple[float, float]:
    """CPU seconds so far of process ``pid`` and of all its descendants (live ones)."""
    tick = os.sysconf("SC_CLK_TCK")
    parent: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (f := _stat(int(entry))) is not None:
            parent[int(entry)] = int(f[1])
            cpu[int(entry)] = (int(f[11]) + int(f[12])) / tick
    below = 0.0
    for p, c in cpu.items():
        q = parent.get(p)
        while q is not None and q > 1:
            if q == pid:
                below += c
                break
            q = parent.get(q)
    return cpu.get(pid, 0.0), below


def machine_busy() -> float:
    """CPU seconds the whole machine has been busy (every core; /proc/stat)."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in fields[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def wait_quiet(cores: float, longest: float, log: IO[str]) -> float:
    """Wait (at most ``longest`` s) until the machine's other work uses less than ``cores``
    cores over 5 s (this benchmark is idle meanwhile); return what it used last."""
    end = time.monotonic() + longest
    while True:
        busy0 = machine_busy()
        time.sleep(5.0)
        used = (machine_busy() - busy0) / 5.0
        if used < cores or time.monotonic() > end:
            return used
        print(f"  (waiting for a quiet machine: others use {used:.2f} cores)", file=log, flush=True)


# -- one run -------------------------------------------------------------------------------------


def _pct(values: list[float] | np.ndarray, p: float) -> float | None:
    return float(np.percentile(values, p)) if len(values) else None


def lost_frames(ts: np.ndarray, period: float) -> int:
    """Frames missing between those received (``ts`` sorted): a gap of n periods is n - 1."""
    if len(ts) < 2:
        return 0
    gaps = np.rint(np.diff(ts) / period).astype(int) - 1
    return int(gaps[gaps > 0].sum())


async def _timings(http: httpx.AsyncClient, ids: list[str]) -> list[dict[str, Any]]:
    views = await asyncio.gather(*(http.get(f"/api/trials/{i}") for i in ids))
    return [v.raise_for_status().json()["timing"] for v in views]


async def one_run(
    base: str,
    pid: int,
    k: int,
    observers: int,
    slow: bool,
    seconds: float,
    warmup: float,
    procs: int,
    nice: int,
    profile: bool = False,
    early: bool = False,
    client: str = "websockets",
) -> dict[str, Any]:
    """K trials with their clients; the measures of one run (seconds, shares, counts)."""
    headers = {"Authorization": f"Bearer {TOKEN}"}
    ws_base = base.replace("http://", "ws://")
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=60) as http:
        ids: list[str] = []
        jobs: list[list[Job]] = [[] for _ in range(max(1, min(procs, 1 + k * observers)))]
        spread = max(1, len(jobs) - 1)
        n = 0
        for i in range(k):
            r = await http.post(
                "/api/trials",
                json={
                    "scenario": "paper-delay",
                    "participant": f"bench-{i}",
                    "condition": "capacity",
                    "overrides": {"sim.duration": warmup + seconds + 60},
                },
            )
            r.raise_for_status()
            trial = r.json()
            ids.append(trial["id"])
            ws = f"{ws_base}/ws/trials/{trial['id']}"
            ptoken = trial["participant_url"].split("token=")[1]
            jobs[0].append(Job(i, "participant", f"{ws}?role=participant&token={ptoken}"))
            for j in range(observers):
                role = "slow" if slow and j == 0 else "observer"
                where = 0 if len(jobs) == 1 else 1 + n % spread
                jobs[where].append(Job(i, role, f"{ws}?role=observer&token={TOKEN}"))
                n += 1
        ctx = multiprocessing.get_context("spawn")
        pipes, workers = [], []
        for part in jobs:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=clients_process, args=(part, nice, client, child))
            proc.start()
            child.close()
            pipes.append(parent)
            workers.append(proc)
        try:
            for p in pipes:
                kind, value = await asyncio.to_thread(p.recv)
                if kind != "ready":
                    raise RuntimeError(f"a client process failed: {value}")
            for tid in ids:
                (await http.post(f"/api/trials/{tid}/start")).raise_for_status()
            t0 = time.time() + warmup
            t1 = t0 + seconds
            for p in pipes:
                p.send((t0, t1, t1 + CLIENTS_AFTER))
            if early:  # the K requests before the window: they hold the event loop up
                await asyncio.sleep(max(0.0, t0 - EARLY_SNAPSHOT - time.time()))
                before = await _timings(http, ids)
            await asyncio.sleep(max(0.0, t0 - time.time()))
            if profile:
                os.kill(pid, signal.SIGUSR1)  # profiled.py: the window starts
            w0, (api0, below0) = time.time(), tree_cpu(pid)
            busy0, load0 = machine_busy(), os.getloadavg()[0]
            if not early:
                before = await _timings(http, ids)
            await asyncio.sleep(max(0.0, t1 - time.time()))
            w1, (api1, below1) = time.time(), tree_cpu(pid)
            if profile:
                os.kill(pid, signal.SIGUSR2)
            busy1, load1 = machine_busy(), os.getloadavg()[0]
            after = await _timings(http, ids)
            await asyncio.sleep(max(0.0, t1 + ESTOP_AFTER - time.time()))
            sent = time.time()
            (await http.post(f"/api/trials/{ids[0]}/estop")).raise_for_status()
            estop_http = time.time() - sent
            results = []
            for p in pipes:
                kind, value = await asyncio.to_thread(p.recv)
                if kind != "done":
                    raise RuntimeError(f"a client process failed: {value}")
                results.append(value)
        finally:
            for proc in workers:
                proc.join(30)
                if proc.is_alive():
                    proc.kill()
        for tid in ids:
            await http.post(f"/api/trials/{tid}/stop")

    seen = [
        (job, s)
        for part, (got, _) in zip(jobs, results, strict=True)
        for job, s in zip(part, got, strict=True)
    ]
    clients_cpu = sum(cpu for _, cpu in results)
    rate = next(s.rate for _, s in seen if s.rate is not None)
    period, expected = 1.0 / rate, rate * seconds
    lat: list[np.ndarray] = []
    shares: list[float] = []
    slow_shares: list[float] = []
    lost: list[int] = []
    short: list[int] = []  # expected minus received (a late frame is not missing)
    trips: list[np.ndarray] = []
    estop_seen: list[float] = []
    delivered = commands = 0
    gaps_at: list[tuple[str, float, float]] = []
    for job, s in seen:
        ts, got = np.array(s.ts), np.array(s.got)
        inside = (ts >= t0) & (ts < t1)
        delivered += int(((got >= t0) & (got < t1)).sum())
        out_at = np.array(s.commands)
        commands += int(((out_at >= t0) & (out_at < t1)).sum())
        if job.role == "participant":
            lost.append(lost_frames(ts[inside], period))
            # Where its frames went missing (wall clock): the frames before and after each
            # gap of more than half a period beyond one.
            tin = ts[inside]
            for j in np.flatnonzero(np.diff(tin) > 1.5 * period):
                gaps_at.append((ids[job.trial], float(tin[j]), float(tin[j + 1])))
            short.append(max(0, round(expected) - int(inside.sum())))
            sent_at = np.array(s.sent)
            trips.append(np.array(s.trips)[(sent_at >= t0) & (sent_at < t1)])
        elif job.role == "slow":
            # What it took in the window, however old: it reads far behind the trial.
            slow_shares.append(int(((got >= t0) & (got < t1)).sum()) / expected)
        else:
            shares.append(int(inside.sum()) / expected)
            lat.append((got - ts)[inside])
            if job.trial == 0:
                at = [w for w, state, why in s.statuses if w >= sent and why == "estop"]
                estop_seen.append(at[0] - sent if at else float("inf"))
    lateness = [float(t["lateness_p99"]) for t in after]
    overruns = [int(a["overruns"]) - int(b["overruns"]) for a, b in zip(after, before, strict=True)]
    frame_lat = np.concatenate(lat) if lat else np.array([])
    trip = np.concatenate(trips) if trips else np.array([])
    window = w1 - w0  # the CPU readings' interval: the window, give or take a read
    # The server's own count of the observers' frames over the window (its FrameStats):
    # published (offered to a client) per observer against the display rate, and the share
    # of those it skipped (the client had not taken the previous one). Missing frames that
    # were never published are the fan-out's clock (or the trial's ticks) falling behind;
    # published ones the client lacks were dropped, or are in flight at the window's end.
    offered = dropped = 0
    for a, b in zip(after, before, strict=True):
        now_, then = a["frames_by_role"].get("observer"), b["frames_by_role"].get("observer")
        if now_ and then:
            offered += now_["offered"] - then["offered"]
            dropped += now_["dropped"] - then["dropped"]
    late = sum(
        a["frames_unpublished"]["late"] - b["frames_unpublished"]["late"]
        for a, b in zip(after, before, strict=True)
    )
    idle = sum(
        a["frames_unpublished"]["no_tick"] - b["frames_unpublished"]["no_tick"]
        for a, b in zip(after, before, strict=True)
    )
    n_observers = sum(1 for job, _ in seen if job.role in ("observer", "slow")) or 1
    out: dict[str, Any] = {
        "k": k,
        "slow_observer": slow,
        "lateness_p50": statistics.median(float(t["lateness_p50"]) for t in after),
        "lateness_p99": statistics.median(lateness),
        "lateness_p99_worst": max(lateness),
        "lateness_max": max(float(t["lateness_max"]) for t in after),
        "overruns": statistics.median(overruns),
        "overruns_worst": max(overruns),
        "resyncs": sum(int(t["resyncs"]) for t in after),
        "frame_latency_p50": _pct(frame_lat, 50),
        "frame_latency_p99": _pct(frame_lat, 99),
        "round_trip_p50": _pct(trip, 50),
        "round_trip_p99": _pct(trip, 99),
        "observer_share_min": min(shares) if shares else None,
        "observer_share_median": statistics.median(shares) if shares else None,
        "slow_share": statistics.median(slow_shares) if slow_shares else None,
        "observer_published": offered / n_observers / (rate * window),
        "observer_skipped": dropped / offered if offered else None,
        "unpublished_late": late / len(after) / (rate * window),
        "unpublished_idle": idle / len(after) / (rate * window),
        "participant_lost": max(lost),
        "participant_missing": max(short),
        "estop_http": estop_http,
        "estop_observer": max(estop_seen) if estop_seen else None,
        "cpu_api": (api1 - api0) / window,
        "cpu_workers": (below1 - below0) / window,
        "cpu_clients": clients_cpu / window,
        "cpu_other": max(0.0, (busy1 - busy0 - (api1 - api0) - (below1 - below0) - clients_cpu))
        / window,
        "frames_per_s": delivered / seconds,
        "commands_per_s": commands / seconds,
        # The API process's CPU per websocket message it handled (frames out, commands in).
        "api_us_per_message": 1e6 * (api1 - api0) / max(1, delivered + commands),
        "load_start": load0,
        "load_end": load1,
        "participant_gaps_at": gaps_at,
        "window": (t0, t1),
    }
    out["holds"] = holds(out)
    return out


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


def run_once(
    args: argparse.Namespace,
    options: list[str],
    k: int,
    rep: int,
    slow: bool,
    log: IO[str],
    root: Path = ROOT,
    which: int = 0,
) -> dict[str, Any]:
    """One run on a fresh server of checkout ``root`` (the ``which``-th; profiled with
    ``--profile``, traced with ``--trace``)."""
    before = None
    if args.quiet is not None:
        before = wait_quiet(args.quiet, args.quiet_wait, log)
    name = f"k{k}{'-slow' if slow else ''}-r{rep}" + (f"-{which}" if which else "")
    prof = None if args.profile is None else args.profile / f"{name}.prof"
    traced = None if args.trace is None else args.trace / f"{name}.json"
    python: tuple[str, ...] = ()
    if prof is not None:
        python = (str(Path(__file__).parent / "profiled.py"), str(prof), args.profile_how)
    elif traced is not None:
        python = (str(Path(__file__).parent / "traced.py"), str(traced))
    with (
        tempfile.TemporaryDirectory() as tmp,
        served(tmp, options, python, root=root) as (base, proc),
    ):
        r = asyncio.run(
            asyncio.wait_for(
                one_run(
                    base,
                    proc.pid,
                    k,
                    args.observers,
                    slow,
                    args.seconds,
                    args.warmup,
                    args.procs,
                    args.nice,
                    prof is not None,
                    args.early_snapshot,
                    args.client,
                ),
                args.warmup + args.seconds + CLIENTS_AFTER + RUN_TIMEOUT,
            )
        )
    r["repeat"] = rep
    r["others_before"] = before
    r["at"] = time.strftime("%H:%M:%S UTC", time.gmtime())
    if prof is not None and args.profile_how != "sample":
        profile_text(prof)
    if traced is not None:
        print(trace_report(traced, r), file=log, flush=True)
    return r


def trace_report(path: Path, r: dict[str, Any]) -> str:
    """What the server's trace (``traced.py``) saw around each of the participants' gaps
    of run ``r``: the trial's own missed periods, the event loop's lags (with the main
    thread's CPU and run-queue wait over them) and the garbage collections, within the gap
    (from the frame before it to the frame after it); then the window's totals."""
    trace = orjson.loads(path.read_bytes())
    t0, t1 = r["window"]
    lines = [f"trace {path.name}: {len(r['participant_gaps_at'])} participant gaps"]

    def near(kind: str, a: float, b: float) -> list[list[Any]]:
        return [e for e in trace[kind] if a - 0.005 <= e[0] <= b + 0.005]

    for trial, a, b in r["participant_gaps_at"]:
        missed = [e for e in near("missed", a, b) if e[2] == trial]
        lags = near("lag", a, b)
        worst = max(lags, key=lambda e: e[1]) if lags else None
        lines.append(
            f"  {a - t0:7.3f} s +{1e3 * (b - a):5.1f} ms {trial[:8]}: "
            + (", ".join(f"{e[1]} {e[3]}" for e in missed) or "no miss traced")
            + (
                f"; loop lag {1e3 * worst[1]:.1f} ms (cpu {1e3 * worst[2]:.1f}, "
                f"run-queue {1e3 * worst[3]:.1f} ms)"
                if worst
                else ""
            )
            + "".join(f"; gc{e[1]} {1e3 * e[2]:.1f} ms" for e in near("gc", a, b))
        )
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


def profile_text(prof: Path) -> None:
    """Beside a profile: its top functions by own time and by cumulative time."""
    with prof.with_suffix(".txt").open("w") as out:
        stats = pstats.Stats(str(prof), stream=out)
        stats.sort_stats("tottime").print_stats(40)
        stats.sort_stats("cumulative").print_stats(60)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", default="1,5,10,20,40", help="trial counts, comma-separated")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured window per run")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds before the window")
    ap.add_argument("--repeat", type=int, default=3, help="runs per K (medians reported)")
    ap.add_argument("--observers", type=int, default=5, help="observers per trial")
    ap.add_argument("--procs", type=int, default=4, help="client processes (1 participants)")
    ap.add_argument("--nice", type=int, default=0, help="niceness of the client processes")
    ap.add_argument("--workers", help="hrn serve --workers (default: the server's default)")
    ap.add_argument(
        "--max-trials",
        help="hrn serve --max-trials (default: the largest K, when the server has the option)",
    )
    ap.add_argument(
        "--root",
        type=Path,
        action="append",
        help="the checkout whose server is measured (default this one): to compare servers "
        "with the same clients; repeated, each repeat runs every root in turn (A/B in one "
        "invocation), and the rows are marked [1], [2]... after the first",
    )
    ap.add_argument(
        "--client",
        choices=("lean", "websockets"),
        default="lean",
        help="the clients (participants and observers; a slow observer is always "
        "websockets'): websockets' sans-I/O protocol on a plain asyncio protocol (lean, the "
        "default: less of the machine's CPU, which the server shares), or its asyncio client",
    )
    ap.add_argument("--slow-observer", action="store_true", help="add the slow-observer runs")
    ap.add_argument(
        "--quiet",
        type=float,
        metavar="CORES",
        help="before each run, wait until the rest of the machine uses less than CORES cores",
    )
    ap.add_argument("--quiet-wait", type=float, default=300.0, help="longest wait for --quiet (s)")
    ap.add_argument(
        "--early-snapshot",
        action="store_true",
        help="read the trials' timing EARLY_SNAPSHOT s before the window, not at its start "
        "(the overruns then count from there)",
    )
    ap.add_argument("--json", action="store_true", help="every run and the medians as JSON")
    ap.add_argument(
        "--trace",
        type=Path,
        metavar="DIR",
        help="trace each server's fan-out (traced.py) into DIR, and say what it saw around "
        "each participant gap",
    )
    ap.add_argument("--profile", type=Path, metavar="DIR", help="cProfile each server into DIR")
    ap.add_argument(
        "--profile-how",
        choices=("sample", "cpu", "wall"),
        default="sample",
        help="--profile: stack samples (default), or cProfile by CPU time or wall clock",
    )
    args = ap.parse_args()
    ks = [int(x) for x in args.k.split(",")]
    roots: list[Path] = args.root or [ROOT]
    if args.profile is not None:
        args.profile.mkdir(parents=True, exist_ok=True)
    if args.trace is not None:
        args.trace.mkdir(parents=True, exist_ok=True)
    if args.early_snapshot and args.warmup <= EARLY_SNAPSHOT:
        ap.error(f"--early-snapshot needs --warmup > EARLY_SNAPSHOT = {EARLY_SNAPSHOT} s")
    if min(ks) < 1 or args.observers < 1 or args.repeat < 1 or args.procs < 1:
        ap.error("--k, --observers, --repeat and --procs must be at least 1")
    has = serve_options()
    options: list[str] = []
    if args.workers is not None:
        options += ["--workers", args.workers]
    if args.max_trials is not None:
        options += ["--max-trials", args.max_trials]
    elif "--max-trials" in has:
        options += ["--max-trials", str(max(ks))]
    variants = [False, True] if args.slow_observer else [False]
    runs: list[dict[str, Any]] = []
    log = sys.stderr if args.json else sys.stdout
    print(
        f"paper-delay (pymunk, dt = 10 ms), 1 participant + {args.observers} observers per "
        f"trial, {args.seconds:g} s after {args.warmup:g} s, {args.repeat} runs per K; "
        f"hrn serve {' '.join(options) or '(defaults)'}; {os.cpu_count()} cores",
        file=log,
    )
    print("\n".join(table([]).split("\n")[:2]), file=log)
    failures: list[dict[str, Any]] = []
    for k in ks:
        for rep in range(args.repeat):
            for slow in variants:
                for which, root in enumerate(roots):
                    for attempt in range(1 + RETRIES):
                        try:
                            r = run_once(args, options, k, rep, slow, log, root, which)
                            break
                        except Exception as exc:  # a server error: say it, try again, go on
                            print(f"  K = {k} run {rep + 1} failed: {exc!r}", file=log, flush=True)
                            if attempt == RETRIES:
                                failures.append(
                                    {
                                        "k": k,
                                        "slow_observer": slow,
                                        "repeat": rep,
                                        "root": str(root),
                                        "error": repr(exc),
                                    }
                                )
                    else:
                        continue
                    r["root"] = which
                    runs.append(r)
                    print(table([r]).split("\n", 2)[2], file=log, flush=True)
    groups = [
        [r for r in runs if r["k"] == k and r["slow_observer"] == slow and r["root"] == which]
        for k in ks
        for slow in variants
        for which in range(len(roots))
    ]
    rows = [medians(g) for g in groups if g]
    held = [r["k"] for r in rows if r["holds"] and not r["slow_observer"] and not r["root"]]
    if args.json:
        out = {
            "options": options,
            "roots": [str(r) for r in roots],
            "seconds": args.seconds,
            "runs": runs,
            "failures": failures,
            "medians": rows,
        }
        print(orjson.dumps(out, option=orjson.OPT_INDENT_2).decode())
    else:
        print(f"\nmedians of {args.repeat} runs (times in ms, CPU in cores over the window):")
        print(table(rows))
        for which, root in enumerate(roots):
            print(f"[{which}]: {root}")
        print(f"largest K that holds [0]: {max(held) if held else 'none'}")
        for f in failures:
            print(f"failed twice: K = {f['k']} run {f['repeat'] + 1}: {f['error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
