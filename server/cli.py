"""``hrn``: the command line. ``hrn run | validate | serve | operate | plot | analyze |
sweep | check-driver | study``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import BaseModel

from server.overrides import add_scenario_args
from server.scenario import (
    CHANNEL_LINK_KEYS,
    DISPLAY_LINK_KEYS,
    Channel,
    Scenario,
    ScenarioError,
)


def _load(args: argparse.Namespace) -> Scenario:
    from server import scenario

    return scenario.load(args.scenario, args.overrides)


def cmd_validate(args: argparse.Namespace) -> int:
    s = _load(args)
    net_edges = s.edge_list()
    delay = s.channel.delay
    print(f"{args.scenario}: ok")
    print(f"  name        {s.name}")
    if s.description:
        print(f"  description {s.description.strip().splitlines()[0]}")
    print(f"  robots      {s.robots.count}, accessible {s.robots.accessible}")
    print(f"  graph       {len(net_edges)} edges, a = {s.graph.a}, b = {s.graph.b}")
    print(
        f"  channel     {s.channel.kind}, T = {delay} s, sigma = {s.channel.sigma}, "
        f"history {s.channel.history}"
    )
    for label, table in (("links", s.channel), ("human links", s.display)):
        if line := _link_keys(table):
            print(f"  {label:<11} {line}")
    print(f"  reference   q_r = {list(s.reference.position)}, tolerance {s.reference.tolerance} m")
    if s.reference.motion != "none":
        print(f"              moves: {_motion(s)}")
    print(f"  sim         dt = {s.sim.dt} s, duration {s.sim.duration} s, plant {s.sim.plant}")
    print(f"  operator    {s.operator.model} (gain {s.operator.gain}, vmax {s.operator.vmax})")
    print(f"  obstacles   {len(s.obstacles)}")
    return 0


def _motion(s: Scenario) -> str:
    """One line on how the reference moves (``hrn validate``)."""
    from server.reference import rest_of

    r = s.reference
    if r.motion == "multisine":
        return f"multisine, amplitude {r.amplitude} m at {len(r.frequencies)} frequencies, no rest"
    if r.motion == "steps":
        how = f"steps, {r.moves} jumps of {r.jump[0]}-{r.jump[1]} m every {r.interval} s"
    else:
        how = f"path through {len(r.points)} points"
    return f"{how} (at rest from {rest_of(r):g} s)"


#: The longest list ``hrn validate`` prints in full.
VALIDATE_LIST_ITEMS = 4


def _link_keys(table: BaseModel) -> str:
    """The link keys a ``[channel]`` or ``[display]`` table sets, as ``key = value`` pairs;
    empty when it sets none (its JSON dump keeps only the link keys off their defaults)."""
    keys = CHANNEL_LINK_KEYS if isinstance(table, Channel) else DISPLAY_LINK_KEYS
    dump = table.model_dump(mode="json")
    return ", ".join(f"{k} = {_brief(dump[k])}" for k in keys if k in dump)


def _brief(value: object) -> str:
    """A key's value for one line: a long list (steps, trace rows) as its length."""
    if isinstance(value, list) and len(value) > VALIDATE_LIST_ITEMS:
        return f"[{len(value)} rows]"
    return str(value)


def cmd_run(args: argparse.Namespace) -> int:
    from server import headless
    from server.drivers.session import DriverUnavailable
    from server.operator import with_operator

    s = with_operator(_load(args), args.operator)
    try:
        result = headless.run_to(
            s,
            args.out,
            duration=args.duration,
            progress=headless.progress_stream(),
            robots=not args.no_driver,
            log=sys.stderr,
        )
    except DriverUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    m = result.summary["metrics"]
    arrival = m["arrival_time"]
    print(
        f"{s.name}: {result.summary['ticks']} ticks; "
        + (
            f"every robot within {s.reference.tolerance} m of q_r from t = {arrival:.2f} s"
            if arrival is not None
            else f"not every robot reached q_r (max error at the end {m['final_max_error']:.3f} m)"
        )
    )
    print(f"  wrote {Path(args.out) / 'samples.csv'} and {Path(args.out) / 'summary.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hrn", description="hrn-testbed: human-robot networks with communication delays"
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("validate", help="check a scenario file and print a summary")
    add_scenario_args(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("run", help="run a scenario headless with an operator model")
    add_scenario_args(p)
    p.add_argument(
        "--operator",
        metavar="MODEL",
        help="operator model, e.g. proportional:gain=0.5,vmax=0.2 (keys gain, vmax, "
        "reaction_delay, lag, noise) or precision:gain=1,lead=0.5,neuromuscular=0.1 (keys "
        "gain, vmax, reaction_delay, lead, lag, neuromuscular, remnant) or "
        "waypoints:points=[[1.6,2.0]] or replay:file=out/samples.csv (default: [operator])",
    )
    p.add_argument("--duration", type=float, help="seconds to simulate (default sim.duration)")
    p.add_argument("--out", required=True, help="folder for samples.csv and summary.json")
    p.add_argument(
        "--no-driver",
        action="store_true",
        help="ignore the scenario's [driver] table: simulate only, as fast as possible "
        "(by default a [driver] scenario runs on its robots, in real time)",
    )
    p.set_defaults(func=cmd_run)

    for extra in _EXTRA_COMMANDS:
        extra(sub)
    return parser


def _add_serve(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from server.api.commands import add_commands

    add_commands(sub)


def _add_plot(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from server.figures import add_command

    add_command(sub)


def _add_check_driver(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from server.drivers.check import add_command

    add_command(sub)


def _add_study(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from server.studycli import add_command

    add_command(sub)


def _add_sweep(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from server.sweepcli import add_command

    add_command(sub)


def _add_analyze(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from server.analyze import add_command

    add_command(sub)


_EXTRA_COMMANDS = (
    _add_serve,
    _add_plot,
    _add_analyze,
    _add_sweep,
    _add_check_driver,
    _add_study,
)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code: int = args.func(args)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
