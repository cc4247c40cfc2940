"""B of a tick (server/coupling.py): dense and sparse alike, and the rows it reads and
writes."""

from __future__ import annotations

import numpy as np
import pytest

from server import coupling
from server.network import Network
from server.scenario import Scenario


@pytest.mark.parametrize("kind", ["direct", "delayed", "scattering"])
def test_dense_and_sparse_b_are_the_same_numbers(kind: coupling.Kind) -> None:
    """The paper's six robots, half of the half-edges with a line: B dense (up to
    ``dense_limit`` rows) and sparse (above) hold the same entries."""
    net = Network.from_scenario(Scenario.parse({}))
    h = 2 * net.n_edges
    line_h = np.arange(h) % 2 == 0 if kind != "direct" else np.zeros(h, dtype=np.bool_)
    rows = 2 * net.n + (2 * h if line_h.any() else 0) + 1
    dense, none = coupling.operator(net, kind, 1.5, 0.01, line_h, rows, rows)
    assert none is None and dense is not None and dense.shape == (rows, rows)
    nothing, sparse = coupling.operator(net, kind, 1.5, 0.01, line_h, rows, rows - 1)
    assert nothing is None
    assert np.array_equal(sparse.toarray(), dense)


def test_b_carries_xi_sums_q_and_feeds_u_h() -> None:
    """Without couplings' rows in the way: xi carried over, the last row sum_i q_i, u_h into
    each accessible robot's velocity by delta_i; a line's messages are read from their
    rows."""
    s = Scenario.parse({})
    net = Network.from_scenario(s)
    n, h = net.n, 2 * net.n_edges
    line_h = np.ones(h, dtype=np.bool_)
    rows = 2 * n + 2 * h + 1
    b, _ = coupling.operator(net, "scattering", 1.5, 0.01, line_h, rows, rows)
    assert b is not None
    last = rows - 1
    assert np.array_equal(b[last, :n], np.ones(n)) and not b[last, n:].any()
    assert np.array_equal(b[:n, last], net.delta)
    # xi_i + h mu^xi: xi's own coefficient 1 plus the couplings' h-scaled part
    assert np.allclose(np.diag(b[n : 2 * n, n : 2 * n]), 1.0, atol=0.1)
    # with a line on every half-edge the velocity reads messages, never a neighbour's state
    for i in range(n):
        others = [j for j in range(n) if j != i]
        assert not b[i, others].any() and not b[i, [n + j for j in others]].any()
    assert b[:n, 2 * n : last].any()
