"""The operator measured on the identification scenarios (docs/operator.md, "Measured").
Run by hand (about a minute):

    .venv/bin/python benchmarks/measure_operator.py [--plant kinematic|pymunk]

For each operator spec and each of ``identify-operator`` and ``identify-operator-delay``:
one headless run, then ``server.identify.analyze`` with the spec's own model fitted. Prints
the Markdown table of docs/operator.md (the fitted parameters, VAF, the passive band from
the fit and from the estimate, the shortage, the time-domain index) and, last, the median
wall time of the analysis of a 180 s trial (three repeats of the first row). The numbers are
deterministic (the scenarios' seeds); the times are the machine's.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from server import headless
from server.identify import Signals, analyze
from server.operator import with_operator
from server.scenario import load

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

#: The rows of docs/operator.md: issue 12's proportional operator, and a precision operator
#: with a lead (T_L = 0.4 s) against a slower lag (T_I = 0.6 s) and a remnant.
SPECS = (
    "proportional:gain=0.8,vmax=2,reaction_delay=0.3,lag=0.2,noise=0.005",
    "precision:gain=0.8,vmax=2,reaction_delay=0.3,lead=0.4,lag=0.6,neuromuscular=0.1,remnant=0.005",
)
NAMES = ("identify-operator", "identify-operator-delay")


def measure(name: str, spec: str, plant: str) -> tuple[Signals, str]:
    sc = with_operator(load(SCENARIOS / f"{name}.toml", {"sim.plant": plant}), spec)
    res = headless.run(sc)
    assert res.layout is not None
    return Signals.of_rows(
        res.rows, res.layout, sc.reference.position, sc.sim.dt
    ), sc.operator.model


def cell(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plant", default="kinematic", choices=("kinematic", "pymunk"))
    args = p.parse_args()
    print(
        "| operator | scenario | K | τ (s) | T_I (s) | T_L (s) | T_N (s) | VAF (%) | "
        "band, fit (rad/s) | band, estimate (rad/s) | shortage (1/s) | eᵀu/‖e‖² |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    first: Signals | None = None
    for spec in SPECS:
        for name in NAMES:
            signals, model = measure(name, spec, args.plant)
            first = first or signals
            j = analyze(signals, model).as_json()
            f = j["fit"] or {}
            lead = cell(f.get("lead")) if model == "precision" else ""
            nm = cell(f.get("neuromuscular")) if model == "precision" else ""
            band = j["passive_band_upper"]
            print(
                f"| `{model}` | `{name}` | {cell(f.get('gain'))} | {cell(f.get('delay'))} | "
                f"{cell(f.get('lag'))} | {lead} | {nm} | {cell(f.get('vaf'), 4)} | "
                f"{cell(band['fit'])} | {cell(band['estimate'])} | {cell(j['shortage'])} | "
                f"{cell(j['time_domain_index'])} |"
                + ("" if j["conclusive"] else " " + "; ".join(j["reasons"]))
            )
    assert first is not None
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        analyze(first)
        times.append(time.perf_counter() - t0)
    took = statistics.median(times)
    print(f"\nanalysis of a {len(first.t) * first.dt:.0f} s trial: median {took:.2f} s")


if __name__ == "__main__":
    main()
