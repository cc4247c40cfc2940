"""The numpy batch channel's delay lines (server/batchlines.py)."""

from __future__ import annotations

import numpy as np
import pytest

from server.batchlines import Lines


# Uniform lines of an even length too: a ring walked two slots a tick would then miss half
# its slots.
@pytest.mark.parametrize(
    "ticks", [[3, 3, 3, 3], [1, 2, 5, 3, 5, 1, 4], [7], [1, 1, 2], [2, 2, 2], [4]]
)
def test_each_line_gives_what_was_sent_its_own_length_ago(ticks: list[int]) -> None:
    d = np.array(ticks, dtype=np.int64)
    history = np.arange(len(d), dtype=np.float64) - 100.0
    lines = Lines(d, history, (len(d),))
    assert lines.uniform == (len(set(ticks)) == 1)
    out = np.zeros(len(d))
    for t in range(20):
        lines.read(out)
        want = np.where(t < d, history, 10.0 * (t - d) + np.arange(len(d)))
        np.testing.assert_array_equal(out, want)
        lines.write(10.0 * t + np.arange(len(d), dtype=np.float64))


def test_uniform_lines_are_read_and_rewritten_in_place() -> None:
    lines = Lines(np.full(6, 2, dtype=np.int64), np.full(6, -1.0), (2, 3))
    for t in range(6):
        slot = lines.slot()
        assert slot.shape == (2, 3)
        want = -1.0 if t < 2 else float(t - 2)
        np.testing.assert_array_equal(slot, np.full((2, 3), want))
        slot[:] = float(t)
        lines.advance()


def test_no_line_is_a_line_of_one_slot_nobody_needs() -> None:
    lines = Lines(np.array([0, 2], dtype=np.int64), np.array([5.0, 6.0]), (2,))
    out = np.zeros(2)
    for t in range(4):
        lines.read(out)
        assert out[1] == (6.0 if t < 2 else t - 2)
        lines.write(np.array([float(t), float(t)]))


def test_uniform_lines_are_rewritten_from_the_emitted_messages_by_partner() -> None:
    """``write_from``: the slot just read gets what each half-edge's partner emitted
    (``ring_write``), read again two ticks later from a ring of two slots."""
    from server.batchkernel import ring_write

    partner = np.array([1, 0, 2], dtype=np.int64)
    shape = (2, 3, 2, 1)
    lines = Lines(np.full(12, 2, dtype=np.int64), np.full(12, -1.0), shape)
    out = np.zeros(12)
    sent: list[np.ndarray] = []
    for t in range(7):
        lines.read(out)
        want = np.full(shape, -1.0) if t < 2 else sent[t - 2][:, partner]
        np.testing.assert_array_equal(out.reshape(shape), want)
        sent.append(np.arange(12.0).reshape(shape) + 100.0 * t)
        lines.write_from(sent[-1], partner, {"ring_write": ring_write})
