"""Real-robot benchmark, run by hand: ``.venv/bin/python benchmarks/bench_robots.py``.

Against the protocol peers of tests/peers (rosbridge websocket, UDP bridge, serial pty) on
127.0.0.1, it measures, per driver:

- **link loss**: a live server (uvicorn in a thread, real HTTP and websockets) runs a closed
  trial driven by the server's operator model; the peer drops its link; the time from the
  drop to the driver zeroing its commands (its ``link-lost``/``unhealthy`` event) and to the
  trial being paused (its ``pause`` event), median over RUNS runs;
- **stale poses on a live link**: the peer stops publishing poses; the time until the peer's
  robots receive a zero command (pose timeout 0.2 s plus detection), median over RUNS runs;
- **tick cost**: ``Simulation.step`` plus the runner's check with the driver as the plant,
  against the kinematic plant, n = 3 and n = 6 robots (median of 2000 ticks).

Not collected by pytest (outside tests/); about a minute.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server.drivers.session import RobotSession  # noqa: E402
from server.scenario import Scenario  # noqa: E402
from server.simulation import Simulation  # noqa: E402
from tests.peers.plants import KINDS, lab  # noqa: E402
from tests.servers import thread_server  # noqa: E402
from tests.test_robot_trials import ETA0, scenario, started_on  # noqa: E402


def wait_for(cond: Any, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.002)
    return False


def link_loss(kind: str, runs: int) -> tuple[list[float], list[float]]:
    """(drop -> zeroed, drop -> paused) in seconds, one pair per run."""
    zeroed, paused = [], []
    with tempfile.TemporaryDirectory() as tmp, thread_server(Path(tmp)) as live:
        for _ in range(runs):
            with lab(kind, ETA0) as lb:
                tid = started_on(live, lb)
                wall0 = time.time()
                lb.peer.drop(0.3)
                wait_for(lambda: live.trial(tid)["state"] == "paused", 5.0)  # noqa: B023
                events = live.events(tid)
                bad = next(
                    e
                    for e in events
                    if e.get("event") in ("link-lost", "unhealthy") and e["at"] >= wall0
                )
                pause = next(e for e in events if e["kind"] == "pause")
                zeroed.append(bad["at"] - wall0)
                paused.append(pause["wall"] - wall0)
                live.act(tid, "stop")
    return zeroed, paused


def stale_poses(kind: str, runs: int) -> list[float]:
    """Peer stops publishing poses -> its robots receive zero (s), one per run."""
    out = []
    with tempfile.TemporaryDirectory() as tmp, thread_server(Path(tmp)) as live:
        for _ in range(runs):
            with lab(kind, ETA0) as lb:
                tid = started_on(live, lb)
                since = time.monotonic()
                lb.peer.publishing = False
                wait_for(lambda: not lb.robots.state()[2].any(), 5.0)
                zero = [e[0] for e in lb.robots.received(since) if e[2] == 0.0 and e[3] == 0.0]
                out.append(min(zero) - since)
                live.act(tid, "stop")
    return out


def tick_cost(kind: str, n: int, ticks: int = 2000) -> tuple[float, float]:
    """Median seconds of one tick (step + check): (with the driver, kinematic)."""
    base = scenario({"kind": kind, "mode": "closed"})
    base["robots"] = {"count": n, "initial": [1.0, 1.0], "accessible": [1]}
    s0 = Scenario.parse({k: v for k, v in base.items() if k != "driver"})
    eta0 = np.array(s0.initial_list()) + np.array(s0.offset_list())
    with lab(kind, eta0) as lb:
        base["driver"] = lb.table
        robots = RobotSession.open(Scenario.parse(base))
        try:
            sim, check = robots.simulation(), robots.tick_check
            costs = []
            for _ in range(ticks):
                t0 = time.perf_counter()
                sim.step((0.01, 0.0))
                check()
                costs.append(time.perf_counter() - t0)
        finally:
            robots.close()
    plain = Simulation(s0)
    kin = []
    for _ in range(ticks):
        t0 = time.perf_counter()
        plain.step((0.01, 0.0))
        kin.append(time.perf_counter() - t0)
    return statistics.median(costs), statistics.median(kin)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    for kind in KINDS:
        z, p = link_loss(kind, args.runs)
        s = stale_poses(kind, args.runs)
        print(
            f"{kind:12s} link loss -> zeroed {statistics.median(z) * 1e3:6.1f} ms "
            f"[{min(z) * 1e3:.1f}, {max(z) * 1e3:.1f}], -> paused "
            f"{statistics.median(p) * 1e3:6.1f} ms [{min(p) * 1e3:.1f}, {max(p) * 1e3:.1f}]; "
            f"stale poses -> zero at the robots {statistics.median(s) * 1e3:6.1f} ms "
            f"[{min(s) * 1e3:.1f}, {max(s) * 1e3:.1f}]  ({args.runs} runs, dt = 20 ms)"
        )
    for kind in KINDS:
        for n in (3, 6):
            with_driver, kinematic = tick_cost(kind, n)
            print(
                f"{kind:12s} n = {n}: tick (step + check) {with_driver * 1e6:5.1f} us, "
                f"kinematic plant {kinematic * 1e6:5.1f} us"
            )


if __name__ == "__main__":
    main()
