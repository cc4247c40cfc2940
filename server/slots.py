"""The shared-memory slot of one trial stepped in a worker process: what crosses the process
boundary every tick, without pickling and without a lock either side waits on.

Two parts, each with one writer and a *sequence lock* (a counter, odd while the part is
being written; a reader copies the part and takes the copy only if the counter was even
and unchanged across the copy, else reads again):

- **tick** (written by the worker's runner thread after every tick, read by the API
  process's event loop when a frame is due): ticks stepped, the newest tick's index, its
  sample row (``RowLayout.width`` floats), the seq of the command applied, the tick the
  participant is shown under a display link and that tick's row (``ShownRing.get``), the
  runner's overruns and resyncs;
- **command** (written by the API process whenever the participant's accepted command or
  the control changes, read by the worker before every tick): the
  :class:`server.command.CommandGate`'s raw command (u_h, seq, received on
  ``time.monotonic``, which every process of the machine shares) and the control
  (``server.steering.CONTROLS``).

Layout (native byte order): ``_INTS`` int64 header fields, then float64s: the command's
(uh_x, uh_y, received), the newest row, the shown row. The 8-byte fields are aligned, so
each is written and read whole; the counter's odd/even bracket orders the rest on the
total-store-order CPUs this runs on (x86-64; an ARM host would need fences).

The API process creates the block (:meth:`Slot.create`) and alone unlinks it
(:meth:`Slot.close`); a worker attaches (:meth:`Slot.attach`) and only closes its mapping.
Python 3.11 registers a block with the resource tracker in every process that attaches, but
a forkserver child shares its parent's tracker, whose registry is a set: the name is
registered once and unregistered once, by the unlink, so nothing leaks and nothing is
unlinked twice.
"""

from __future__ import annotations

import contextlib
import math
import threading
from multiprocessing.shared_memory import SharedMemory

import numpy as np
from numpy.typing import NDArray

from server.runner import Latest
from server.steering import CONTROLS, Control

FloatArray = NDArray[np.float64]

# The int64 header: its fields' indices.
_TICK_SEQ, _STEPPED, _K, _SEQ, _SHOWN, _SHOWN_AT, _OVERRUNS, _RESYNCS = range(8)
_TICK_END = 8
_CMD_SEQ, _CMD_CMDSEQ, _CMD_CONTROL = 8, 9, 10
_INTS = 16
#: The header's value for "none" (no shown tick: the newest is shown; no shown row).
_NONE = -(2**62)
#: Reads retried this often at most (a writer takes microseconds) before giving up.
READ_TRIES = 100_000
#: Reads retried before a reader that holds an earlier whole copy takes that one instead. A
#: writer that is running finishes within a few reads; one still busy after these was
#: descheduled halfway (a loaded machine, or its GIL taken by another thread) and may stay
#: so for tens of milliseconds: the worker then ticks with the previous command (its
#: ``received`` time still says how old it is), the fan-out sends the previous tick.
BUSY_TRIES = 100


class _Block(SharedMemory):
    """A ``SharedMemory`` whose collection never raises: one collected while a view into it
    is still alive (a slot dropped without ``close``) cannot close its mapping then, and
    Python 3.11's ``__del__`` lets that ``BufferError`` escape as an unraisable error at
    whatever code the collector interrupted; the mapping goes with its last view instead."""

    def __del__(self) -> None:
        with contextlib.suppress(OSError, BufferError):
            self.close()


class Slot:
    """One trial's shared block (see the module docstring).

    Parameters
    ----------
    shm : SharedMemory
    width : int
        Floats per sample row (``RowLayout.width``).
    owner : bool
        Whether this process created the block (and unlinks it on close).
    """

    def __init__(self, shm: SharedMemory, width: int, owner: bool) -> None:
        self.width = width
        self.name = shm.name
        self._shm: SharedMemory | None = shm
        self._owner = owner
        # Single fields through memoryviews (a Python int or float per access, far cheaper
        # than numpy scalars); the rows through numpy views.
        buf = shm.buf
        assert buf is not None  # an open block
        self._ints = buf[: _INTS * 8].cast("q")
        self._cmd = buf[_INTS * 8 : _INTS * 8 + 24].cast("d")
        floats = 3 + 2 * width
        self._floats: FloatArray = np.ndarray((floats,), np.float64, shm.buf, _INTS * 8)
        self._row = self._floats[3 : 3 + width]
        self._shown_row = self._floats[3 + width :]
        # Readers and writers of this process against close(): a view into a block that is
        # gone would read freed memory.
        self._lock = threading.Lock()
        self._closed = False
        # The newest whole copies this process read (BUSY_TRIES).
        self._last_tick: Tick | None = None
        self._last_command: tuple[tuple[float, float, int, float], Control] | None = None

    @staticmethod
    def size(width: int) -> int:
        return _INTS * 8 + (3 + 2 * width) * 8

    @classmethod
    def create(cls, width: int) -> Slot:
        """A new block for rows of ``width`` floats: no tick, no command, human control."""
        if width < 1:
            raise ValueError(f"a slot needs rows of width >= 1 float, got {width}")
        slot = cls(_Block(create=True, size=cls.size(width)), width, owner=True)
        for i in range(_INTS):
            slot._ints[i] = 0
        slot._ints[_SHOWN] = slot._ints[_SHOWN_AT] = _NONE
        slot._ints[_CMD_CMDSEQ] = -1
        slot._floats[:] = 0.0
        slot._cmd[2] = -math.inf
        return slot

    @classmethod
    def attach(cls, name: str, width: int) -> Slot:
        """The block ``name`` made by :meth:`create` (a worker process)."""
        shm = _Block(name=name)
        if shm.size < cls.size(width):
            shm.close()
            raise ValueError(
                f"slot {name}: expected at least {cls.size(width)} bytes for rows of {width} "
                f"floats, got {shm.size}"
            )
        return cls(shm, width, owner=False)

    def close(self) -> None:
        """Release this process's mapping; the creator also unlinks the block. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            shm, self._shm = self._shm, None
            # Drop every view first: a mapping with exported buffers cannot close.
            self._ints.release()
            self._cmd.release()
            del self._ints, self._cmd, self._floats, self._row, self._shown_row
        if shm is not None:
            shm.close()
            if self._owner:
                shm.unlink()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- the tick (worker writes, API reads) -------------------------------------------------

    def put_tick(
        self,
        stepped: int,
        latest: Latest,
        shown_row: FloatArray | None,
        overruns: int,
        resyncs: int,
    ) -> None:
        """After a tick (the worker's runner thread): ticks stepped, the newest tick, the row
        of the tick shown (None: not held, or no display link)."""
        ints = self._ints
        c = ints[_TICK_SEQ]
        ints[_TICK_SEQ] = c + 1
        ints[_STEPPED] = stepped
        ints[_K] = latest.k
        ints[_SEQ] = latest.seq
        ints[_SHOWN] = _NONE if latest.shown is None else latest.shown
        self._row[:] = latest.row
        if shown_row is None:
            ints[_SHOWN_AT] = _NONE
        else:
            self._shown_row[:] = shown_row
            ints[_SHOWN_AT] = _NONE if latest.shown is None else latest.shown
        ints[_OVERRUNS] = overruns
        ints[_RESYNCS] = resyncs
        ints[_TICK_SEQ] = c + 2

    def tick(self) -> Tick | None:
        """A consistent copy of the tick part (any thread); None once closed. While the
        writer is stopped halfway, the previous copy read here (see ``BUSY_TRIES``)."""
        with self._lock:
            if self._closed:
                return None
            ints = self._ints
            for tries in range(READ_TRIES):
                if tries >= BUSY_TRIES and self._last_tick is not None:
                    return self._last_tick
                c = ints[_TICK_SEQ]
                if c & 1:
                    continue
                stepped, k, seq, shown, shown_at, overruns, resyncs = ints[_STEPPED:_TICK_END]
                row = self._row.copy()
                shown_row = self._shown_row.copy() if shown_at != _NONE else None
                if ints[_TICK_SEQ] == c:
                    self._last_tick = Tick(
                        stepped=stepped,
                        latest=Latest(k, row, seq, None if shown == _NONE else shown),
                        shown_at=None if shown_at == _NONE else shown_at,
                        shown_row=shown_row,
                        overruns=overruns,
                        resyncs=resyncs,
                    )
                    return self._last_tick
        raise RuntimeError(f"slot {self.name}: the tick part stayed busy for {READ_TRIES} reads")

    # -- the command (API writes, worker reads) ----------------------------------------------

    def put_command(self, cmd: tuple[float, float, int, float], control: Control) -> None:
        """The participant's accepted command, raw (``CommandGate.command``), and the control
        (API process, any thread: one writer at a time, under this slot's lock)."""
        with self._lock:
            if self._closed:
                return
            ints, floats = self._ints, self._cmd
            c = ints[_CMD_SEQ]
            ints[_CMD_SEQ] = c + 1
            floats[0], floats[1], floats[2] = cmd[0], cmd[1], cmd[3]
            ints[_CMD_CMDSEQ] = cmd[2]
            ints[_CMD_CONTROL] = CONTROLS.index(control)
            ints[_CMD_SEQ] = c + 2

    def command(self) -> tuple[tuple[float, float, int, float], Control]:
        """A consistent copy of the command part: the raw command and the control (the
        worker's runner thread, before each tick). While the writer is stopped halfway, the
        previous copy read here (see ``BUSY_TRIES``)."""
        ints, floats = self._ints, self._cmd
        for tries in range(READ_TRIES):
            if tries >= BUSY_TRIES and self._last_command is not None:
                return self._last_command
            c = ints[_CMD_SEQ]
            if c & 1:
                continue
            uh_x, uh_y, received = floats[0], floats[1], floats[2]
            seq, control = ints[_CMD_CMDSEQ], ints[_CMD_CONTROL]
            if ints[_CMD_SEQ] == c:
                self._last_command = (uh_x, uh_y, seq, received), CONTROLS[control]
                return self._last_command
        raise RuntimeError(f"slot {self.name}: the command stayed busy for {READ_TRIES} reads")


class Tick:
    """A copy of a slot's tick part."""

    __slots__ = ("latest", "overruns", "resyncs", "shown_at", "shown_row", "stepped")

    def __init__(
        self,
        stepped: int,
        latest: Latest,
        shown_at: int | None,
        shown_row: FloatArray | None,
        overruns: int,
        resyncs: int,
    ) -> None:
        self.stepped = stepped
        """Ticks stepped (the index of the next tick)."""
        self.latest = latest
        self.shown_at = shown_at
        """The tick whose row ``shown_row`` is (None: none held)."""
        self.shown_row = shown_row
        self.overruns = overruns
        self.resyncs = resyncs
