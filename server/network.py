"""The robot network: the graph as arrays, the gains, and the per-edge matrices.

Robots are 0-based inside arrays (row i-1 is robot i) and 1-based wherever a person reads
them. Each undirected edge e = (i, j) with i < j has two *half-edges*: side i (the lower id,
index e) and side j (index E + e), as docs/model.md fixes. ``partner`` maps a half-edge to the one
at the other end of its edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from server.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Network:
    """The graph, gains and formation of a scenario, as arrays.

    Attributes
    ----------
    n : int
        Number of robots.
    edges : array with shape (E, 2), int
        0-based robot indices, lower index first.
    a, b : arrays with shape (E,)
        Coupling gains a_ij, b_ij of each edge (1/s).
    accessible : array with shape (m,), int
        0-based indices of V_h.
    delta : array with shape (n,)
        delta_i: 1.0 for accessible robots, else 0.0.
    offsets : array with shape (n, 2)
        Formation offsets d_i (m).
    """

    n: int
    edges: IntArray
    a: FloatArray
    b: FloatArray
    accessible: IntArray
    delta: FloatArray
    offsets: FloatArray

    @classmethod
    def from_scenario(cls, s: Scenario) -> Network:
        n = s.robots.count
        pairs = [(min(i, j) - 1, max(i, j) - 1) for i, j in s.edge_list()]
        edges = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        acc = np.array(sorted(i - 1 for i in s.robots.accessible), dtype=np.int64)
        delta = np.zeros(n)
        delta[acc] = 1.0
        return cls(
            n=n,
            edges=edges,
            a=np.array(s.per_edge(s.graph.a)),
            b=np.array(s.per_edge(s.graph.b)),
            accessible=acc,
            delta=delta,
            offsets=np.array(s.offset_list(), dtype=np.float64).reshape(n, 2),
        )

    @property
    def m(self) -> int:
        """|V_h|, the number of accessible robots."""
        return len(self.accessible)

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    # Half-edges: index h < E is side i of edge h, h >= E is side j of edge h - E.

    @property
    def owner(self) -> IntArray:
        """Shape (2E,): the robot that holds each half-edge."""
        return np.concatenate([self.edges[:, 0], self.edges[:, 1]])

    @property
    def other(self) -> IntArray:
        """Shape (2E,): the robot at the far end of each half-edge."""
        return np.concatenate([self.edges[:, 1], self.edges[:, 0]])

    @property
    def partner(self) -> IntArray:
        """Shape (2E,): the half-edge at the far end (an involution)."""
        e = self.n_edges
        return np.concatenate([np.arange(e, 2 * e), np.arange(e)])

    def laplacian(self, weights: FloatArray) -> FloatArray:
        """Weighted graph Laplacian, shape (n, n), from per-edge weights of shape (E,)."""
        lap = np.zeros((self.n, self.n))
        i, j = self.edges[:, 0], self.edges[:, 1]
        np.add.at(lap, (i, j), -weights)
        np.add.at(lap, (j, i), -weights)
        np.add.at(lap, (i, i), weights)
        np.add.at(lap, (j, j), weights)
        return lap

    def direct_system(self) -> FloatArray:
        """The delay-free network without input, d[q; xi]/dt = F [q; xi], per axis.

        Shape (2n, 2n): F = [[-L_a, L_b], [-L_b, 0]] from eqs. xiorig/uriorig.
        """
        la, lb = self.laplacian(self.a), self.laplacian(self.b)
        z = np.zeros_like(la)
        return np.block([[-la, lb], [-lb, z]])
