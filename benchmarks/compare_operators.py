"""The operator models on the paper's two scenarios: arrival time and input variation.
Run by hand (a few minutes: each row is two 600 s runs with the pymunk plant):

    .venv/bin/python benchmarks/compare_operators.py [--plant pymunk|kinematic] [SPEC ...]

Prints the Markdown table of docs/operator.md ("The models"): for each operator spec, the
summary's ``arrival_time`` (every robot within 5 cm of q_r), ``z_arrival_time``,
``input_variation`` and ``input_reversals`` on ``paper-no-delay`` and ``paper-delay``, and
what the delay cost (the difference of the arrival times). Deterministic: the numbers
depend only on the specs and the scenarios' seeds, not on the machine.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from server import headless
from server.operator import with_operator
from server.scenario import load

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

#: The rows of docs/operator.md (its text says why these parameters).
SPECS = (
    "proportional:gain=0.5",
    "proportional:gain=2",
    "proportional:gain=2,reaction_delay=0.2,lag=0.1",
    "precision:gain=2,reaction_delay=0.2,neuromuscular=0.1",
    "precision:gain=0.5,reaction_delay=0.2,lead=0.5,neuromuscular=0.1",
    "precision:gain=2,reaction_delay=0.2,lead=0.5,neuromuscular=0.1",
    "precision:gain=2,reaction_delay=0.2,lead=0.5,neuromuscular=0.1,remnant=0.005",
    "precision:gain=4,reaction_delay=0.2,lead=0.5,neuromuscular=0.1",
)


def measure(spec: str, name: str, plant: str) -> dict[str, Any]:
    s = load(SCENARIOS / f"{name}.toml", [f'sim.plant="{plant}"'])
    metrics: dict[str, Any] = headless.run(with_operator(s, spec)).summary["metrics"]
    return metrics


def seconds(t: float | None) -> str:
    return "never" if t is None else f"{t:.1f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plant", default="pymunk", choices=["pymunk", "kinematic"])
    ap.add_argument("specs", nargs="*", default=list(SPECS))
    args = ap.parse_args()
    print(
        "| operator | arrival, no delay | arrival, delay | the delay costs "
        "| z arrival, no delay / delay | input variation, no delay / delay "
        "| reversals, no delay / delay |"
    )
    print("|---|---|---|---|---|---|---|")
    for spec in args.specs:
        a = measure(spec, "paper-no-delay", args.plant)
        b = measure(spec, "paper-delay", args.plant)
        ta, tb = a["arrival_time"], b["arrival_time"]
        cost = "" if ta is None or tb is None else f"{tb - ta:.1f} s"
        print(
            f"| `{spec}` | {seconds(ta)} | {seconds(tb)} | {cost} "
            f"| {seconds(a['z_arrival_time'])} / {seconds(b['z_arrival_time'])} "
            f"| {a['input_variation']:.3g} / {b['input_variation']:.3g} "
            f"| {a['input_reversals']} / {b['input_reversals']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
