"""The layout of a sample: one tick of a trial as one row of floats.

A *sample* is what the simulation computes for a tick (``Simulation.step`` returns one), what
the runner hands to the recorder in batches, what the database stores (float64 blobs), what
``samples.csv`` holds one line of, and what the metrics and the figures read. A *frame* is
only what goes over the websocket (``server.broadcast``, ``server.protocol.Frame``).

:class:`RowLayout` is the one place that knows where each quantity sits in a row of a trial
with n robots. Without extras a row is ``8 + 4n`` floats::

    t | z_x z_y | uh_x uh_y | q1_x q1_y .. qn_x qn_y | xi1_x xi1_y .. xin_x xin_y | S_rob S_ch W

Optional groups (``extras``, in the order of :data:`EXTRAS`) go between xi and S_rob, so that
t, z, uh, q and xi keep their places and the energy balance stays the last three columns::

    ... | xi.. | [D] | [zshown_x zshown_y] | [uhsent_x uhsent_y] | [qr_x qr_y] | S_rob S_ch W

Every field is an index or a slice that reads one row (``row[L.z]``) and a block of rows
alike (``rows[..., L.z]``). The browser gets the same layout as column names (``hello``'s
``columns``, and the header of ``samples.csv``); :meth:`RowLayout.of_columns` reads a layout
back from them, and a trial stores its columns so that its blobs are read by its own layout.

Imports only numpy, so that ``export.CsvWriter``'s second process starts fast.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from server.scenario import Scenario

FloatArray = NDArray[np.float64]

#: Leading columns of a sample row, before q and xi.
HEAD = ("t", "z_x", "z_y", "uh_x", "uh_y")
#: Trailing columns: the energy balance.
TAIL = ("S_rob", "S_ch", "W")


#: The optional column groups, in the order they take in a row: the energy the links
#: removed (``D``, issue 11), the z the participant was shown (``zshown_x``, ``zshown_y``),
#: the command as the operator sent it, before the command link (``uhsent_x``,
#: ``uhsent_y``), the reference at the tick (``qr_x``, ``qr_y``; issue 12).
EXTRAS = ("D", "zshown", "uhsent", "qr")
#: The columns of each optional group.
EXTRA_COLUMNS: dict[str, tuple[str, ...]] = {
    "D": ("D",),
    "zshown": ("zshown_x", "zshown_y"),
    "uhsent": ("uhsent_x", "uhsent_y"),
    "qr": ("qr_x", "qr_y"),
}


#: Every subset of EXTRAS, each in EXTRAS' order (the layouts ``of_columns`` tries).
_SUBSETS = tuple(
    tuple(e for i, e in enumerate(EXTRAS) if k >> i & 1) for k in range(1 << len(EXTRAS))
)


@dataclass(frozen=True)
class RowLayout:
    """Where each quantity sits in a sample row of a trial with ``n`` robots.

    Parameters
    ----------
    n : number of robots (>= 1).
    extras : the optional groups the rows carry, a subset of :data:`EXTRAS` in that order.

    Attributes (indices and slices into a row)
    ------------------------------------------
    t : trial time of the tick (s).
    z : (z_x, z_y), mean position of the accessible robots (m).
    u_h : the operator command applied over the tick (m/s).
    q : q_1..q_n, x then y each (m).
    xi : xi_1..xi_n, x then y each.
    x : the robot state x = [q; xi], flattened as ``Simulation.state`` is.
    D : the energy the channel's links removed so far, in the units of S_ch, or None.
    zshown : (zshown_x, zshown_y), the z the participant was shown at the tick (m), or None.
    uhsent : (uhsent_x, uhsent_y), the command as the operator sent it at the tick, before
        the command link (m/s; u_h is what the robots got), or None.
    qr : (qr_x, qr_y), the reference at the tick (m), or None.
    S_rob, S_ch : the storages; W : the supply so far.
    """

    n: int
    extras: tuple[str, ...] = ()
    width: int = field(init=False)
    t: int = field(init=False)
    z: slice = field(init=False)
    u_h: slice = field(init=False)
    q: slice = field(init=False)
    xi: slice = field(init=False)
    x: slice = field(init=False)
    D: int | None = field(init=False)
    zshown: slice | None = field(init=False)
    uhsent: slice | None = field(init=False)
    qr: slice | None = field(init=False)
    S_rob: int = field(init=False)
    S_ch: int = field(init=False)
    W: int = field(init=False)

    def __post_init__(self) -> None:
        n = self.n
        if n < 1:
            raise ValueError(f"a sample row needs at least one robot, got n = {n}")
        extras = tuple(self.extras)
        object.__setattr__(self, "extras", extras)
        if any(e not in EXTRAS for e in extras) or list(extras) != sorted(
            set(extras), key=EXTRAS.index
        ):
            raise ValueError(
                f"a sample row's extras are a subset of {list(EXTRAS)} in that order, "
                f"each at most once, got {list(extras)}"
            )
        head = len(HEAD)
        at = head + 4 * n
        placed: dict[str, slice | None] = {}
        for group in EXTRAS:
            if group in extras:
                size = len(EXTRA_COLUMNS[group])
                placed[group] = slice(at, at + size)
                at += size
            else:
                placed[group] = None
        width = at + len(TAIL)
        d = placed["D"]
        for name, value in (
            ("width", width),
            ("t", 0),
            ("z", slice(1, 3)),
            ("u_h", slice(3, 5)),
            ("q", slice(head, head + 2 * n)),
            ("xi", slice(head + 2 * n, head + 4 * n)),
            ("x", slice(head, head + 4 * n)),
            ("D", None if d is None else d.start),
            ("zshown", placed["zshown"]),
            ("uhsent", placed["uhsent"]),
            ("qr", placed["qr"]),
            ("S_rob", width - 3),
            ("S_ch", width - 2),
            ("W", width - 1),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def of_width(cls, width: int) -> RowLayout:
        """The layout without extras of rows that are ``width`` floats wide (a file or a
        trial from before the extras, which did not store its columns). Raises ValueError
        if no robot count gives that width."""
        n, rest = divmod(width - len(HEAD) - len(TAIL), 4)
        if rest or n < 1:
            raise ValueError(
                f"a sample row is {len(HEAD) + len(TAIL)} + 4n floats wide (n robots), got {width}"
            )
        return cls(n)

    @classmethod
    def of_columns(cls, names: Sequence[str]) -> RowLayout:
        """The layout whose :meth:`columns` are ``names`` (a samples.csv header, a trial's
        stored columns, ``hello.columns``). Raises ValueError naming the first column that
        differs from the nearest layout when no layout has these columns."""
        names = list(names)
        fixed = len(HEAD) + len(TAIL)
        nearest: RowLayout | None = None
        for extras in _SUBSETS:
            size = sum(len(EXTRA_COLUMNS[e]) for e in extras)
            n, rest = divmod(len(names) - fixed - size, 4)
            if rest or n < 1:
                continue
            layout = cls(n, extras)
            if layout.columns() == names:
                return layout
            if nearest is None or _agree(layout, names) > _agree(nearest, names):
                nearest = layout
        if nearest is None:
            raise ValueError(
                f"sample columns: expected {list(HEAD)}, q1_x .. qn_y, xi1_x .. xin_y, the "
                f"extras among {list(EXTRAS)} in that order, then {list(TAIL)} "
                f"({fixed} + 4n columns plus the extras'), got {len(names)} columns"
            )
        want = nearest.columns()
        i = _agree(nearest, names)
        raise ValueError(
            f"sample columns: column {i + 1} is {names[i]!r}, expected {want[i]!r} "
            f"(the layout of {nearest.n} robots with extras {list(nearest.extras)}: "
            "t, z, uh, q, xi, the extras among "
            f"{list(EXTRAS)} in that order, then {list(TAIL)})"
        )

    @classmethod
    def for_scenario(cls, s: Scenario, live: bool = False) -> RowLayout:
        """The layout of a trial of scenario ``s``: ``D`` when its channel's link layer is
        active, ``zshown`` when its human links are, ``uhsent`` when its command link is; a
        live trial (``live``) carries the three always, since any link can be switched on
        while it runs. ``qr`` when its reference moves (``reference.motion`` is not
        ``"none"``; a live trial cannot start moving it, so live or not alike). Today's
        scenarios, run headless, keep the ``8 + 4n`` columns."""
        # Imported here: CsvWriter's process is numpy-only.
        from server.humanlinks import commands_active
        from server.links import active, human_active

        extras = []
        if live or active(s.channel):
            extras.append("D")
        if live or human_active(s.display):
            extras.append("zshown")
        if live or commands_active(s.display):
            extras.append("uhsent")
        if s.reference.motion != "none":
            extras.append("qr")
        return cls(s.robots.count, tuple(extras))

    def columns(self) -> list[str]:
        """The names of the columns (the header of ``samples.csv``; ids 1-based)."""
        q = [f"q{i}_{a}" for i in range(1, self.n + 1) for a in "xy"]
        xi = [f"xi{i}_{a}" for i in range(1, self.n + 1) for a in "xy"]
        extra = [c for e in self.extras for c in EXTRA_COLUMNS[e]]
        return [*HEAD, *q, *xi, *extra, *TAIL]

    def empty(self, ticks: int | None = None) -> FloatArray:
        """An uninitialised row, or block of ``ticks`` rows."""
        return np.empty(self.width if ticks is None else (ticks, self.width))

    def check(self, rows: FloatArray, what: str = "rows") -> None:
        """Raise ValueError unless ``rows`` is a block of rows of this layout."""
        if rows.ndim != 2 or rows.shape[1] != self.width:
            raise ValueError(
                f"{what}: expected shape (k, {self.width}) for {self.n} robots"
                f"{self._with()} ({self._call()}.columns()), got {rows.shape}"
            )

    def _with(self) -> str:
        return f" with {', '.join(self.extras)}" if self.extras else ""

    def _call(self) -> str:
        return f"RowLayout({self.n}, {self.extras!r})" if self.extras else f"RowLayout({self.n})"

    def positions(self, rows: FloatArray) -> FloatArray:
        """q of each row, shape (..., n, 2) (m): a view."""
        out: FloatArray = rows[..., self.q].reshape(*rows.shape[:-1], self.n, 2)
        return out

    def integrals(self, rows: FloatArray) -> FloatArray:
        """xi of each row, shape (..., n, 2): a view."""
        out: FloatArray = rows[..., self.xi].reshape(*rows.shape[:-1], self.n, 2)
        return out


def layout_of(rows: RowLayout | int) -> RowLayout:
    """A layout, or the layout without extras of ``rows`` robots (what readers of rows
    from before the extras, and callers that never have any, pass)."""
    return rows if isinstance(rows, RowLayout) else RowLayout(rows)


def _agree(layout: RowLayout, names: list[str]) -> int:
    """How many leading columns of ``names`` (as many as ``layout`` has) are ``layout``'s."""
    want = layout.columns()
    return next((i for i, name in enumerate(want) if names[i] != name), len(want))
