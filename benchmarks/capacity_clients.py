"""The capacity benchmark's client processes (``bench_capacity.py``): each runs its share of
the K * (1 + observers) sockets and sends back what each saw."""

from __future__ import annotations

import asyncio
import os
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection

from serving import Seen, observe, observe_lean, participate, participate_lean

#: Seconds a slow observer waits after each message it reads.
SLOW_READ = 0.2
#: Its socket's receive buffer (bytes): small, so that the server's sends block soon.
SLOW_RCVBUF = 4096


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
