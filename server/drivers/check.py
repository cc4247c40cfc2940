"""``hrn check-driver SCENARIO``: the plant conformance check on a scenario's robots.

Connects to the robots of the scenario's ``[driver]`` table as a trial would
(:class:`RobotSession`: the same wait, the same messages naming the driver and its address),
then runs :func:`server.plant.check_plant` on the driver, paced in real time, with small slow
motions: speeds of at most ``--speed`` and half the driver's ``max_speed``, changes of at most
half its ``max_accel``, so that the safety filter never alters a command; a few millimetres
of travel. Prints one line per rule (pass, FAIL with why, skip, not run) and exits 0 when
every rule passed, 1 otherwise. The robots get zero on every way out: the end, a failure, an
error, Ctrl-C (docs/robots.md, "Checking a driver: hrn check-driver").
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from typing import TextIO

from server.conformance import RULES, Outcome, PlantCheckError, PlantCheckWarning, check_plant
from server.drivers.paced import Paced
from server.drivers.session import READY_TIMEOUT, DriverUnavailable, RobotSession, describe
from server.overrides import add_scenario_args
from server.scenario import Scenario

#: Defaults of the command's options: free-motion tolerance (m) and top speed (m/s).
TOLERANCE = 0.01
SPEED = 0.05

#: How long to wait for every robot's first pose when the driver does not need poses (s).
POSE_WAIT = 1.0

_MARK = {"pass": "pass", "fail": "FAIL", "skip": "skip"}


def add_command(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "check-driver",
        help="check a scenario's [driver] against its robots (small, slow motions)",
        description="Connect to the robots of SCENARIO's [driver] table and check that the "
        "driver keeps the Plant contract (server.plant.check_plant): shapes, refusals, "
        "free motion, halt, close. Exit 0 if every rule passes, 1 otherwise.",
    )
    add_scenario_args(p, "a scenario TOML file with a [driver] table", "driver.host=10.0.0.5")
    p.add_argument(
        "--tolerance",
        type=float,
        default=TOLERANCE,
        help=f"how closely free motion must follow eta + dt v (m, default {TOLERANCE})",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=SPEED,
        help=f"top commanded speed (m/s, default {SPEED}; at most half the driver's max_speed)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=READY_TIMEOUT,
        help=f"seconds to wait for the driver to be healthy (default {READY_TIMEOUT:g})",
    )
    p.set_defaults(func=cmd_check_driver)


def cmd_check_driver(args: argparse.Namespace) -> int:
    from server import scenario

    for name in ("tolerance", "speed", "timeout"):
        value = getattr(args, name)
        if not 0.0 < value < math.inf:
            print(f"error: --{name} must be a positive number, got {value!r}", file=sys.stderr)
            return 1
    s = scenario.load(args.scenario, args.overrides)
    return check_driver(s, tolerance=args.tolerance, speed=args.speed, timeout=args.timeout)


def check_driver(
    s: Scenario,
    *,
    tolerance: float = TOLERANCE,
    speed: float = SPEED,
    timeout: float = READY_TIMEOUT,
    out: TextIO | None = None,
    err: TextIO | None = None,
) -> int:
    """Check the robots of ``s``'s ``[driver]``; print the report to ``out`` (stdout) and
    errors to ``err`` (stderr). Returns the exit code: 0 if every rule passed, else 1."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    table = s.driver
    if table is None:
        print(
            f"error: scenario {s.name!r} has no [driver] table: check-driver checks the "
            "robots that a [driver] table names (docs/robots.md)",
            file=err,
        )
        return 1
    what = describe(table)
    speed = min(speed, table.max_speed / 2)
    accel = table.max_accel / 2
    dt = s.sim.dt
    print(
        f"checking the {what}: {s.robots.count} robots, {table.mode} mode, dt = {dt:g} s, "
        f"speeds up to {speed:g} m/s, tolerance {tolerance:g} m",
        file=out,
    )
    try:
        session = RobotSession.open(s, timeout)
    except DriverUnavailable as exc:
        print(f"error: {exc}", file=err)
        return 1
    failure: PlantCheckError | None = None
    try:
        for line in session.startup:
            print(f"  {line}", file=out)
        skip: tuple[str, ...] = ()
        if not _poses_arrive(session, POSE_WAIT):
            skip = ("free-motion",)
            print(
                "  no poses from every robot (this driver does not need them in "
                f"{table.mode} mode): free motion cannot be measured",
                file=out,
            )

        def report(o: Outcome) -> None:
            print(f"  {_MARK[o.status]}  {o.rule:<18} {o.detail}", file=out, flush=True)

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", PlantCheckWarning)
            try:
                check_plant(
                    Paced(session.driver),
                    dt=dt,
                    tolerance=tolerance,
                    count=s.robots.count,
                    n_obstacles=len(s.obstacles),
                    speed=speed,
                    accel=accel,
                    skip=skip,
                    on_outcome=report,
                )
            except PlantCheckError as exc:
                failure = exc
                for rule in list(RULES)[list(RULES).index(exc.rule) + 1 :]:
                    print(f"  ----  {rule:<18} not run (an earlier rule failed)", file=out)
        for w in caught:
            print(f"  warning: {w.message}", file=out)
        if failure is not None:
            health = session.health()
            if not health.ok:
                print(f"  driver health: {health.reason}", file=out)
    finally:
        session.close()
        print("robots zeroed, link closed", file=out)
    if failure is not None:
        print(f"error: {what}: {failure}", file=err)
        return 1
    skipped = f" ({', '.join(skip)} skipped)" if skip else ""
    print(f"{what}: every rule passed{skipped}", file=out)
    return 0


def _poses_arrive(session: RobotSession, timeout: float) -> bool:
    """Whether every robot's pose has arrived, waiting up to ``timeout`` s for them (a
    driver that does not need poses is healthy before they come, if they come at all)."""
    deadline = time.monotonic() + timeout
    while not all(math.isfinite(a) for a in session.health().pose_age):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True
