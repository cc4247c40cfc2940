"""Operator models: scripted stand-ins for the human in headless runs and tests.

Every model sees only what the paper's operator sees, z and q_r (docs/model.md), never the
individual robots. A model is called once per tick with the tick's time, z (as shown to it)
and q_r(t), and returns u_h (m/s). Models are deterministic for a given seed.

``proportional``: u_h = K e(t - tau_h), e = q_r - z, capped at vmax, then a first-order lag
and seeded noise: the paper's input-strictly-passive operator, K e^{-tau s}/(T s + 1).
``precision``: McRuer's precision model K e^{-tau s}(T_L s + 1)/((T_I s + 1)(T_N s + 1)),
plus a remnant, capped at vmax (server.transfer holds its discrete form).
``waypoints``: the proportional law aimed at a list of targets in turn, then q_r(t).
``replay``: the uhsent (else uh) columns of a recorded samples.csv, held between samples.
"""

from __future__ import annotations

import csv
import math
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from server.scenario import Operator, Problem, Scenario, ScenarioError, apply_overrides
from server.speed import cap as saturate
from server.transfer import Discrete, transfer

FloatArray = NDArray[np.float64]

#: A perceived pair: (z_x, z_y, qr_x, qr_y) of one tick (m).
_Seen = tuple[float, float, float, float]


class OperatorModel(Protocol):
    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> tuple[float, float]:
        """u_h (m/s) for the tick at time t (s), given z and q_r(t) (m, shape (2,) each)."""
        ...


class Proportional:
    """u_h = sat_vmax(K e(t - tau_h) + noise), e = q_r - z, then a first-order lag.

    Parameters
    ----------
    gain : float
        K (1/s).
    vmax : float
        Speed limit (m/s).
    dt : float
        Tick period (s), for the delay line and the lag.
    reaction_delay, lag : float
        tau_h and the lag's time constant (s); 0 for none.
    noise : float
        Standard deviation of the noise per axis (m/s).
    seed : int
    """

    def __init__(
        self,
        gain: float,
        vmax: float,
        dt: float,
        reaction_delay: float = 0.0,
        lag: float = 0.0,
        noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.gain, self.vmax = float(gain), float(vmax)
        self._delay = round(reaction_delay / dt)
        # The delay delays what is perceived, z and q_r together, so it delays e.
        self._seen: deque[_Seen] = deque(maxlen=self._delay + 1)
        self._alpha = 1.0 if lag <= 0 else 1.0 - math.exp(-dt / lag)
        self._u_h = (0.0, 0.0)
        self._noise = float(noise)
        self._rng = np.random.default_rng(seed)

    def perceived(self, z: FloatArray, q_r: FloatArray) -> _Seen:
        """(z, q_r) as the operator sees them now: tau_h old (the first sample before that)."""
        self._seen.append((float(z[0]), float(z[1]), float(q_r[0]), float(q_r[1])))
        return self._seen[0]

    def law(self, seen: _Seen) -> tuple[float, float]:
        return self.gain * (seen[2] - seen[0]), self.gain * (seen[3] - seen[1])

    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> tuple[float, float]:
        vx, vy = self.law(self.perceived(z, q_r))
        if self._noise > 0:
            nx, ny = self._rng.normal(0.0, self._noise, 2)
            vx, vy = vx + float(nx), vy + float(ny)
        vx, vy = saturate(vx, vy, self.vmax)
        a = self._alpha
        self._u_h = (self._u_h[0] + a * (vx - self._u_h[0]), self._u_h[1] + a * (vy - self._u_h[1]))
        return self._u_h


class Precision(Proportional):
    """McRuer's precision model: u_h = sat_vmax(K G(e(t - tau)) + r), per axis, with
    G = (T_L s + 1)/((T_I s + 1)(T_N s + 1)) in its discrete form (server.transfer) and r
    the remnant: white noise through 1/(T_N s + 1) (unfiltered when T_N = 0) whose
    stationary RMS per axis is ``remnant`` (m/s), stationary from the first tick.

    ``gain`` and ``vmax`` may be changed between ticks (a live trial's params); the filter
    runs at unit gain so that a new K applies at once, as it does for ``proportional``.
    """

    def __init__(
        self,
        gain: float,
        vmax: float,
        dt: float,
        reaction_delay: float = 0.0,
        lag: float = 0.0,
        lead: float = 0.0,
        neuromuscular: float = 0.0,
        remnant: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__(gain, vmax, dt, reaction_delay, seed=seed)
        unit = transfer("precision", dt, 1.0, reaction_delay, lag, lead, neuromuscular)
        self.unit: Discrete = unit
        self._b, self._a = unit.b, unit.a[1:]
        self._e: deque[tuple[float, float]] = deque(maxlen=len(unit.b))
        self._y: deque[tuple[float, float]] = deque([(0.0, 0.0)] * len(self._a), len(self._a))
        self._remnant = float(remnant)
        # r[k] = beta r[k-1] + sigma w[k] is the exact sampling of white noise through
        # 1/(T_N s + 1); sigma = remnant sqrt(1 - beta^2) makes remnant its stationary RMS.
        self._beta = math.exp(-dt / neuromuscular) if neuromuscular > 0 else 0.0
        self._sigma = self._remnant * math.sqrt(1.0 - self._beta**2)
        self._r = (0.0, 0.0)
        if self._remnant > 0:
            rx, ry = self._rng.normal(0.0, self._remnant, 2)
            self._r = (float(rx), float(ry))

    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> tuple[float, float]:
        seen = self.perceived(z, q_r)
        ex, ey = seen[2] - seen[0], seen[3] - seen[1]
        e = self._e
        if not e:  # before its first sample the operator has seen e[0]
            e.extend([(ex, ey)] * len(self._b))
        e.appendleft((ex, ey))
        yx = yy = 0.0
        for c, (px, py) in zip(self._b, e, strict=False):
            yx += c * px
            yy += c * py
        for c, (px, py) in zip(self._a, self._y, strict=True):
            yx -= c * px
            yy -= c * py
        self._y.appendleft((yx, yy))
        vx, vy = self.gain * yx, self.gain * yy
        if self._remnant > 0:
            wx, wy = self._rng.normal(0.0, self._sigma, 2)
            b = self._beta
            self._r = (b * self._r[0] + float(wx), b * self._r[1] + float(wy))
            vx, vy = vx + self._r[0], vy + self._r[1]
        self._u_h = saturate(vx, vy, self.vmax)
        return self._u_h


class Waypoints(Proportional):
    """The proportional law aimed at ``points`` in turn, then at q_r(t).

    A target counts as reached when the perceived z is within ``reach`` (m) of it; with
    ``times``, point i becomes the target at times[i] (s) instead, and q_r once the last
    point is reached. With ``velocities`` (rows [t, vx, vy]) the model plays that velocity
    script instead (open loop, still capped at vmax, delayed and lagged like the law).
    """

    def __init__(
        self,
        points: Sequence[Sequence[float]],
        reach: float,
        times: Sequence[float] | None = None,
        velocities: Sequence[Sequence[float]] = (),
        **kw: Any,
    ) -> None:
        super().__init__(**kw)
        self.targets = [(float(p[0]), float(p[1])) for p in points]
        self.times = None if times is None else [float(t) for t in times]
        self.script = [(float(t), float(vx), float(vy)) for t, vx, vy in velocities]
        self.index = 0  # len(targets): aiming at q_r
        self.reach = float(reach)
        self._t = 0.0

    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> tuple[float, float]:
        self._t = t
        return super().command(t, z, q_r)

    def law(self, seen: _Seen) -> tuple[float, float]:
        if self.script:
            v = (0.0, 0.0)
            for ts, vx, vy in self.script:
                if ts > self._t + 1e-9:
                    break
                v = (vx, vy)
            return v
        zx, zy = seen[0], seen[1]
        last = len(self.targets)
        while self.index < last:
            if self.times is not None and self.index + 1 < last:
                if self._t + 1e-9 < self.times[self.index + 1]:
                    break
            else:
                tx, ty = self.targets[self.index]
                if math.hypot(tx - zx, ty - zy) > self.reach:
                    break
            self.index += 1
        if self.index == last:
            return super().law(seen)
        tx, ty = self.targets[self.index]
        return self.gain * (tx - zx), self.gain * (ty - zy)


#: The columns a replay plays, in order of preference: the command as the operator sent
#: it (before a command link), else as the robots got it.
REPLAYED = (("uhsent_x", "uhsent_y"), ("uh_x", "uh_y"))


class Replay:
    """u_h from a recorded samples.csv, held until the next sample, capped at ``vmax``
    (m/s; a file recorded under a higher limit is not played faster than this one's); zero
    after the recording ends. Open loop: z and q_r are ignored.

    It plays ``uhsent_x, uhsent_y`` (the command as sent) when the file has them, else
    ``uh_x, uh_y``: a trial recorded through a command link then replays through the same
    link delayed once, not twice."""

    def __init__(self, path: str | Path, vmax: float = math.inf) -> None:
        path = Path(path)
        self.vmax = float(vmax)
        try:
            with path.open(newline="") as f:
                reader = csv.reader(f)
                header = next(reader)
                pair = next((p for p in REPLAYED if set(p) <= set(header)), REPLAYED[-1])
                cols = [header.index(c) for c in ("t", *pair)]
                data = np.array([[float(r[c]) for c in cols] for r in reader if r])
        except (OSError, StopIteration, ValueError, IndexError) as exc:
            raise ScenarioError(
                "operator.file",
                [
                    Problem(
                        "operator.file",
                        str(path),
                        "cannot replay: expected a samples.csv with t and uhsent_x, "
                        f"uhsent_y or uh_x, uh_y ({exc})",
                    )
                ],
            ) from None
        if data.size == 0:
            data = np.zeros((0, 3))
        self.columns = pair
        self._t, self._u_h = data[:, 0], data[:, 1:3]

    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> tuple[float, float]:
        i = int(np.searchsorted(self._t, t + 1e-9, side="right")) - 1
        if i < 0 or i >= len(self._t) or t > self._t[-1] + 1e-9:
            return 0.0, 0.0
        return saturate(float(self._u_h[i, 0]), float(self._u_h[i, 1]), self.vmax)


class Idle:
    """No operator: u_h = 0."""

    def command(self, t: float, z: FloatArray, q_r: FloatArray) -> tuple[float, float]:
        return 0.0, 0.0


def model_of(op: Operator, dt: float, vmax: float, seed: int) -> OperatorModel:
    """The model that an ``[operator]`` table describes, at tick ``dt`` (s), with speed
    limit ``vmax`` (m/s) and ``seed``."""
    kw: dict[str, Any] = dict(
        gain=op.gain, vmax=vmax, dt=dt, reaction_delay=op.reaction_delay, lag=op.lag, seed=seed
    )
    if op.model == "proportional":
        return Proportional(noise=op.noise, **kw)
    if op.model == "precision":
        return Precision(lead=op.lead, neuromuscular=op.neuromuscular, remnant=op.remnant, **kw)
    if op.model == "waypoints":
        return Waypoints(op.points, op.reach, op.times, op.velocities, noise=op.noise, **kw)
    if op.model == "replay":
        assert op.file is not None  # checked by server.checks.check
        return Replay(op.file, vmax)
    return Idle()


def make_operator(scenario: Scenario) -> OperatorModel:
    """The model that ``[operator]`` describes."""
    op = scenario.operator
    return model_of(op, scenario.sim.dt, op.vmax, scenario.sim.seed)


def parse_spec(spec: str) -> dict[str, Any]:
    """``"proportional:gain=0.5,vmax=0.2"`` -> overrides of the ``[operator]`` table.

    Values are read as JSON where they parse (numbers, ``[[1, 2], [3, 4]]``), else kept as
    strings; commas inside brackets do not split.
    """
    import json

    name, _, rest = spec.partition(":")
    out: dict[str, Any] = {"model": name.strip()}
    for item in _split_top(rest):
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(
                "--operator",
                [
                    Problem(
                        "--operator",
                        spec,
                        f"expected MODEL:key=value,key=value, e.g. proportional:gain=0.5 "
                        f"(bad item {item!r})",
                    )
                ],
            )
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw.strip()
        out[key.strip()] = value
    return out


def with_operator(scenario: Scenario, spec: str | None) -> Scenario:
    """The scenario with ``[operator]`` replaced by a ``--operator`` spec, validated."""
    if not spec:
        return scenario
    fields = parse_spec(spec)
    data = scenario.model_dump(mode="json", exclude_none=True)
    data["operator"] = {**{"model": fields["model"]}, **{k: v for k, v in fields.items()}}
    keep = {
        k: v
        for k, v in scenario.operator.model_dump(exclude_none=True).items()
        if k in ("gain", "vmax") and k not in fields
    }
    data["operator"] = {**keep, **data["operator"]}
    return Scenario.parse(apply_overrides(data, {}), source="--operator")


def _split_top(text: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur)
    return [p for p in parts if p.strip()]


__all__ = [
    "REPLAYED",
    "Idle",
    "Operator",
    "OperatorModel",
    "Precision",
    "Proportional",
    "Replay",
    "Waypoints",
    "make_operator",
    "model_of",
    "parse_spec",
    "saturate",
    "with_operator",
]
