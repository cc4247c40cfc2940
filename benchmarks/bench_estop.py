"""Emergency-stop latency at load, run by hand: ``.venv/bin/python benchmarks/bench_estop.py``.

Starts ``python -m server serve`` (from ``--root``, default this checkout; ``--max-trials``
high enough) on a free loopback port, creates K trials of the shipped ``paper-delay``
scenario (pymunk, dt = 10 ms) driven by the proportional operator model, connects OBSERVERS
observers to each (in a second process, so that their decoding is not this one's), waits
for a warm-up, then ROUNDS times: ``POST /api/trials/{id}/estop`` on one running trial
(timed, from the request to the answer), then ``resume`` (not timed), one trial after the
other, ``GAP`` s apart. Also times ``POST /api/estop`` (every trial at once) at the end.
Prints the medians, p99 and max; the server's lateness and overruns over the run.

Run it on two checkouts (``--root``) to compare. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import sys
import tempfile
import time
from multiprocessing.connection import Connection
from pathlib import Path

import httpx
import numpy as np
from serving import ROOT, TOKEN, served
from websockets.asyncio.client import connect


async def _observe(
    url: str, until: float, counts: list[int], estops: list[tuple[str, list[float]]]
) -> None:
    """Count the frames; note when (``time.monotonic``, which the processes of one machine
    share) each ``status`` of an estop arrives, with the trial's URL."""
    async with connect(url, compression=None, max_size=2**24) as ws:
        n = 0
        seen: list[float] = []
        estops.append((url, seen))
        while time.monotonic() < until:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            n += 1
            if '"status"' in msg[:40] and '"estop"' in msg:
                seen.append(time.monotonic())
        counts.append(n)


def observers_process(urls: list[str], seconds: float, conn: Connection) -> None:
    async def run() -> tuple[list[int], list[tuple[str, list[float]]]]:
        counts: list[int] = []
        estops: list[tuple[str, list[float]]] = []
        until = time.monotonic() + seconds
        await asyncio.gather(*(_observe(u, until, counts, estops) for u in urls))
        return counts, estops

    conn.send(asyncio.run(run()))
    conn.close()


def _ok(r: httpx.Response) -> None:
    if not r.is_success:
        raise RuntimeError(f"{r.request.method} {r.request.url}: {r.status_code} {r.text}")


def pct(values: list[float], p: float) -> str:
    return f"{1e3 * float(np.percentile(values, p)):.1f} ms" if values else "n/a"


async def bench(base: str, k: int, observers: int, rounds: int, gap: float) -> None:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    seconds = 8.0 + rounds * gap * 2 + 10
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=60) as http:
        ids = []
        for _ in range(k):
            r = await http.post(
                "/api/trials",
                json={
                    "scenario": "paper-delay",
                    "operator": "proportional",
                    "overrides": {"sim.duration": 600.0},
                },
            )
            r.raise_for_status()
            ids.append(r.json()["id"])
        for t in ids:
            (await http.post(f"/api/trials/{t}/start")).raise_for_status()
        ws = base.replace("http://", "ws://")
        urls = [
            f"{ws}/ws/trials/{t}?role=observer&token={TOKEN}" for t in ids for _ in range(observers)
        ]
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=observers_process, args=(urls, seconds, child))
        proc.start()
        await asyncio.sleep(6.0)  # connected and steady
        estops: list[float] = []
        sent: list[tuple[str, float]] = []  # each round's trial and send (time.monotonic)
        for i in range(rounds):
            t = ids[i % k]
            t0 = time.perf_counter()
            sent.append((t, time.monotonic()))
            r = await http.post(f"/api/trials/{t}/estop")
            estops.append(time.perf_counter() - t0)
            _ok(r)
            await asyncio.sleep(gap)
            _ok(await http.post(f"/api/trials/{t}/resume"))
            await asyncio.sleep(gap)
        t0 = time.perf_counter()
        (await http.post("/api/estop")).raise_for_status()
        all_at_once = time.perf_counter() - t0
        views = [(await http.get(f"/api/trials/{t}")).json() for t in ids]
        counts, statuses = await asyncio.to_thread(parent.recv)
        proc.join(30)
        for t in ids:
            await http.post(f"/api/trials/{t}/stop")
    # Each round's estop status at the last of its trial's observers (inf: not seen).
    seen_at: list[float] = []
    for (t, at), until in zip(sent, [*(a for _, a in sent[1:]), float("inf")], strict=True):
        firsts = [
            min((w for w in got if at <= w < until), default=float("inf"))
            for url, got in statuses
            if f"/ws/trials/{t}?" in url
        ]
        seen_at.append(max(firsts, default=float("inf")) - at)
    p99 = [v["timing"]["lateness_p99"] for v in views]
    overruns = [v["timing"]["overruns"] for v in views]
    print(f"paper-delay (dt = 10 ms), K = {k} trials x {observers} observers, {rounds} estops")
    print(
        f"  estop of one trial: p50 {pct(estops, 50)}, p99 {pct(estops, 99)}, "
        f"max {1e3 * max(estops):.1f} ms"
    )
    got = [x for x in seen_at if x != float("inf")]
    print(
        f"  its status at the trial's last observer: p50 {pct(got, 50)}, "
        f"p99 {pct(got, 99)}, max {1e3 * max(got, default=float('nan')):.1f} ms; "
        f"not seen by one of them {len(seen_at) - len(got)} of {len(seen_at)}"
    )
    print(f"  estop of all {k}: {1e3 * all_at_once:.1f} ms")
    print(
        f"  lateness p99 median over trials {1e3 * float(np.median(p99)):.2f} ms, "
        f"overruns total {sum(overruns)}; frames per observer median "
        f"{float(np.median(counts)):.0f}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--observers", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--gap", type=float, default=0.1)
    ap.add_argument(
        "--root",
        type=Path,
        action="append",
        help="the checkout to serve from (default this one); repeated, each in turn",
    )
    ap.add_argument("--serve-args", default="", help="more options of hrn serve")
    args = ap.parse_args()
    for root in args.root or [ROOT]:
        extra = args.serve_args.split()
        if "--max-trials" not in extra and root == ROOT:
            extra += ["--max-trials", str(max(args.trials, 1))]
        print(f"[{root}]")
        with tempfile.TemporaryDirectory() as tmp, served(tmp, extra, root=root) as (base, _):
            asyncio.run(bench(base, args.trials, args.observers, args.rounds, args.gap))
    return 0


if __name__ == "__main__":
    sys.exit(main())
