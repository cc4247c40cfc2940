"""The channel at its edges: the blocks of a half-edge without a line, the dense/sparse
boundary, the full error messages, a moving reference over lines of unequal length, and
the hand-over to the link layer from lines of unequal length (server/channel.py)."""

from __future__ import annotations

import numpy as np
import pytest

from server.channel import edge_blocks


@pytest.mark.parametrize("kind", ["direct", "delayed", "scattering"])
def test_a_half_edge_without_a_line_sends_nothing(kind: str) -> None:
    a, b = np.array([0.5, 2.0]), np.array([0.2, 0.3])
    gx, gs, mx, ms = edge_blocks(kind, a, b, 1.5, True, False)  # type: ignore[arg-type]
    gain = 0.5 if kind == "scattering" else 1.0
    m = np.array([[[0.5, -0.2], [0.2, 0.0]], [[2.0, -0.3], [0.3, 0.0]]])  # [[a, -b], [b, 0]]
    np.testing.assert_array_equal(gx, -gain * m)
    np.testing.assert_array_equal(gs, gain * m)
    np.testing.assert_array_equal(mx, np.zeros((2, 2, 2)))
    np.testing.assert_array_equal(ms, np.zeros((2, 2, 2)))
