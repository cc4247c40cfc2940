"""What the live links add to a live trial, run by hand:
``.venv/bin/python benchmarks/bench_live_links.py``.

Without a server, in one thread, medians of ``--repeats`` runs of ``--ticks`` ticks each:

- the runner's tick: ``Simulation.step``, and what the runner adds to it while the
  participant has a display link (``sim.shown_tick`` read, the row put into the
  ``ShownRing``), on ``paper-delay`` at dt = 1 ms (pymunk) and on a kinematic ring of
  ``--robots`` robots;
- one look at the links (``LiveTrial._links`` at ``LINKS_RATE``: the link state taken,
  the passivity watch, the block built), on the lossy ``hold`` link, for 6 and for the big ring;
- the experimenter's frame encoded with and without the links block (orjson), the
  participant's frame built from the ring (a 0.5 s display delay) and from the newest row.

Not collected by pytest (outside tests/).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import orjson

from server import scenario as scenario_mod
from server.broadcast import Frames
from server.linkwatch import LinkWatch
from server.runner import Latest
from server.scenario import Scenario
from server.shown import ShownRing
from server.simulation import Simulation

ROOT = Path(__file__).resolve().parents[1]


def median_us(run: Callable[[], object], count: int, repeats: int) -> float:
    """Median over ``repeats`` of the time of ``count`` calls of ``run``, per call (us)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(count):
            run()
        times.append((time.perf_counter() - t0) / count * 1e6)
    return statistics.median(times)


def scenarios(robots: int) -> dict[str, Scenario]:
    paper = scenario_mod.load(ROOT / "scenarios" / "paper-delay.toml")
    data = paper.model_dump()
    data["sim"] = {**data["sim"], "dt": 0.001}
    # As benchmarks/bench_core.py builds its big rings: a field that holds the grid.
    side = math.ceil(math.sqrt(robots)) * 3 * 0.06 + 1.0
    size = max(3.5, 2 * side)
    ring = {
        "name": "ring",
        "field": {"width": size, "height": size},
        "robots": {"count": robots, "initial": [size / 2, size / 2], "accessible": [1, 2]},
        "reference": {"position": [size / 4, size / 4]},
        "sim": {"plant": "kinematic", "dt": 0.01},
    }
    return {
        "paper-delay (pymunk, dt 1 ms)": Scenario.parse(data),
        f"ring n = {robots}": Scenario.parse(ring),
    }


def with_tables(s: Scenario, **tables: dict[str, object]) -> Scenario:
    data = s.model_dump()
    for name, extra in tables.items():
        data[name] = {**data[name], **extra}
    return Scenario.parse(data)


def tick_costs(s: Scenario, ticks: int, repeats: int) -> tuple[float, float]:
    """(us) of a tick (``Simulation.step`` on a live layout with a 0.5 s display link) and
    of what the runner adds to it under a display link: ``shown_tick`` read, the row put
    into the ring, ``Latest`` with the shown tick. Measured apart: two simulations stepped
    side by side drift apart in cost (their plants' contacts), by more than the ring costs."""
    live = with_tables(s, display={"delay": 0.5})
    sim = Simulation(live, live=True)
    rl = sim.layout
    row = rl.empty()
    ring = ShownRing(rl.width, 600, sim.dt)
    at = [0]

    def tick() -> None:
        sim.step((0.01, 0.0), row)

    def extra() -> None:
        seen = sim.shown_tick
        at[0] += 1
        ring.put(at[0], row)
        Latest(at[0], row, -1, seen)

    return median_us(tick, ticks, repeats), median_us(extra, 20 * ticks, repeats)


def look_cost(s: Scenario, looks: int, repeats: int) -> float:
    """us of one look at the links (state under the lock is not taken here: no runner)."""
    lossy = with_tables(s, channel={"loss": 0.2, "loss_burst": 3, "policy": "hold"})
    sim = Simulation(lossy, live=True)
    for _ in range(200):
        sim.step((0.01, 0.0))
    watch = LinkWatch(lossy.edge_list())
    m = float(sim.network.m)
    t = [0.0]

    def look() -> None:
        ch = sim.channel
        st = ch.link_state()
        t[0] += 0.1
        watch.update(st.observer / m, st.observer_min / m, t[0])
        block = {
            "active": ch.links_active,
            "observer": st.observer / m,
            "emitted": st.emitted / m,
            "given": st.given / m,
            "lost": st.lost,
            "actions": st.actions,
            "broken": watch.broken.tolist(),
            "dissipated": ch.dissipated / m,
        }
        orjson.dumps(block, option=orjson.OPT_SERIALIZE_NUMPY)

    return median_us(look, looks, repeats)


def frame_costs(s: Scenario, frames: int, repeats: int) -> dict[str, float]:
    lossy = with_tables(s, channel={"loss": 0.2}, display={"delay": 0.5})
    sim = Simulation(lossy, live=True)
    rl = sim.layout
    ring = ShownRing(rl.width, 600, sim.dt)
    row = rl.empty()
    for _ in range(700):
        seen = sim.shown_tick
        sim.step((0.01, 0.0), row)
        ring.put(sim.k - 1, row)
    latest = Latest(sim.k - 1, row.copy(), -1, seen)
    frames_of = Frames(lossy, sim.s0, rl, shown=ring.get)
    st = sim.channel.link_state()
    block = {
        "active": True,
        "observer": st.observer,
        "emitted": st.emitted,
        "given": st.given,
        "lost": st.lost,
        "actions": st.actions,
        "broken": [False] * len(lossy.edge_list()),
        "dissipated": 0.0,
    }
    opt = orjson.OPT_SERIALIZE_NUMPY
    newest = Latest(latest.k, latest.row, -1)
    return {
        "experimenter frame": median_us(
            lambda: orjson.dumps(frames_of.observer(latest, 0.0, None, 0), option=opt),
            frames,
            repeats,
        ),
        "experimenter frame + links": median_us(
            lambda: orjson.dumps(frames_of.observer(latest, 0.0, None, 0, block), option=opt),
            frames,
            repeats,
        ),
        "participant frame, newest row": median_us(
            lambda: orjson.dumps(frames_of.participant(newest, 0.0), option=opt), frames, repeats
        ),
        "participant frame, shown row (ring)": median_us(
            lambda: orjson.dumps(frames_of.participant(latest, 0.0), option=opt), frames, repeats
        ),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--robots", type=int, default=1000)
    args = ap.parse_args()
    for name, s in scenarios(args.robots).items():
        big = s.robots.count > 100
        ticks = max(50, args.ticks // 20) if big else args.ticks
        tick, extra = tick_costs(s, ticks, args.repeats)
        print(f"{name}: tick {tick:.1f} us; the runner's shown ring adds {extra:.2f} us "
              f"({100 * extra / tick:.1f} %)")  # fmt: skip
        look = look_cost(s, max(20, ticks // 10), args.repeats)
        print(f"  one look at the links (10 a second): {look:.1f} us")
        for what, us in frame_costs(s, max(20, ticks // 10), args.repeats).items():
            print(f"  {what}: {us:.1f} us")


if __name__ == "__main__":
    main()
