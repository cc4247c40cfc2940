"""When the API process's garbage collector may walk the live trials' objects: not while a
trial holds a place.

A full collection (the oldest generation) walks every object the collector tracks. With 20
trials and their 120 clients it took 32-38 ms in one loop turn, and every trial's frames due
meanwhile went late or were skipped: the last frames a participant missed at K = 20 were
those (docs/server.md, "Round 20: the participants' frames"). ``hrn serve`` freezes what it
built at start-up (``server.api.commands``), but the trials, their clients and their sockets
are built later.

So while any trial holds a place (running, paused or connecting), :meth:`Collector.look`
freezes every `FREEZE_EVERY` s what has lived so far (``gc.freeze``: out of every later
collection's walk; the call itself moves lists, it walks nothing). Young objects are still
collected as before, by the collections of the younger generations and by full ones of
what is not frozen. Once no trial holds a place the frozen objects are unfrozen and
collected in one full collection, then frozen again: what the ended trials left in cycles is
reclaimed while nothing is served. A server that never goes idle keeps those cycles until
it does.
"""

from __future__ import annotations

import asyncio
import gc
from collections.abc import Callable
from typing import Literal, Protocol

#: How often (s) the event loop looks whether a trial holds a place.
FREEZE_EVERY = 1.0

Look = Literal["freeze", "collect", "idle"]


class Gc(Protocol):
    """What of ``gc`` the collector calls (a test passes a recorder)."""

    def freeze(self) -> None: ...
    def unfreeze(self) -> None: ...
    def collect(self) -> int: ...


class Collector:
    """The freeze-while-busy rule, called on the event loop (:meth:`run`) or by hand."""

    def __init__(self, collector: Gc | None = None) -> None:
        self._gc: Gc = gc if collector is None else collector
        #: Frozen since the last idle collection: what it froze may hold a trial's cycles.
        self._held = False
        #: Objects the last idle collection found unreachable (``gc.collect``'s count).
        self.reclaimed = 0

    def look(self, busy: bool) -> Look:
        """Freeze while ``busy`` (a trial holds a place); the first look after, collect."""
        if busy:
            self._gc.freeze()
            self._held = True
            return "freeze"
        if not self._held:
            return "idle"
        self._gc.unfreeze()
        self.reclaimed = self._gc.collect()
        self._gc.freeze()  # start-up's objects, and what survived, stay out of the walk
        self._held = False
        return "collect"

    async def run(self, busy: Callable[[], bool], every: float = FREEZE_EVERY) -> None:
        """Look every ``every`` s, until cancelled."""
        while True:
            await asyncio.sleep(every)
            self.look(busy())
