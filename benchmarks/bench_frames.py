"""Cost of one display frame, built and encoded, per role. Run by hand:

    PYTHONPATH=. .venv/bin/python benchmarks/bench_frames.py [--repeat 7]

What the broadcaster pays once per role per display frame (``Frames.participant`` /
``Frames.observer`` then orjson, as ``Broadcaster._encoded``), for a live trial of the paper's
6 robots: its rows carry ``D`` and ``zshown`` (every live trial's) and, when the reference
moves, ``qr``. Run it on two checkouts (``PYTHONPATH=/path/to/other``) to compare a change:
the frames of a reference that does not move must cost what they did. Prints medians (us).

Then what the fan-out's record of a frame costs (``server.framestats``): a client's
``offer_frame`` with the encoding stamp, and ``FrameStats.sent`` with the stamp read back
(one ``time.monotonic`` and one histogram increment per frame sent), against the bare slot
swap; and ``Broadcaster.stats`` of a trial's frames, as the trials list asks for it.
"""

from __future__ import annotations

import argparse
import random
import statistics
import time
import timeit

import numpy as np
import orjson

from server.broadcast import Client, Frames
from server.framestats import FrameStats
from server.rows import RowLayout
from server.runner import Latest
from server.scenario import Scenario

NUMPY = orjson.OPT_SERIALIZE_NUMPY


def frames_of(extras: tuple[str, ...]) -> tuple[Frames, Latest]:
    s = Scenario.parse({"sim": {"plant": "kinematic"}})
    layout = RowLayout(s.robots.count, extras)
    row = np.linspace(0.0, 1.0, layout.width)
    return Frames(s, 0.5, layout), Latest(1234, row, 77)


def per_call(fn: object, number: int, repeat: int) -> float:
    times = timeit.repeat(fn, number=number, repeat=repeat)  # type: ignore[arg-type]
    return statistics.median(times) / number


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--number", type=int, default=20000)
    args = ap.parse_args()
    metrics = {"samples": 1234, "arrival_time": None, "final_max_error": 0.2}
    print(f"one frame built and encoded, median of {args.repeat} (us)")
    print(f"{'rows carry':<22} {'participant':>12} {'observer':>10}")
    for label, extras in (
        ("D, zshown (still)", ("D", "zshown")),
        ("D, zshown, qr (moving)", ("D", "zshown", "qr")),
    ):
        frames, latest = frames_of(extras)
        part = per_call(
            lambda f=frames, x=latest: orjson.dumps(f.participant(x, 1.0), option=NUMPY),
            args.number,
            args.repeat,
        )
        obs = per_call(
            lambda f=frames, x=latest: orjson.dumps(f.observer(x, 1.0, metrics, 0), option=NUMPY),
            args.number,
            args.repeat,
        )
        print(f"{label:<22} {part * 1e6:>12.2f} {obs * 1e6:>10.2f}")
    bookkeeping(args.number, args.repeat)
    return 0


async def _nothing(*_: object) -> None:
    return None


def bookkeeping(number: int, repeat: int) -> None:
    """The per-frame record against the bare slot swap, and one trial's stats read."""
    client = Client("observer", _nothing, _nothing)
    stats = FrameStats()
    monotonic = time.monotonic

    def bare() -> None:
        client._frame = "frame"  # what offer_frame did before: the slot swap, no stamp
        client._ready.set()

    def recorded() -> None:
        at = monotonic()
        client.offer_frame("frame", at)
        stats.sent(monotonic() - at)

    swap = per_call(bare, number, repeat)
    both = per_call(recorded, number, repeat)
    print(f"\nper frame (us): slot swap {swap * 1e6:.3f}, offered + recorded {both * 1e6:.3f}")
    rng = random.Random(14)
    for label, spread in (("0-1 ms", 1e-3), ("0-10 ms", 1e-2)):
        trial = FrameStats()
        for _ in range(100_000):
            trial.sent(rng.random() * spread)
        clients = [Client("observer", _nothing, _nothing) for _ in range(5)]
        read = per_call(lambda t=trial, c=clients: t.result(c), 200, repeat)
        print(f"stats of 100,000 frames of latency {label}: {read * 1e6:.1f} us")


if __name__ == "__main__":
    raise SystemExit(main())
