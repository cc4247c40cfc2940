"""K scenario variants stepped as one array: ``BatchSimulation.step(u_h)`` with u_h (K, 2).

Each row i of a batch equals what ``Simulation(scenarios[i]).step(u_h[i])`` returns, to
1e-12 (docs/model.md, "A batch of variants"). This first version steps K single
simulations behind the batch interface (correct, not fast); the vectorized core replaces
it behind the same names.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import Simulation

FloatArray = NDArray[np.float64]

__all__ = ["BatchRefused", "BatchSimulation", "batch_key", "refusal"]


class BatchRefused(ValueError):
    """The batch core cannot take these scenarios; the message names the key, its value
    and why."""


def refusal(scenario: Scenario) -> str | None:
    """Why the batch core cannot take this scenario at all (None: it can)."""
    if scenario.sim.plant != "kinematic":
        return (
            f"sim.plant = {scenario.sim.plant!r}: the contact plant steps one variant at a "
            "time (the batch core is kinematic only)"
        )
    return None


def batch_key(scenario: Scenario) -> tuple[object, ...]:
    """Scenarios with equal keys can share one BatchSimulation: the robot count, the tick
    period, the edge list and the row layout's extras."""
    return tuple(_key_parts(scenario))


def _key_parts(scenario: Scenario) -> list[tuple[str, object]]:
    """``batch_key``'s parts, each named by the scenario key it comes from."""
    layout = RowLayout.for_scenario(scenario)
    return [
        ("robots.count", scenario.robots.count),
        ("sim.dt", scenario.sim.dt),
        ("graph.edges", tuple(scenario.edge_list())),
        ("the row layout's extras", layout.extras),
    ]


class BatchSimulation:
    """K kinematic scenarios that share a ``batch_key``, stepped one tick at a time."""

    def __init__(self, scenarios: Sequence[Scenario]) -> None:
        scenarios = tuple(scenarios)
        if not scenarios:
            raise BatchRefused("scenarios: expected at least one scenario, got none")
        for i, s in enumerate(scenarios):
            why = refusal(s)
            if why is not None:
                raise BatchRefused(f"variant {i}: {why}")
        key0 = _key_parts(scenarios[0])
        for i, s in enumerate(scenarios[1:], start=1):
            key = _key_parts(s)
            if key != key0:
                name, want, got = next(
                    (a[0], a[1], b[1]) for a, b in zip(key0, key, strict=True) if a != b
                )
                raise BatchRefused(
                    f"variant {i}: {name} = {got!r}, variant 0 has {want!r}: one batch "
                    "shares the robot count, dt, the edges and the row layout"
                )
        self.scenarios = scenarios
        self._sims = [Simulation(s) for s in scenarios]
        first = self._sims[0]
        self.K = len(scenarios)
        self.n = first.n
        self.dt = first.dt
        self.k = 0
        self.layout: RowLayout = first.layout
        self.s0: FloatArray = np.array([sim.s0 for sim in self._sims])
        self._state = np.zeros((self.K, 2 * self.n, 2))
        self._z = np.zeros((self.K, 2))
        self._shown = np.zeros((self.K, 2))
        self._qr = np.zeros((self.K, 2))
        self._refresh()

    def _refresh(self) -> None:
        for i, sim in enumerate(self._sims):
            self._state[i] = sim.state
            self._z[i] = sim.z_view
            self._shown[i] = sim.shown_view
            self._qr[i] = sim.qr_view

    @property
    def state(self) -> FloatArray:
        """x = [q; xi] of each variant, shape (K, 2n, 2) (m)."""
        return self._state

    @property
    def z(self) -> FloatArray:
        """z of each variant, shape (K, 2) (m), read at once."""
        return self._z

    @property
    def shown(self) -> FloatArray:
        """The z each variant's operator is shown, shape (K, 2) (m)."""
        return self._shown

    @property
    def qr(self) -> FloatArray:
        """q_r of each variant at the current tick, shape (K, 2) (m)."""
        return self._qr

    def step(self, u_h: FloatArray, out: FloatArray | None = None) -> FloatArray:
        """Send u_h (K, 2) m/s for one tick; return the K rows of the tick applied, shape
        (K, layout.width) (written into ``out`` when given)."""
        u = np.asarray(u_h, dtype=np.float64)
        if u.shape != (self.K, 2):
            raise ValueError(f"u_h: expected shape ({self.K}, 2) (m/s), got {u.shape}")
        bad = np.flatnonzero(~np.isfinite(u).all(axis=1))
        if len(bad):
            i = int(bad[0])
            raise ValueError(
                f"u_h of variant {i} must be two finite numbers (m/s), got {u[i].tolist()}"
            )
        rows = np.empty((self.K, self.layout.width)) if out is None else out
        for i, sim in enumerate(self._sims):
            sim.step(u[i], rows[i])
        self.k += 1
        self._refresh()
        return rows

    def contacts(self) -> list[dict[str, object]]:
        return [sim.contacts().as_dict() for sim in self._sims]

    def link_summaries(self) -> list[dict[str, Any] | None]:
        return [sim.link_summary() for sim in self._sims]
