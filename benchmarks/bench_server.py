"""Live-server benchmark, run by hand: ``.venv/bin/python benchmarks/bench_server.py``.

Starts ``python -m server serve`` on a free loopback port (tmp database), creates a trial of
the shipped ``paper-delay`` scenario at dt = 1 ms (pymunk plant), connects OBSERVERS
observers and one participant that sends a command at 60 Hz, runs for SECONDS, and prints:

- tick lateness p50/p99/max and overruns (the server's own runner statistics),
- frame latency server -> client p50/p99 (client wall clock minus the frame's ``ts``; both
  clocks are this machine's ``time.time()``),
- command -> frame round trip p50/p99 (from sending command seq k to the first frame whose
  echoed ``seq`` is >= k),
- frames received per observer and frames the server dropped for slow clients.

Targets (issue 3): no overruns, lateness p99 < 2 ms, frame latency p99 < 10 ms, round trip
p99 < 20 ms (one display frame plus one tick). Not collected by pytest (outside tests/).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import sys
import tempfile
from multiprocessing.connection import Connection

import httpx
import numpy as np
from serving import TOKEN, Seen, observe, participate, served, stop_after


def pct(values: list[float], p: float) -> str:
    return f"{1e3 * float(np.percentile(values, p)):.2f} ms" if values else "n/a"


def observers_process(url: str, count: int, seconds: float, conn: Connection) -> None:
    """The observers, in a process of their own so that their decoding does not delay the
    participant's measurements."""

    async def run() -> tuple[list[float], list[int]]:
        seen = [Seen() for _ in range(count)]
        stop = stop_after(seconds)
        await asyncio.gather(*(observe(url, stop, s) for s in seen))
        return [x for s in seen for x in s.latencies()], [len(s.ts) for s in seen]

    conn.send(asyncio.run(run()))
    conn.close()


async def bench(base: str, observers: int, seconds: float) -> None:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    warmup = 2.0
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30) as http:
        r = await http.post(
            "/api/trials",
            json={
                "scenario": "paper-delay",
                "participant": "bench",
                "condition": "delay",
                "overrides": {"sim.dt": 0.001, "sim.duration": seconds + 30},
            },
        )
        r.raise_for_status()
        trial = r.json()
        ws = base.replace("http://", "ws://") + f"/ws/trials/{trial['id']}"
        ptoken = trial["participant_url"].split("token=")[1]
        (await http.post(f"/api/trials/{trial['id']}/start")).raise_for_status()
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=observers_process,
            args=(f"{ws}?role=observer&token={TOKEN}", observers, seconds + warmup, child),
        )
        proc.start()
        seen = Seen()
        task = asyncio.create_task(
            participate(f"{ws}?role=participant&token={ptoken}", stop_after(seconds + warmup), seen)
        )
        await asyncio.sleep(warmup)
        seen.trips.clear()
        trips = seen.trips
        before = (await http.get(f"/api/trials/{trial['id']}")).json()["timing"]
        await task
        view = (await http.get(f"/api/trials/{trial['id']}")).json()
        latencies, counts = await asyncio.to_thread(parent.recv)
        proc.join(30)
        await http.post(f"/api/trials/{trial['id']}/stop")
    # Drop the observers' first second: connecting 50 clients is not steady state.
    latencies = latencies[int(len(latencies) / (seconds + warmup)) :]
    timing = view["timing"]
    print(
        f"paper-delay, dt = 1 ms, {observers} observers + 1 participant, {seconds:g} s "
        f"(after {warmup:g} s warm-up)"
    )
    print(
        f"  ticks {timing['ticks']} (overruns during the warm-up: {before['overruns']}), "
        f"overruns {timing['overruns'] - before['overruns']}, resyncs {timing['resyncs']}, "
        f"priority {timing.get('priority', '?')}"
    )
    print(
        f"  tick lateness   p50 {1e3 * timing['lateness_p50']:.2f} ms, "
        f"p99 {1e3 * timing['lateness_p99']:.2f} ms, max {1e3 * timing['lateness_max']:.2f} ms"
    )
    print(
        f"  frame latency   p50 {pct(latencies, 50)}, p99 {pct(latencies, 99)} "
        f"({len(latencies)} frames)"
    )
    print(f"  round trip      p50 {pct(trips, 50)}, p99 {pct(trips, 99)} ({len(trips)} commands)")
    per = np.array(counts) / (seconds + warmup)
    print(f"  frames/s per observer: min {per.min():.1f}, median {np.median(per):.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--observers", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, served(tmp) as (base, _):
        asyncio.run(asyncio.wait_for(bench(base, args.observers, args.seconds), args.seconds + 60))
    return 0


if __name__ == "__main__":
    sys.exit(main())
