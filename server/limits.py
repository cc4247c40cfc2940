"""Limits: what a scenario may ask for, and the budget of what its trial would allocate.

In: a scenario that passed the model's field checks. Out: the problems of a trial that would
allocate more than a limit allows (ticks, sample values, delay-line slots, reaction ticks),
before anything is built. The constants are also the bounds of the model's fields
(server/scenario.py), and the error that enforces one names it.
Each is far above what a study needs (the paper: dt = 0.01 s, T = 0.5 s, 600 s; a lab at
dt = 1 ms, T = 5 s, one hour) and far below what would exhaust a server.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from server.problems import Problem

if TYPE_CHECKING:  # the scenario's models use these limits, so only the type is needed here
    from server.scenario import Scenario

#: Most delay-line slots a channel may hold: ticks of the longest delay x half-edges (each
#: slot is one message, 2 floats: 16 bytes, so at most 160 MB).
MAX_DELAY_SLOTS = 10_000_000
#: Most ticks in a trial: sim.duration / sim.dt (10 h at dt = 1 ms, 100 h at dt = 0.01 s).
MAX_TICKS = 36_000_000
#: Most sample values a trial may produce: ticks x (8 + 4 x robots.count) (12 GB of float64;
#: an hour at dt = 1 ms with up to 102 robots).
MAX_SAMPLE_VALUES = 1_500_000_000
#: Most ticks the operator model's reaction delay may span: operator.reaction_delay / sim.dt.
MAX_REACTION_TICKS = 1_000_000
#: Largest speed (m/s): operator.vmax, operator.noise, robots.max_speed, driver.max_speed.
MAX_SPEED = 100.0
#: Largest gain: operator.gain, display.drag_gain (1/s), graph.a, graph.b, channel.sigma.
MAX_GAIN = 10_000.0
#: Largest length (m): the field's sides, |coordinates|, radii, tolerances.
MAX_LENGTH = 10_000.0
#: Largest sim.seed: 2^53 - 1, so that it is exact in every JSON reader.
MAX_SEED = 2**53 - 1
#: Widest field a topic template may pad {i} to ({i:03d} is 3).
MAX_TOPIC_WIDTH = 32
#: Most rows of a delay trace or of delay_steps (a trace sampled every 10 ms for 2.7 hours;
#: inlined in the scenario, so every trial that runs it stores them).
MAX_TRACE_ROWS = 1_000_000
#: Most jumps of a steps reference (reference.moves; each is drawn when the trial starts).
MAX_REFERENCE_MOVES = 1_000_000
#: Most knots of a path reference (reference.points, reference.times; inlined as a trace is).
MAX_REFERENCE_POINTS = 1_000_000
#: Most frequencies of a multisine reference (each costs a sine per axis and tick).
MAX_FREQUENCIES = 1_000


def check_budgets(s: Scenario, edges: Sequence[tuple[int, int]]) -> list[Problem]:
    """What the trial would allocate, against the MAX_* limits, before anything is built."""
    problems: list[Problem] = []
    dt = s.sim.dt
    ticks = s.sim.duration / dt
    cols = 8 + 4 * s.robots.count
    if ticks > MAX_TICKS:
        problems.append(
            Problem(
                "sim.duration",
                s.sim.duration,
                f"{s.sim.duration:g} s at sim.dt = {dt:g} s is {ticks:.3g} ticks; the limit is "
                f"MAX_TICKS = {MAX_TICKS:,}: shorten sim.duration or lengthen sim.dt",
            )
        )
    elif ticks * cols > MAX_SAMPLE_VALUES:
        problems.append(
            Problem(
                "sim.duration",
                s.sim.duration,
                f"{ticks:.3g} ticks of {cols} sample values each (8 + 4 x robots.count) is "
                f"{ticks * cols:.3g} values; the limit is MAX_SAMPLE_VALUES = "
                f"{MAX_SAMPLE_VALUES:,}: shorten sim.duration or lengthen sim.dt",
            )
        )
    delays = s.per_edge(s.channel.delay)
    if s.channel.kind != "direct" and delays and len(delays) == len(edges):
        longest = max(delays)
        depth, half = longest / dt, 2 * len(edges)
        if depth < 2.0**62:  # as the channel rounds it
            slots: float = round(depth) * half
            count = f"{slots:,} delay-line slots ({round(depth):,} ticks x {half} half-edges)"
        else:
            slots = depth * half
            count = f"{slots:.3g} delay-line slots ({depth:.3g} ticks x {half} half-edges)"
        if slots > MAX_DELAY_SLOTS:
            problems.append(
                Problem(
                    "channel.delay",
                    s.channel.delay,
                    f"a delay of {longest:g} s at sim.dt = {dt:g} s needs {count}; the limit "
                    f"is MAX_DELAY_SLOTS = {MAX_DELAY_SLOTS:,}",
                )
            )
    reaction = s.operator.reaction_delay / dt
    if reaction > MAX_REACTION_TICKS:
        problems.append(
            Problem(
                "operator.reaction_delay",
                s.operator.reaction_delay,
                f"{s.operator.reaction_delay:g} s at sim.dt = {dt:g} s is {reaction:.3g} ticks "
                f"to remember; the limit is MAX_REACTION_TICKS = {MAX_REACTION_TICKS:,}",
            )
        )
    return problems
