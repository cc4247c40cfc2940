"""How a live trial's stepping ended: one record, whichever process stepped it.

The runner (in the API process, or in a worker process: ``server.workerproc``) ends by
itself, or is stopped, or fails; :func:`end_of` reads what the trial's summary needs from
the simulation at that moment and closes the plant (real robots: zero, then release). A
worker that dies leaves no simulation to read: its trials end with :func:`lost` (the ticks
the API process last saw, the reason naming the worker). ``LiveTrial._on_end`` records any
of them the same way. Everything here pickles (a worker sends it over its pipe once).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from server.runner import EndReason, Timing
from server.simulation import Simulation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrialEnd:
    """The end of a trial's stepping."""

    reason: EndReason
    """``duration``, ``stop`` or ``error``."""
    ticks: int
    """Ticks stepped."""
    t: float
    """Trial time at the end (s)."""
    contacts: dict[str, Any] | None
    """``Contacts.as_dict()`` (None: unknown, the worker died)."""
    link_summary: dict[str, Any] | None
    """``Simulation.link_summary()`` (None: no link layer, or unknown)."""
    error: str | None
    """The repr of the exception that ended the tick (reason ``error``)."""
    timing: Timing | None
    """How the loop kept its deadlines (None: it never started)."""
    lost: str | None = None
    """Why the stepping stopped without an end of its own (its worker died): the trial is
    ``interrupted`` with this reason."""


def end_of(
    trial: str,
    sim: Simulation,
    reason: EndReason,
    error: BaseException | None,
    timing: Timing | None,
) -> TrialEnd:
    """The end of trial ``trial``'s stepping of ``sim`` now (the thread that stepped it);
    closes its plant."""
    contacts = sim.contacts().as_dict()
    summary = sim.link_summary()
    try:
        sim.plant.close()  # real robots: zero, then release the link
    except Exception:
        log.exception("trial %s: closing the plant failed", trial)
    return TrialEnd(
        reason=reason,
        ticks=sim.k,
        t=sim.t,
        contacts=contacts,
        link_summary=summary,
        error=None if error is None or reason != "error" else repr(error),
        timing=timing,
    )


def lost(ticks: int, dt: float, why: str, timing: Timing | None) -> TrialEnd:
    """The end of a trial whose stepping process is gone: ``ticks`` stepped as last seen."""
    return TrialEnd(
        reason="error",
        ticks=ticks,
        t=ticks * dt,
        contacts=None,
        link_summary=None,
        error=None,
        timing=timing,
        lost=why,
    )
