"""Cross-field checks of the ``[reference]`` table: its motion's keys (issue 12).

In: a :class:`~server.scenario.Scenario` that passed the model's field checks. Out: every
problem of its reference's motion, each naming the dotted key and the value that arrived:
keys of another motion, ``jump`` as [min, max], ``frequencies`` distinct and below the
Nyquist frequency, ``points`` and ``times`` of the same length, times strictly increasing,
and the worst case of a multisine or a path inside the field (docs/model.md, "A moving
reference"). A steps reference needs no such check: it is kept inside the field as it is
drawn (server/reference.py).
"""

from __future__ import annotations

from typing import Any

from server.limits import MAX_FREQUENCIES, MAX_REFERENCE_POINTS
from server.problems import Problem
from server.scenario import REFERENCE_KEYS, REFERENCE_MOTION_KEYS, Reference, Scenario


def check_reference(s: Scenario) -> list[Problem]:
    """Every problem of the motion keys of ``s.reference``."""
    r = s.reference
    problems = _foreign(r)
    if r.motion == "steps":
        lo, hi = r.jump
        if lo > hi:
            problems.append(
                Problem("reference.jump", list(r.jump), "[min, max] with min <= max (m)")
            )
    elif r.motion == "multisine":
        problems += _multisine(s)
    elif r.motion == "path":
        problems += _path(s)
    return problems


def _foreign(r: Reference) -> list[Problem]:
    """The keys set to a value that belong to another motion than ``r.motion``. A saved
    scenario's Python dump spells out every default, so only a value that differs from
    its default is refused."""
    own = REFERENCE_MOTION_KEYS[r.motion]
    fields = Reference.model_fields
    out = []
    for name in REFERENCE_KEYS:
        if name in own or name not in r.model_fields_set:
            continue
        value = getattr(r, name)
        if value == fields[name].default:
            continue
        users = [m for m, keys in REFERENCE_MOTION_KEYS.items() if name in keys]
        takes = ", ".join(own) if own else "no other key"
        out.append(
            Problem(
                f"reference.{name}",
                _plain(value),
                f"not used by motion '{r.motion}' (only by {', '.join(users)}); "
                f"motion '{r.motion}' takes {takes}",
            )
        )
    return out


def _plain(value: Any) -> Any:
    """A value as it arrived in the file: tuples (points, pairs) as lists."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def _g(v: float) -> str:
    """A bound as a person reads it: 0.6 - 0.6 x 1 is 0, not -1.1e-16."""
    return f"{round(v, 9) + 0.0:g}"  # + 0.0: no "-0"


#: How far (m) a worst case may pass the field by rounding (0.6 - 3 x 0.2 is -1.1e-16).
SLACK = 1e-9


def _inside(s: Scenario, x: float, y: float) -> bool:
    return -SLACK <= x <= s.field.width + SLACK and -SLACK <= y <= s.field.height + SLACK


def _field(s: Scenario) -> str:
    return f"the field [0, {s.field.width}] x [0, {s.field.height}]"


def _multisine(s: Scenario) -> list[Problem]:
    r = s.reference
    f = r.frequencies
    if not f:
        return [
            Problem(
                "reference.frequencies", f, "motion 'multisine' needs at least one frequency (Hz)"
            )
        ]
    if len(f) > MAX_FREQUENCIES:
        return [
            Problem(
                "reference.frequencies",
                f"{len(f)} frequencies",
                f"at most MAX_FREQUENCIES = {MAX_FREQUENCIES:,} frequencies",
            )
        ]
    problems = []
    if len(set(f)) != len(f):
        problems.append(Problem("reference.frequencies", f, "each frequency is listed once"))
    nyquist = 0.5 / s.sim.dt
    for i, fi in enumerate(f):
        if fi >= nyquist:
            problems.append(
                Problem(
                    f"reference.frequencies[{i}]",
                    fi,
                    f"must be below the Nyquist frequency 1 / (2 sim.dt) = {nyquist:g} Hz",
                )
            )
    ax, ay = r.amplitude if isinstance(r.amplitude, tuple) else (r.amplitude, r.amplitude)
    px, py = r.position
    bx, by = ax * len(f), ay * len(f)
    if not all(_inside(s, x, y) for x in (px - bx, px + bx) for y in (py - by, py + by)):
        problems.append(
            Problem(
                "reference.amplitude",
                _plain(r.amplitude),
                f"q_r can reach position +- amplitude x {len(f)} frequencies = "
                f"[{_g(px - bx)}, {_g(px + bx)}] x [{_g(py - by)}, {_g(py + by)}], which "
                f"must lie inside {_field(s)}",
            )
        )
    return problems


def _path(s: Scenario) -> list[Problem]:
    r = s.reference
    pts, times = r.points, r.times
    if not pts:
        return [Problem("reference.points", pts, "motion 'path' needs at least one point")]
    if len(pts) > MAX_REFERENCE_POINTS:
        return [
            Problem(
                "reference.points",
                f"{len(pts)} points",
                f"at most MAX_REFERENCE_POINTS = {MAX_REFERENCE_POINTS:,} points",
            )
        ]
    if len(times) != len(pts):
        return [
            Problem(
                "reference.times",
                times if len(times) <= 20 else f"{len(times)} times",
                f"one time per point: expected {len(pts)} times (s), got {len(times)}",
            )
        ]
    problems = []
    for i in range(1, len(times)):
        if times[i] <= times[i - 1]:
            problems.append(
                Problem(
                    f"reference.times[{i}]",
                    times[i],
                    f"times must increase strictly: reference.times[{i - 1}] = {times[i - 1]}",
                )
            )
            break
    for i, (x, y) in enumerate(pts):
        if not _inside(s, x, y):
            problems.append(
                Problem(f"reference.points[{i}]", [x, y], f"must lie inside {_field(s)}")
            )
            break
    return problems
