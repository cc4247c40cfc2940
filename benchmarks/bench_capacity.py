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

``--root`` (repeatable) serves another checkout with the same clients, ``--serve-args``
(repeatable) other options of ``hrn serve``: each repeat runs every root with each in turn,
for A/B runs in one invocation. ``--trace DIR`` runs each server under ``traced.py`` and
prints, for each participant gap, what the server saw meanwhile. The clients are
``capacity_clients.py``, the CPU readings ``capacity_machine.py``, the measures, verdicts
and tables ``capacity_report.py``.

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
import shlex
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

import httpx
import numpy as np
import orjson
from capacity_args import parser
from capacity_clients import Job, clients_process
from capacity_machine import machine_busy, tree_cpu, wait_quiet
from capacity_report import (
    holds,
    lost_frames,
    medians,
    pct,
    profile_text,
    table,
    timings,
    trace_report,
)
from serving import ROOT, TOKEN, serve_options, served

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
                before = await timings(http, ids)
            await asyncio.sleep(max(0.0, t0 - time.time()))
            if profile:
                os.kill(pid, signal.SIGUSR1)  # profiled.py: the window starts
            w0, (api0, below0) = time.time(), tree_cpu(pid)
            busy0, load0 = machine_busy(), os.getloadavg()[0]
            if not early:
                before = await timings(http, ids)
            await asyncio.sleep(max(0.0, t1 - time.time()))
            w1, (api1, below1) = time.time(), tree_cpu(pid)
            if profile:
                os.kill(pid, signal.SIGUSR2)
            busy1, load1 = machine_busy(), os.getloadavg()[0]
            after = await timings(http, ids)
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
    # The participants' frames the server skipped on the wire (the client had not taken the
    # previous one): a missing frame that was published.
    part_dropped = sum(
        a["frames_by_role"].get("participant", {}).get("dropped", 0)
        - b["frames_by_role"].get("participant", {}).get("dropped", 0)
        for a, b in zip(after, before, strict=True)
    )
    # The participants' own clock (a server with one: its periods without a frame).
    part_unpublished = [
        sum(
            a["participant_unpublished"][kind] - b["participant_unpublished"][kind]
            for a, b in zip(after, before, strict=True)
        )
        if "participant_unpublished" in after[0]
        else None
        for kind in ("late", "no_tick")
    ]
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
        "frame_latency_p50": pct(frame_lat, 50),
        "frame_latency_p99": pct(frame_lat, 99),
        "round_trip_p50": pct(trip, 50),
        "round_trip_p99": pct(trip, 99),
        "observer_share_min": min(shares) if shares else None,
        "observer_share_median": statistics.median(shares) if shares else None,
        "slow_share": statistics.median(slow_shares) if slow_shares else None,
        "observer_published": offered / n_observers / (rate * window),
        "observer_skipped": dropped / offered if offered else None,
        "unpublished_late": late / len(after) / (rate * window),
        "unpublished_idle": idle / len(after) / (rate * window),
        "participant_lost": max(lost),
        "participant_missing": max(short),
        "participant_skipped": part_dropped,
        "participant_unpublished": part_unpublished,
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


def main() -> int:
    ap = parser(__doc__.split("\n\n")[0])
    args = ap.parse_args()
    ks = [int(x) for x in args.k.split(",")]
    roots: list[Path] = args.root or [ROOT]
    # Every server measured: each root with each --serve-args, [0], [1]... in this order.
    servers = [(root, shlex.split(extra)) for root in roots for extra in args.serve_args or [""]]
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
                for which, (root, extra) in enumerate(servers):
                    for attempt in range(1 + RETRIES):
                        try:
                            r = run_once(args, options + extra, k, rep, slow, log, root, which)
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
                                        "serve_args": extra,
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
        for which in range(len(servers))
    ]
    rows = [medians(g) for g in groups if g]
    held = [r["k"] for r in rows if r["holds"] and not r["slow_observer"] and not r["root"]]
    if args.json:
        out = {
            "options": options,
            "servers": [{"root": str(r), "serve_args": e} for r, e in servers],
            "seconds": args.seconds,
            "runs": runs,
            "failures": failures,
            "medians": rows,
        }
        print(orjson.dumps(out, option=orjson.OPT_INDENT_2).decode())
    else:
        print(f"\nmedians of {args.repeat} runs (times in ms, CPU in cores over the window):")
        print(table(rows))
        for which, (root, extra) in enumerate(servers):
            print(f"[{which}]: {root}" + (f" ({shlex.join(extra)})" if extra else ""))
        print(f"largest K that holds [0]: {max(held) if held else 'none'}")
        for f in failures:
            print(f"failed twice: K = {f['k']} run {f['repeat'] + 1}: {f['error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
