"""Operator models: scripted stand-ins for the human in headless runs and tests.

Every model sees only what the paper's operator sees, z and q_r (docs/model.md), never the
individual robots. A model is called once per tick with the tick's time and z and returns
u_h (m/s). Models are deterministic for a given seed.

``proportional``: u_h = sat_vmax(K (q_r - z)), the paper's input-strictly-passive operator,
with optional reaction delay (it sees z(t - tau_h)), first-order lag and seeded noise.
``waypoints``: the same law aimed at a list of targets in turn, then q_r.
``replay``: the u_h columns of a recorded samples.csv, held between samples.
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

FloatArray = NDArray[np.float64]


class OperatorModel(Protocol):
    def command(self, t: float, z: FloatArray) -> tuple[float, float]:
        """u_h (m/s) for the tick at time t (s), given z (m, shape (2,))."""
        ...


class Proportional:
    """u_h = sat_vmax(K (target - z(t - tau_h)) + noise), then a first-order lag.

    Parameters
    ----------
    q_r : array with shape (2,)
        The operator's desired position (m).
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
        q_r: Sequence[float],
        gain: float,
        vmax: float,
        dt: float,
        reaction_delay: float = 0.0,
        lag: float = 0.0,
        noise: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.target = (float(q_r[0]), float(q_r[1]))
        self.gain, self.vmax = float(gain), float(vmax)
        self._delay = round(reaction_delay / dt)
        self._seen: deque[tuple[float, float]] = deque(maxlen=self._delay + 1)
        self._alpha = 1.0 if lag <= 0 else 1.0 - math.exp(-dt / lag)
        self._u_h = (0.0, 0.0)
        self._noise = float(noise)
        self._rng = np.random.default_rng(seed)

    def perceived(self, z: FloatArray) -> tuple[float, float]:
        """z as the operator sees it now: tau_h old (the first sample before that)."""
        self._seen.append((float(z[0]), float(z[1])))
        return self._seen[0]

    def law(self, z: tuple[float, float]) -> tuple[float, float]:
        return self.gain * (self.target[0] - z[0]), self.gain * (self.target[1] - z[1])

    def command(self, t: float, z: FloatArray) -> tuple[float, float]:
        vx, vy = self.law(self.perceived(z))
        if self._noise > 0:
            nx, ny = self._rng.normal(0.0, self._noise, 2)
            vx, vy = vx + float(nx), vy + float(ny)
        vx, vy = saturate(vx, vy, self.vmax)
        a = self._alpha
        self._u_h = (self._u_h[0] + a * (vx - self._u_h[0]), self._u_h[1] + a * (vy - self._u_h[1]))
        return self._u_h


class Waypoints(Proportional):
    """The proportional law aimed at ``points`` in turn, then at q_r.

    A target counts as reached when the perceived z is within ``reach`` (m) of it; with
    ``times``, point i becomes the target at times[i] (s) instead, and q_r once the last
    point is reached. With ``velocities`` (rows [t, vx, vy]) the model plays that velocity
    script instead (open loop, still capped at vmax, delayed and lagged like the law).
    """

    def __init__(
        self,
        q_r: Sequence[float],
        points: Sequence[Sequence[float]],
        reach: float,
        times: Sequence[float] | None = None,
        velocities: Sequence[Sequence[float]] = (),
        **kw: Any,
    ) -> None:
        super().__init__(q_r, **kw)
        self.targets = [(float(p[0]), float(p[1])) for p in points] + [self.target]
        self.times = None if times is None else [float(t) for t in times]
        self.script = [(float(t), float(vx), float(vy)) for t, vx, vy in velocities]
        self.index = 0
        self.reach = float(reach)
        self._t = 0.0

    def command(self, t: float, z: FloatArray) -> tuple[float, float]:
        self._t = t
        return super().command(t, z)

    def law(self, z: tuple[float, float]) -> tuple[float, float]:
        if self.script:
            v = (0.0, 0.0)
            for ts, vx, vy in self.script:
                if ts > self._t + 1e-9:
                    break
                v = (vx, vy)
            return v
        last = len(self.targets) - 1
        while self.index < last:
            if self.times is not None and self.index + 1 < last:
                if self._t + 1e-9 < self.times[self.index + 1]:
                    break
            else:
                tx, ty = self.targets[self.index]
                if math.hypot(tx - z[0], ty - z[1]) > self.reach:
                    break
            self.index += 1
        tx, ty = self.targets[self.index]
        return self.gain * (tx - z[0]), self.gain * (ty - z[1])


class Replay:
    """u_h from a recorded samples.csv (columns t, uh_x, uh_y), held until the next sample;
    zero after the recording ends. Open loop: z is ignored."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        try:
            with path.open(newline="") as f:
                reader = csv.reader(f)
                header = next(reader)
                cols = [header.index(c) for c in ("t", "uh_x", "uh_y")]
                data = np.array([[float(r[c]) for c in cols] for r in reader if r])
        except (OSError, StopIteration, ValueError) as exc:
            raise ScenarioError(
                "operator.file",
                [
                    Problem(
                        "operator.file",
                        str(path),
                        f"cannot replay: expected a samples.csv with t, uh_x, uh_y ({exc})",
                    )
                ],
            ) from None
        if data.size == 0:
            data = np.zeros((0, 3))
        self._t, self._u_h = data[:, 0], data[:, 1:3]

    def command(self, t: float, z: FloatArray) -> tuple[float, float]:
        i = int(np.searchsorted(self._t, t + 1e-9, side="right")) - 1
        if i < 0 or i >= len(self._t) or t > self._t[-1] + 1e-9:
            return 0.0, 0.0
        return float(self._u_h[i, 0]), float(self._u_h[i, 1])


class Idle:
    """No operator: u_h = 0."""

    def command(self, t: float, z: FloatArray) -> tuple[float, float]:
        return 0.0, 0.0


def make_operator(scenario: Scenario) -> OperatorModel:
    """The model that ``[operator]`` describes."""
    op, dt = scenario.operator, scenario.sim.dt
    q_r = scenario.reference.position
    kw: dict[str, Any] = dict(
        gain=op.gain,
        vmax=op.vmax,
        dt=dt,
        reaction_delay=op.reaction_delay,
        lag=op.lag,
        noise=op.noise,
        seed=scenario.sim.seed,
    )
    if op.model == "proportional":
        return Proportional(q_r, **kw)
    if op.model == "waypoints":
        return Waypoints(q_r, op.points, op.reach, op.times, op.velocities, **kw)
    if op.model == "replay":
        assert op.file is not None  # checked by server.checks.check
        return Replay(op.file)
    return Idle()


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
    "Idle",
    "Operator",
    "OperatorModel",
    "Proportional",
    "Replay",
    "Waypoints",
    "make_operator",
    "parse_spec",
    "saturate",
    "with_operator",
]


# -- stand-in for helper O's shared discrete transfer (op-models); replaced at the merge ----


from dataclasses import dataclass as _dataclass  # noqa: E402


@_dataclass(frozen=True)
class Discrete:
    """u[k] = sum b[i] e[k-d-i] - sum_{i>=1} a[i] u[k-i], per axis."""

    b: tuple[float, ...]
    a: tuple[float, ...]
    delay: int


def transfer(
    model: str,
    dt: float,
    gain: float,
    reaction_delay: float,
    lag: float,
    lead: float = 0.0,
    neuromuscular: float = 0.0,
) -> Discrete:
    """The discrete transfer of an operator model (stand-in: lag and neuromuscular poles
    by exp(-h/T), the lead as a first difference)."""
    d = round(reaction_delay / dt)
    al = 1.0 if lag <= 0 else 1.0 - math.exp(-dt / lag)
    an = 1.0 if neuromuscular <= 0 else 1.0 - math.exp(-dt / neuromuscular)
    b = np.array([gain * al])
    if model == "precision":
        b = np.convolve(b, [1.0 + lead / dt, -lead / dt])
        b = b * an
        a = np.convolve([1.0, -(1.0 - al)], [1.0, -(1.0 - an)])
    else:
        a = np.array([1.0, -(1.0 - al)])
    return Discrete(tuple(float(x) for x in b), tuple(float(x) for x in a), d)


def respond(d: Discrete, e: FloatArray) -> FloatArray:
    """u (N, 2) of the transfer to e (N, 2), zero initial state."""
    from scipy.signal import lfilter

    e = np.asarray(e, dtype=np.float64)
    shifted = np.zeros_like(e)
    if d.delay < len(e):
        shifted[d.delay :] = e[: len(e) - d.delay]
    out: FloatArray = lfilter(np.asarray(d.b), np.asarray(d.a), shifted, axis=0)
    return out
