"""Participant flood benchmark, run by hand: ``.venv/bin/python benchmarks/bench_flood.py``.

Starts ``python -m server serve`` on a free loopback port (tmp database), creates a trial of
the shipped ``paper-delay`` scenario (``display.on_disconnect = continue``, so the trial runs
through the flood's closes), starts it, and for SECONDS floods it from a participant in a
process of its own: commands sent as fast as the socket takes them, and a reconnect each time
the server closes the socket for the flood (code 1008). One observer counts its frames.
Prints, per run and as the median of RUNS runs:

- tick lateness p50/p99/max and overruns (the server's runner statistics over the trial),
- commands sent, stored (``GET .../commands``), counted as dropped (``rate-limited``
  events), and the 1008 closes,
- the database's growth (checkpointed: the WAL only grows until a checkpoint),
- frames per second the observer got (the display rate is 60), and the server's CPU use.

``--hz 60`` runs the same with a participant that sends 60 commands a second (the baseline).

Targets (issue 8, done-when): lateness p99 < 2 ms on an otherwise idle machine, the database
grows by less than 1 MB. Not collected by pytest (outside tests/).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import sqlite3
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import orjson
from serving import TOKEN, served
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed


def db_bytes(path: Path) -> int:
    conn = sqlite3.connect(path, timeout=30)
    try:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        pages = conn.execute("PRAGMA page_count").fetchone()[0]
        size = conn.execute("PRAGMA page_size").fetchone()[0]
    finally:
        conn.close()
    return int(pages) * int(size)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (s), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def flood_process(url: str, seconds: float, hz: float, conn: Connection) -> None:
    """Send commands as fast as the socket takes them (or at ``hz``, if > 0: the baseline)
    for ``seconds``; reconnect after a close. Sends back (commands sent, closes with 1008)."""

    # The flooder stands for a remote machine: on this one it yields the CPU to the server
    # (both share the loopback host's cores), so what is measured is the server's own cost.
    os.nice(19)

    async def run() -> tuple[int, int]:
        sent, closes = 0, 0
        until = time.monotonic() + seconds
        while time.monotonic() < until:
            try:
                async with connect(url, compression=None, max_queue=None) as ws:
                    await ws.recv()  # hello
                    while time.monotonic() < until:
                        for _ in range(100 if hz <= 0 else 1):
                            await ws.send(
                                orjson.dumps(
                                    {"type": "command", "v": 1, "seq": sent, "vx": 0.05, "vy": 0}
                                ).decode()
                            )
                            sent += 1
                        await asyncio.sleep(0 if hz <= 0 else 1 / hz)
            except ConnectionClosed as exc:
                if exc.rcvd is not None and exc.rcvd.code == 1008:
                    closes += 1
                await asyncio.sleep(0.05)
        return sent, closes

    conn.send(asyncio.run(run()))
    conn.close()


async def observe(url: str, until: float) -> int:
    frames = 0
    async with connect(url, compression=None, max_size=2**24) as ws:
        while time.monotonic() < until:
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            if orjson.loads(raw)["type"] == "frame":
                frames += 1
    return frames


async def one_run(base: str, db: Path, seconds: float, hz: float, pid: int) -> dict[str, Any]:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30) as http:
        r = await http.post(
            "/api/trials",
            json={
                "scenario": "paper-delay",
                "overrides": {"sim.duration": seconds + 30, "display.on_disconnect": "continue"},
            },
        )
        r.raise_for_status()
        trial = r.json()
        tid = trial["id"]
        ws = base.replace("http://", "ws://") + f"/ws/trials/{tid}"
        ptoken = trial["participant_url"].split("token=")[1]
        (await http.post(f"/api/trials/{tid}/start")).raise_for_status()
        await http.get(f"/api/trials/{tid}/events")  # flushed: the baseline is on disk
        before = await asyncio.to_thread(db_bytes, db)
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=flood_process,
            args=(f"{ws}?role=participant&token={ptoken}", seconds, hz, child),
        )
        proc.start()
        cpu0, wall0 = cpu_seconds(pid), time.monotonic()
        frames = await observe(f"{ws}?role=observer&token={TOKEN}", time.monotonic() + seconds)
        view = (await http.get(f"/api/trials/{tid}")).json()  # timing over the flood
        cpu = (cpu_seconds(pid) - cpu0) / (time.monotonic() - wall0)
        sent, closes = await asyncio.to_thread(parent.recv)
        proc.join(30)
        await http.post(f"/api/trials/{tid}/stop")
        events = (await http.get(f"/api/trials/{tid}/events")).json()
        stored = len((await http.get(f"/api/trials/{tid}/commands")).json())
    growth = await asyncio.to_thread(db_bytes, db) - before
    dropped = sum(e["dropped"] for e in events if e["kind"] == "rate-limited")
    timing = view["timing"]
    return {
        "p50": 1e3 * timing["lateness_p50"],
        "p99": 1e3 * timing["lateness_p99"],
        "max": 1e3 * timing["lateness_max"],
        "overruns": timing["overruns"],
        "ticks": timing["ticks"],
        "sent": sent,
        "stored": stored,
        "dropped": dropped,
        "closes": closes,
        "growth_kb": growth / 1e3,
        "fps": frames / seconds,
        "cpu": 100 * cpu,
    }


def show(name: str, r: dict[str, Any]) -> None:
    print(
        f"{name}: lateness p50 {r['p50']:.3f} ms, p99 {r['p99']:.3f} ms, max {r['max']:.2f} ms, "
        f"overruns {r['overruns']:.0f} of {r['ticks']:.0f} ticks; sent {r['sent']:.0f}, "
        f"stored {r['stored']:.0f}, dropped {r['dropped']:.0f}, 1008 closes {r['closes']:.0f}; "
        f"DB +{r['growth_kb']:.0f} kB; observer {r['fps']:.1f} frames/s; server CPU "
        f"{r['cpu']:.0f}%"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument(
        "--hz",
        type=float,
        default=0.0,
        help="send at this rate instead of flooding (the baseline: 60 as the page does)",
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, served(tmp) as (base, proc):
        db = Path(tmp) / "hrn.db"
        what = "a participant flood" if args.hz <= 0 else f"a participant at {args.hz:g} Hz"
        print(f"paper-delay, {what} for {args.seconds:g} s, {args.runs} runs")
        results = []
        for i in range(args.runs):
            r = asyncio.run(
                asyncio.wait_for(
                    one_run(base, db, args.seconds, args.hz, proc.pid), args.seconds + 90
                )
            )
            show(f"  run {i + 1}", r)
            results.append(r)
        med = {k: float(np.median([r[k] for r in results])) for k in results[0]}
        show("  median", med)
    return 0


if __name__ == "__main__":
    sys.exit(main())
