"""Cost of one display frame, built and encoded, per role. Run by hand:

    PYTHONPATH=. .venv/bin/python benchmarks/bench_frames.py [--repeat 7]

What the broadcaster pays once per role per display frame (``Frames.participant`` /
``Frames.observer`` then orjson, as ``Broadcaster._encoded``), for a live trial of the paper's
6 robots: its rows carry ``D`` and ``zshown`` (every live trial's) and, when the reference
moves, ``qr``. Run it on two checkouts (``PYTHONPATH=/path/to/other``) to compare a change:
the frames of a reference that does not move must cost what they did. Prints medians (us).
"""

from __future__ import annotations

import argparse
import statistics
import timeit

import numpy as np
import orjson

from server.broadcast import Frames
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
