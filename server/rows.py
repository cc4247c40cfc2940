"""The layout of a sample: one tick of a trial as one row of floats.

A *sample* is what the simulation computes for a tick (``Simulation.step`` returns one), what
the runner hands to the recorder in batches, what the database stores (float64 blobs), what
``samples.csv`` holds one line of, and what the metrics and the figures read. A *frame* is
only what goes over the websocket (``server.broadcast``, ``server.protocol.Frame``).

:class:`RowLayout` is the one place that knows where each quantity sits in a row of a trial
with n robots, ``8 + 4n`` floats::

    t | z_x z_y | uh_x uh_y | q1_x q1_y .. qn_x qn_y | xi1_x xi1_y .. xin_x xin_y | S_rob S_ch W

Every field is an index or a slice that reads one row (``row[L.z]``) and a block of rows
alike (``rows[..., L.z]``). The browser gets the same layout as column names (``hello``'s
``columns``, and the header of ``samples.csv``).

Imports only numpy, so that ``export.CsvWriter``'s second process starts fast.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Leading columns of a sample row, before q and xi.
HEAD = ("t", "z_x", "z_y", "uh_x", "uh_y")
#: Trailing columns: the energy balance.
TAIL = ("S_rob", "S_ch", "W")


@dataclass(frozen=True)
class RowLayout:
    """Where each quantity sits in a sample row of a trial with ``n`` robots.

    Attributes (indices and slices into a row)
    ------------------------------------------
    t : trial time of the tick (s).
    z : (z_x, z_y), mean position of the accessible robots (m).
    u_h : the operator command applied over the tick (m/s).
    q : q_1..q_n, x then y each (m).
    xi : xi_1..xi_n, x then y each.
    x : the robot state x = [q; xi], flattened as ``Simulation.state`` is.
    S_rob, S_ch : the storages; W : the supply so far.
    """

    n: int
    width: int = field(init=False)
    t: int = field(init=False)
    z: slice = field(init=False)
    u_h: slice = field(init=False)
    q: slice = field(init=False)
    xi: slice = field(init=False)
    x: slice = field(init=False)
    S_rob: int = field(init=False)
    S_ch: int = field(init=False)
    W: int = field(init=False)

    def __post_init__(self) -> None:
        n = self.n
        if n < 1:
            raise ValueError(f"a sample row needs at least one robot, got n = {n}")
        head = len(HEAD)
        width = head + 4 * n + len(TAIL)
        for name, value in (
            ("width", width),
            ("t", 0),
            ("z", slice(1, 3)),
            ("u_h", slice(3, 5)),
            ("q", slice(head, head + 2 * n)),
            ("xi", slice(head + 2 * n, head + 4 * n)),
            ("x", slice(head, head + 4 * n)),
            ("S_rob", width - 3),
            ("S_ch", width - 2),
            ("W", width - 1),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def of_width(cls, width: int) -> RowLayout:
        """The layout of rows that are ``width`` floats wide. Raises ValueError if no robot
        count gives that width."""
        n, rest = divmod(width - len(HEAD) - len(TAIL), 4)
        if rest or n < 1:
            raise ValueError(
                f"a sample row is {len(HEAD) + len(TAIL)} + 4n floats wide (n robots), got {width}"
            )
        return cls(n)

    def columns(self) -> list[str]:
        """The names of the columns (the header of ``samples.csv``; ids 1-based)."""
        q = [f"q{i}_{a}" for i in range(1, self.n + 1) for a in "xy"]
        xi = [f"xi{i}_{a}" for i in range(1, self.n + 1) for a in "xy"]
        return [*HEAD, *q, *xi, *TAIL]

    def empty(self, ticks: int | None = None) -> FloatArray:
        """An uninitialised row, or block of ``ticks`` rows."""
        return np.empty(self.width if ticks is None else (ticks, self.width))

    def check(self, rows: FloatArray, what: str = "rows") -> None:
        """Raise ValueError unless ``rows`` is a block of rows of this layout."""
        if rows.ndim != 2 or rows.shape[1] != self.width:
            raise ValueError(
                f"{what}: expected shape (k, {self.width}) for {self.n} robots "
                f"(RowLayout({self.n}).columns()), got {rows.shape}"
            )

    def positions(self, rows: FloatArray) -> FloatArray:
        """q of each row, shape (..., n, 2) (m): a view."""
        out: FloatArray = rows[..., self.q].reshape(*rows.shape[:-1], self.n, 2)
        return out

    def integrals(self, rows: FloatArray) -> FloatArray:
        """xi of each row, shape (..., n, 2): a view."""
        out: FloatArray = rows[..., self.xi].reshape(*rows.shape[:-1], self.n, 2)
        return out
