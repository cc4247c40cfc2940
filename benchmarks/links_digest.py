"""A digest of every bench_links row, to show that a change to the link code keeps the
numbers to the bit. Run by hand, in each tree:

    .venv/bin/python benchmarks/links_digest.py [--ticks 3000,1100] [--kernel numba]
        [--only n6|n1000] > digest.txt

and compare two trees' outputs with ``diff``. For each row of bench_links' FEATURES, each
kernel and n = 6 and 1000: a SHA-256 of every sample row the simulation wrote (the robots,
u_h, S_ch, D, W, ... as float64 bytes) and, every 37 ticks, of the receiver's counters and
energies that the samples do not carry (given, observer, its minimum, the reservoirs, the
sent, lost, dropped and held counts).
"""

from __future__ import annotations

import argparse
import hashlib
import os
from typing import Any

import numpy as np
from bench_links import FEATURES, network_of

from server.arrivalkernel import KERNEL_ENV, KERNELS
from server.simulation import Simulation

#: Every this many ticks the receiver's state goes into the digest too.
STATE_EVERY = 37
#: The receiver's properties the digest reads (server/receiver.py).
STATE = ("given", "observer", "observer_min", "reservoir", "sent", "lost", "dropped", "held")


def receivers(sim: Simulation) -> list[Any]:
    """The channel's receiver (none on the constant-delay path)."""
    rx = sim.channel._rx  # a look inside: the receiver is not public
    return [] if rx is None else [rx]


def digest(n: int, channel: dict[str, Any], ticks: int) -> str:
    """The SHA-256 of ``ticks`` ticks of the bench_links row ``channel`` at ``n`` robots."""
    sim = Simulation(network_of(n, channel))
    h = hashlib.sha256()
    row = sim.layout.empty()
    for k in range(ticks):
        u = (0.05 + 0.01 * np.sin(0.01 * k), 0.02)
        sim.step(u, row)
        h.update(row.tobytes())
        if k % STATE_EVERY == 0:
            for r in receivers(sim):
                for name in STATE:
                    h.update(np.ascontiguousarray(getattr(r, name)).tobytes())
    return h.hexdigest()[:16]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", default="3000,1100", help="ticks at n = 6 and at n = 1000")
    p.add_argument("--kernel", action="append", choices=KERNELS)
    p.add_argument("--only", choices=("n6", "n1000"), default=None)
    args = p.parse_args()
    t6, t1000 = (int(x) for x in args.ticks.split(","))
    for n, ticks in ((6, t6), (1000, t1000)):
        if args.only not in (None, f"n{n}"):
            continue
        for kernel in args.kernel or list(KERNELS):
            os.environ[KERNEL_ENV] = kernel
            for label, channel in FEATURES:
                print(f"n={n:<5} {kernel:<6} {label:<28} {digest(n, channel, ticks)}", flush=True)


if __name__ == "__main__":
    main()
