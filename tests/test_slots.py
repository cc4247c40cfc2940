"""A trial's shared slot (server/slots.py): the tick and the command cross whole, a reader
never takes a half-written part (the sequence lock), and the block is unlinked once."""

from __future__ import annotations

import math
import threading
from multiprocessing import shared_memory
from typing import Any

import numpy as np
import pytest

import server.slots as slots_module
from server.runner import Latest
from server.slots import Slot


def test_the_tick_crosses_whole_with_the_shown_row() -> None:
    slot = Slot.create(4)
    try:
        other = Slot.attach(slot.name, 4)
        fresh = other.tick()
        assert fresh is not None and fresh.stepped == 0 and fresh.latest.k == 0
        assert fresh.latest.shown is None and fresh.shown_row is None and fresh.shown_at is None
        row = np.array([1.0, 2.0, 3.0, 4.0])
        other.put_tick(12, Latest(11, row, 5, 7), np.array([9.0, 8.0, 7.0, 6.0]), 2, 1)
        tick = slot.tick()
        assert tick is not None
        assert (tick.stepped, tick.latest.k, tick.latest.seq, tick.latest.shown) == (12, 11, 5, 7)
        assert tick.latest.row.tolist() == [1.0, 2.0, 3.0, 4.0]
        assert tick.shown_at == 7 and tick.shown_row is not None
        assert tick.shown_row.tolist() == [9.0, 8.0, 7.0, 6.0]
        assert (tick.overruns, tick.resyncs) == (2, 1)
        row[0] = 100.0  # a copy was taken, not a view
        assert tick.latest.row[0] == 1.0
        # No shown row held (older than the ring): the slot says so.
        other.put_tick(13, Latest(12, row, 5, None), None, 2, 1)
        later = slot.tick()
        assert later is not None and later.latest.shown is None and later.shown_row is None
        other.close()
        other.close()  # idempotent
    finally:
        slot.close()
    assert slot.closed and slot.tick() is None
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=slot.name)  # unlinked by its creator


def test_the_command_and_the_control_cross_whole() -> None:
    slot = Slot.create(3)
    try:
        assert slot.command() == ((0.0, 0.0, -1, -math.inf), "human")
        slot.put_command((0.5, -0.25, 9, 123.5), "model")
        assert slot.command() == ((0.5, -0.25, 9, 123.5), "model")
        slot.put_command((0.0, 0.0, 9, -math.inf), "zero")
        assert slot.command() == ((0.0, 0.0, 9, -math.inf), "zero")
    finally:
        slot.close()
    slot.put_command((1.0, 1.0, 1, 0.0), "human")  # closed: nothing written, no crash


def test_a_reader_never_takes_a_part_being_written(monkeypatch: pytest.MonkeyPatch) -> None:
    slot = Slot.create(2)
    try:
        ints = slot._ints
        ints[0] += 1  # a writer stopped halfway: the counter is odd
        monkeypatch.setattr(slots_module, "READ_TRIES", 50)
        with pytest.raises(RuntimeError, match="tick part stayed busy for 50 reads"):
            slot.tick()
        ints[0] += 1
        assert slot.tick() is not None
        ints[8] += 1
        with pytest.raises(RuntimeError, match="command stayed busy for 50 reads"):
            slot.command()
        ints[8] += 1
        # A counter that moved during the copy: the copy is thrown away and read again.
        calls = {"n": 0}
        real = slot._row

        class Moving(np.ndarray):
            def copy(self, *a: object, **k: object) -> np.ndarray:  # type: ignore[override]
                calls["n"] += 1
                if calls["n"] == 1:
                    ints[0] += 2  # a whole write happened meanwhile
                return np.asarray(real).copy()

        slot._row = real.view(Moving)
        slot.put_tick(1, Latest(0, np.array([1.0, 1.0]), -1), None, 0, 0)
        tick = slot.tick()
        assert tick is not None and calls["n"] == 2 and tick.stepped == 1
    finally:
        slot._row = slot._floats[3:5]
        slot.close()


def test_a_reader_against_a_writer_sees_only_whole_rows() -> None:
    width = 64
    slot = Slot.create(width)
    reader = Slot.attach(slot.name, width)
    stop = threading.Event()

    def write() -> None:
        k = 0
        while not stop.is_set():
            k += 1
            slot.put_tick(k + 1, Latest(k, np.full(width, float(k)), k), None, 0, 0)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        for _ in range(2000):
            tick = reader.tick()
            assert tick is not None
            k = tick.latest.k
            assert tick.stepped == k + 1 and tick.latest.seq == k
            assert bool((tick.latest.row == float(k)).all()), "a torn row"
    finally:
        stop.set()
        writer.join()
        reader.close()
        slot.close()


def test_bad_sizes_say_what_was_expected() -> None:
    with pytest.raises(ValueError, match="width >= 1 float, got 0"):
        Slot.create(0)
    slot = Slot.create(2)
    try:
        with pytest.raises(ValueError, match=r"at least \d+ bytes for rows of 400 floats"):
            Slot.attach(slot.name, 400)
    finally:
        slot.close()


def test_a_reader_waits_for_a_write_in_progress_to_finish() -> None:
    slot = Slot.create(1)  # the smallest row
    real = slot._ints

    class Busy:
        """The header, its counter ``part`` odd (a write in progress) at the first look."""

        def __init__(self, part: int) -> None:
            self.part, self.looks = part, 0

        def __getitem__(self, i: Any) -> Any:
            if i == self.part:
                self.looks += 1
                if self.looks == 1:
                    return real[i] + 1
            return real[i]

    try:
        for part in (0, 8):  # the tick's counter, the command's
            busy = Busy(part)
            slot._ints = busy  # type: ignore[assignment]
            got = slot.tick() if part == 0 else slot.command()  # read again, then taken
            slot._ints = real
            assert got is not None and busy.looks == 3
    finally:
        slot._ints = real
        slot.close()


def test_a_writer_stopped_halfway_leaves_the_reader_its_previous_copy() -> None:
    # A writer descheduled between its two counter writes (a loaded machine) must not fail
    # the reader: the worker ticks with the previous command, the fan-out sends the
    # previous tick. READ_TRIES is left as it is: the reader gives up waiting long before.
    slot = Slot.create(2)
    try:
        slot.put_tick(3, Latest(2, np.array([1.0, 2.0]), 4), None, 0, 0)
        slot.put_command((0.1, 0.2, 7, 50.0), "human")
        first, cmd = slot.tick(), slot.command()
        assert first is not None and cmd == ((0.1, 0.2, 7, 50.0), "human")
        ints = slot._ints
        ints[0] += 1  # the tick's writer stops halfway...
        slot._row[:] = [9.0, 9.0]  # ...having written part of a newer row
        ints[8] += 1  # and so does the command's
        slot._cmd[0] = 9.0
        held = slot.tick()
        assert held is first and held.latest.row.tolist() == [1.0, 2.0]
        assert slot.command() == ((0.1, 0.2, 7, 50.0), "human")
        ints[0] += 1  # both writers finish: the new parts are read
        ints[8] += 1
        later = slot.tick()
        assert later is not None and later.latest.row.tolist() == [9.0, 9.0]
        assert slot.command() == ((9.0, 0.2, 7, 50.0), "human")
    finally:
        slot.close()


def test_a_slot_dropped_unclosed_with_a_view_alive_raises_nothing() -> None:
    # Collected while a view is alive, its block cannot close its mapping: that must not
    # escape as an unraisable error at whatever the collector interrupted (pytest turns
    # one into a failure of an unrelated test).
    import gc
    from multiprocessing.shared_memory import SharedMemory

    slot = Slot.create(2)
    name, view = slot.name, slot._row
    del slot
    gc.collect()  # the block's __del__ ran with the view still exported
    assert view.shape == (2,)
    del view
    gc.collect()
    stale = SharedMemory(name=name)  # the name is still there: unlink it
    stale.close()
    stale.unlink()
