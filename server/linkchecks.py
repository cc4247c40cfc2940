"""Link checks: what is wrong with a scenario's link keys (issue 11), beyond each field.

In: a scenario that passed the model's field checks, and its edges. Out: every problem of the
``[channel]`` link keys and the ``[display]`` links, each naming its dotted key (with the
edge's index when the key is a per-edge list) and the value that arrived: per-edge counts,
what each delay model needs (bounds, rows), what each channel kind accepts, the
Gilbert-Elliott chain's feasibility, the rows of ``delay_steps`` and ``trace``, and how deep
the delay rings would be (:func:`ring_budget`, against MAX_DELAY_SLOTS here and against the
live limit in server/params.py). The meaning of each key: docs/model.md, "Link models".
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

from server.delays import JITTER_SPAN, parse_edge
from server.limits import MAX_DELAY_SLOTS, MAX_TRACE_ROWS
from server.links import LinkSpec, active, human_active
from server.problems import Problem
from server.scenario import CHANNEL_LINK_KEYS, DelayModel, Scenario

#: The [channel] keys that take one value or one per edge (delay's own checks are older).
PER_EDGE = tuple(k for k in CHANNEL_LINK_KEYS if k not in ("delay_steps", "trace"))
#: Each key that switches the link layer on, with its value that leaves it off.
ACTIVATING = (
    ("delay_model", "constant"),
    ("jitter", 0.0),
    ("loss", 0.0),
    ("send_every", 1),
    ("scaling", False),
    ("tdpa", False),
)


def check_links(s: Scenario, edges: Sequence[tuple[int, int]]) -> list[Problem]:
    """Every problem of the link keys of a scenario whose fields passed their own checks."""
    problems = _counts(s, len(edges))
    if problems:  # the rules below read one value per edge
        return problems
    problems += _kinds(s, len(edges))
    problems += _models(s, len(edges))
    problems += _losses(s, len(edges))
    problems += _tables(s, edges)
    if not problems:
        problems += ring_budget(s, MAX_DELAY_SLOTS, "MAX_DELAY_SLOTS")
    return problems


def ring_budget(s: Scenario, limit: int, name: str) -> list[Problem]:
    """The delay rings of the links against a limit on their slots (the largest arrival
    offset in ticks x lanes): ``MAX_DELAY_SLOTS`` for a scenario, the live limit for a live
    change. Only links that are active have rings; each problem names the limit."""
    problems: list[Problem] = []
    checks: list[tuple[str, LinkSpec]] = []
    if active(s.channel) and s.channel.kind != "direct":
        checks.append(("channel", LinkSpec.for_channel(s)))
    d = s.display
    if human_active(d):
        checks.append(("display", LinkSpec.for_display(s)))
        checks.append(("display.command", LinkSpec.for_commands(s)))
    for where, spec in checks:
        slots = spec.max_ticks * spec.lanes
        if slots <= limit:
            continue
        field, value = _deepest(s, where, spec)
        problems.append(
            Problem(
                field,
                value,
                f"messages can arrive up to {spec.max_ticks:,} ticks late at sim.dt = "
                f"{s.sim.dt:g} s (the largest delay + {JITTER_SPAN:g} x jitter), so the "
                f"{spec.lanes} lane(s) need {slots:,} delay slots; the limit is "
                f"{name} = {limit:,}",
            )
        )
    return problems


def _deepest(s: Scenario, where: str, spec: LinkSpec) -> tuple[str, Any]:
    """The key (and its value) behind the deepest ring: the delay key of the lane whose
    delay is longest, or its jitter when that adds more."""
    if where == "display":
        return "display.delay", s.display.delay
    if where == "display.command":
        return "display.command_delay", s.display.command_delay
    c = s.channel
    top = spec.longest
    lane = int((top + JITTER_SPAN * spec.jitter).argmax())
    if JITTER_SPAN * spec.jitter[lane] > top[lane]:
        return "channel.jitter", c.jitter
    key = {
        "uniform": "delay_max",
        "random-walk": "delay_max",
        "steps": "delay_steps",
        "trace": "trace",
    }.get(spec.model[lane], "delay")
    if key in ("delay_steps", "trace") and top[lane] == spec.delay[lane]:
        key = "delay"
    value = getattr(c, key)
    if key in ("delay_steps", "trace") and isinstance(value, list) and len(value) > 20:
        value = f"{len(value)} rows"
    return f"channel.{key}", value


def _where(key: str, value: Any, e: int) -> tuple[str, Any]:
    """The dotted name and value of edge e's entry of a per-edge key."""
    if isinstance(value, list):
        return f"channel.{key}[{e}]", value[e]
    return f"channel.{key}", value


def _counts(s: Scenario, n_edges: int) -> list[Problem]:
    problems: list[Problem] = []
    c = s.channel
    for key in PER_EDGE:
        value = getattr(c, key)
        if isinstance(value, list) and len(value) != n_edges:
            problems.append(
                Problem(
                    f"channel.{key}",
                    value,
                    f"one value per edge: expected {n_edges} values, or a single value",
                )
            )
    steps = c.delay_steps
    if steps and isinstance(steps[0], list) and len(steps) != n_edges:
        problems.append(
            Problem(
                "channel.delay_steps",
                f"{len(steps)} lists of rows",
                f"rows [t, T] for every edge, or one list of rows per edge: expected "
                f"{n_edges} lists",
            )
        )
    return problems


def _kinds(s: Scenario, n_edges: int) -> list[Problem]:
    """What each channel kind accepts: ``direct`` no link at all, ``delayed`` no energy
    policy (a state is not a wave: a missing one is held)."""
    problems: list[Problem] = []
    c = s.channel
    if c.kind == "direct":
        for key, off in ACTIVATING:
            value = getattr(c, key)
            if any(v != off for v in s.edge_values(value)):
                problems.append(
                    Problem(
                        f"channel.{key}",
                        value,
                        f"kind 'direct' has no link: {key} must be {off!r} (its default); "
                        "use kind 'scattering' or 'delayed' for a link",
                    )
                )
    if c.kind == "delayed":
        refused: list[tuple[str, Any]] = [("policy", "passive-hold"), ("scaling", True)]
        refused.append(("tdpa", True))
        for key, bad in refused:
            value = getattr(c, key)
            if any(v == bad for v in s.edge_values(value)):
                problems.append(
                    Problem(
                        f"channel.{key}",
                        value,
                        f"{key} = {_toml(bad)} needs kind 'scattering': it acts on the waves' "
                        "energy, and kind 'delayed' sends states (a missing one is held)",
                    )
                )
    return problems


def _models(s: Scenario, n_edges: int) -> list[Problem]:
    """What the uniform and random-walk models need: both bounds, in order; for the walk,
    its start ``delay`` between them and knots at least a tick apart."""
    problems: list[Problem] = []
    add = problems.append
    c = s.channel
    models: list[DelayModel] = s.edge_values(c.delay_model)
    delays = s.per_edge(c.delay)
    walks = [e for e, m in enumerate(models) if m in ("uniform", "random-walk")]
    if not walks:
        return problems
    missing = [k for k in ("delay_min", "delay_max") if getattr(c, k) is None]
    for key in missing:
        model = models[walks[0]]
        add(
            Problem(
                f"channel.{key}",
                None,
                f"delay_model '{model}' needs channel.delay_min and channel.delay_max (s)",
            )
        )
    if c.delay_min is None or c.delay_max is None:
        return problems
    lows, highs = s.per_edge(c.delay_min), s.per_edge(c.delay_max)
    periods = s.per_edge(c.delay_period)
    for e in walks:
        lo, hi = lows[e], highs[e]
        if lo > hi:
            field, value = _where("delay_max", c.delay_max, e)
            add(Problem(field, value, f"must be >= channel.delay_min = {lo:g}"))
        elif models[e] == "random-walk" and not lo <= delays[e] <= hi:
            field, value = _where("delay", c.delay, e)
            add(
                Problem(
                    field,
                    value,
                    f"the random walk starts at channel.delay, which must lie in "
                    f"[delay_min, delay_max] = [{lo:g}, {hi:g}]",
                )
            )
        if models[e] == "random-walk" and periods[e] < s.sim.dt:
            field, value = _where("delay_period", c.delay_period, e)
            add(
                Problem(
                    field,
                    value,
                    f"knots at least a tick apart: must be >= sim.dt = {s.sim.dt:g}",
                )
            )
    return _unique(problems)


def _losses(s: Scenario, n_edges: int) -> list[Problem]:
    """The Gilbert-Elliott chain: P(good -> bad) = loss / ((1 - loss) L) must be <= 1."""
    problems: list[Problem] = []
    c = s.channel
    losses, bursts = s.per_edge(c.loss), s.per_edge(c.loss_burst)
    for e, (p, burst) in enumerate(zip(losses, bursts, strict=True)):
        if burst > 1 and p > burst * (1 - p):
            field, value = _where("loss_burst", c.loss_burst, e)
            problems.append(
                Problem(
                    field,
                    value,
                    f"with loss = {p:g}, bursts must be at least loss / (1 - loss) = "
                    f"{p / (1 - p):g} messages long on average (P(good -> bad) = loss / "
                    "((1 - loss) loss_burst) must be <= 1), or loss_burst = 1 for "
                    "independent losses",
                )
            )
    return problems


def _tables(s: Scenario, edges: Sequence[tuple[int, int]]) -> list[Problem]:
    """The rows of delay_steps and trace: present where a model uses them, times rising,
    trace rows of one shape naming edges of the graph, at most MAX_TRACE_ROWS."""
    problems: list[Problem] = []
    add = problems.append
    c = s.channel
    models: list[DelayModel] = s.edge_values(c.delay_model)
    if "steps" in models:
        steps = c.delay_steps
        if not steps:
            add(
                Problem(
                    "channel.delay_steps",
                    steps,
                    "delay_model 'steps' needs rows [t, T]: T (s) for messages sent from t (s) on",
                )
            )
        elif isinstance(steps[0], list):
            for e, rows in enumerate(steps):
                if models[e] == "steps":
                    problems += _rows(f"channel.delay_steps[{e}]", list(rows))
        else:
            problems += _rows("channel.delay_steps", list(steps))
    trace = c.trace
    if isinstance(trace, str):
        add(
            Problem(
                "channel.trace",
                trace,
                "a trace file is read only from a scenario file's folder (hrn run, "
                "scenario.load); here, give the rows inline: [[t, delay], ...] or "
                '[[t, "i-j", delay], ...]',
            )
        )
    elif trace is not None:
        problems += _trace(s, edges, models, trace)
    elif "trace" in models:
        add(
            Problem(
                "channel.trace",
                None,
                "delay_model 'trace' needs channel.trace: a CSV file (t,delay or "
                "t,edge,delay) or its rows",
            )
        )
    return problems


def _trace(
    s: Scenario,
    edges: Sequence[tuple[int, int]],
    models: Sequence[str],
    trace: Sequence[tuple[Any, ...]],
) -> list[Problem]:
    problems: list[Problem] = []
    add = problems.append
    widths = {len(r) for r in trace}
    if len(widths) > 1:
        return [
            Problem(
                "channel.trace",
                f"{len(trace)} rows",
                'rows of one shape: all [t, delay] (every edge) or all [t, "i-j", delay]',
            )
        ]
    if len(trace) > MAX_TRACE_ROWS:
        return [
            Problem(
                "channel.trace",
                f"{len(trace)} rows",
                f"at most MAX_TRACE_ROWS = {MAX_TRACE_ROWS:,} rows (the limit)",
            )
        ]
    if widths == {2}:  # the same rows for every edge: checked once
        return _rows("channel.trace", [(r[0], r[1]) for r in trace])
    index = {(min(a, b), max(a, b)): e for e, (a, b) in enumerate(edges)}
    per_edge: dict[int, list[tuple[float, float]]] = {}
    for k, row in enumerate(trace):
        try:
            i, j = parse_edge(str(row[1]))
        except ValueError as exc:
            add(Problem(f"channel.trace[{k}]", list(row), str(exc)))
            continue
        e_ = index.get((min(i, j), max(i, j)))
        if e_ is None:
            add(
                Problem(
                    f"channel.trace[{k}]",
                    list(row),
                    f"edge {row[1]!r} is not in the graph (graph.edges)",
                )
            )
            continue
        per_edge.setdefault(e_, []).append((row[0], row[2]))
    if problems:
        return problems
    for e, rows in sorted(per_edge.items()):
        a, b = edges[e]
        problems += _rows("channel.trace", rows, f" (edge {a}-{b})")
    bare = [
        f"{a}-{b}" for e, (a, b) in enumerate(edges) if models[e] == "trace" and e not in per_edge
    ]
    if bare:
        named = ", ".join(bare[:10]) + (f" and {len(bare) - 10} more" if len(bare) > 10 else "")
        add(
            Problem(
                "channel.trace",
                f"{len(trace)} rows",
                f"edge{'s' if len(bare) > 1 else ''} {named} of delay_model 'trace' "
                f"{'have' if len(bare) > 1 else 'has'} no row in the trace",
            )
        )
    return problems


def _rows(field: str, rows: Sequence[Sequence[float]], edge: str = "") -> list[Problem]:
    """Rows [t, T]: at least one, at most MAX_TRACE_ROWS, times strictly increasing."""
    if not rows:
        return [Problem(field, [], f"at least one row [t, T]{edge}")]
    if len(rows) > MAX_TRACE_ROWS:
        return [
            Problem(
                field,
                f"{len(rows)} rows",
                f"at most MAX_TRACE_ROWS = {MAX_TRACE_ROWS:,} rows (the limit){edge}",
            )
        ]
    for k, (a, b) in enumerate(itertools.pairwise(rows)):
        if b[0] <= a[0]:
            return [
                Problem(
                    f"{field}[{k + 1}]" if not edge else field,
                    list(b),
                    f"times must increase from row to row{edge}: t = {b[0]:g} after t = {a[0]:g}",
                )
            ]
    return []


def _unique(problems: list[Problem]) -> list[Problem]:
    """Each problem once (a single value breaks its rule on every edge alike)."""
    seen: set[tuple[str, str]] = set()
    out: list[Problem] = []
    for p in problems:
        if (p.field, p.message) not in seen:
            seen.add((p.field, p.message))
            out.append(p)
    return out


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value).replace("'", '"')
