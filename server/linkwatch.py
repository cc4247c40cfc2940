"""Watching the links' passivity live: ``passivity`` events from successive observer snapshots.

The receiver keeps, per edge and direction, the time-domain passivity observer W_h (the
energy a direction was sent minus what it gave out, docs/links.md) and its minimum so far
(``Channel.link_state()``). An edge is *broken* while one of its two observers is below
``-BROKEN`` (rounding kept apart from a real deficit); it is *restored* once both are back at
or above 0. Between the two thresholds an edge keeps the flag it had, so that an observer
hovering near zero does not give an event pair every snapshot.

The live trial takes a snapshot at a modest rate (``LINKS_RATE``), not every tick. A dip that
starts and ends between two snapshots still counts: the observer's minimum has then gone
below ``-BROKEN`` (and below the previous snapshot's minimum), so the watch gives that dip's
``passivity`` event with the minimum as its value, and at once the ``passivity-restored`` if
the edge is back at >= 0. Two such dips between two snapshots count once.

:meth:`LinkWatch.look` also gives the links block of the observers' frames (``protocol.Links``)
from the same snapshot. Pure: arrays in, events out; no clock, no lock, no recorder
(``server.trial`` stores them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from server.runner import LinkSnapshot

FloatArray = NDArray[np.float64]

#: An observer below -BROKEN (energy, after 1/m as the snapshots given here) breaks its
#: edge; the observer is a difference of cumulative sums, so rounding alone leaves it a few
#: ulps off zero, never this far.
BROKEN = 1e-9
#: Snapshots a second the live trial takes (and sends to the console in its frames).
LINKS_RATE = 10.0

Kind = Literal["passivity", "passivity-restored"]


@dataclass(frozen=True)
class LinkEvent:
    """An edge's passivity broken (``passivity``) or back (``passivity-restored``).

    ``observer`` is the edge's lower observer at that moment (a ``passivity`` event found
    through the minimum: that minimum), ``t`` the trial time of the snapshot (s)."""

    kind: Kind
    edge: str
    observer: float
    t: float

    def data(self) -> dict[str, Any]:
        """The event's stored data (``events.data``)."""
        return {"edge": self.edge, "observer": self.observer, "t": self.t}


def edge_names(edges: Sequence[tuple[int, int]]) -> list[str]:
    """``"i-j"`` of each edge, ids 1-based as the scenario writes them."""
    return [f"{i}-{j}" for i, j in edges]


class LinkWatch:
    """The broken flag of each edge and the events of its changes.

    Parameters
    ----------
    edges : sequence of (i, j)
        The graph's edges, 1-based, in the order of the snapshots' rows.
    """

    def __init__(self, edges: Sequence[tuple[int, int]]) -> None:
        self.names = edge_names(edges)
        e = len(self.names)
        self.broken = np.zeros(e, dtype=bool)
        self._last_min = np.zeros(e)

    def update(self, observer: FloatArray, observer_min: FloatArray, t: float) -> list[LinkEvent]:
        """The events since the previous snapshot, edges in order.

        Parameters
        ----------
        observer, observer_min : arrays with shape (E, 2)
            W_h now and its minimum so far, each edge's two directions.
        t : float
            Trial time of the snapshot (s).
        """
        e = len(self.names)
        if observer.shape != (e, 2) or observer_min.shape != (e, 2):
            raise ValueError(
                f"observer snapshots: expected shape ({e}, 2) for {e} edges, got "
                f"{observer.shape} and {observer_min.shape}"
            )
        now = observer.min(axis=1)
        low = observer_min.min(axis=1)
        # A new minimum below the threshold: a dip, seen or not. (A minimum that rose was
        # reset by a live change of the links: it is the new baseline.)
        dipped = (low < -BROKEN) & (low < self._last_min)
        self._last_min = low
        was = self.broken
        # Breaks now: below the threshold, or a dip since the last snapshot.
        breaks = ~was & ((now < -BROKEN) | dipped)
        broken = was | breaks
        restored = broken & (now >= 0.0)
        self.broken = broken & ~restored
        events: list[LinkEvent] = []
        # Only the edges that changed are visited (a big network: a few of thousands).
        for h in np.flatnonzero(breaks | restored).tolist():
            name, w = self.names[h], float(now[h])
            if breaks[h]:
                value = w if w < -BROKEN else float(low[h])
                events.append(LinkEvent("passivity", name, value, t))
            if restored[h]:
                events.append(LinkEvent("passivity-restored", name, w, t))
        return events

    def look(self, snap: LinkSnapshot, t: float) -> tuple[dict[str, Any], list[LinkEvent]]:
        """The links block of the observers' frames (``protocol.Links``: the counters after
        the paper's 1/m, each edge's broken flag after this snapshot) and the events since
        the previous snapshot (:meth:`update`), from the snapshot at trial time ``t`` (s)."""
        state, m = snap.state, snap.m
        events = self.update(state.observer / m, state.observer_min / m, t)
        block = {
            "active": snap.active,
            "observer": state.observer / m,
            "emitted": state.emitted / m,
            "given": state.given / m,
            "lost": state.lost,
            "actions": state.actions,
            "broken": self.broken.tolist(),
            "dissipated": snap.dissipated / m,
        }
        return block, events
