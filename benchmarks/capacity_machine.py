"""CPU on this machine, for the capacity benchmark (``bench_capacity.py``): a process tree's
CPU seconds, the whole machine's, and a wait for a quiet machine."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import IO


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
