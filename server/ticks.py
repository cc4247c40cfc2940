"""What a real-time runner tells of its ticks (``server.runner``, and a worker's over its
pipe): the newest tick (:class:`Latest`), the links between two ticks
(:class:`LinkSnapshot`), how the ticks kept their deadlines (:class:`Timing`, from the
lateness histogram of ``LATENESS_BINS`` bins of ``LATENESS_BIN`` s), and the scheduling
priority the stepping thread got (:func:`raise_priority`)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from server.histogram import quantile

if TYPE_CHECKING:
    from server.lanes import LinkState
    from server.simulation import Simulation

FloatArray = NDArray[np.float64]

#: Lateness histogram: bins of this width (s) up to LATENESS_BINS bins, the last open-ended.
LATENESS_BIN = 10e-6
LATENESS_BINS = 10_000


@dataclass(frozen=True, slots=True)
class Latest:
    """The newest tick: its index, its sample row (``sim.layout``, never written again),
    the seq of the participant command applied and, under a display link, the tick the
    participant is shown (``Simulation.shown_tick``; None: this one)."""

    k: int
    row: FloatArray
    seq: int
    shown: int | None = None


@dataclass(frozen=True, slots=True)
class LinkSnapshot:
    """The channel's links between two ticks (``Runner.link_state``)."""

    state: LinkState
    """Each edge's link counters (m^2 before the paper's 1/m)."""
    active: bool
    """Whether the link layer is on."""
    dissipated: float
    """D so far (m^2 before 1/m)."""
    m: float
    """The network's m, the paper's 1/m."""

    @classmethod
    def of(cls, sim: Simulation) -> LinkSnapshot:
        ch = sim.channel
        return cls(ch.link_state(), ch.links_active, ch.dissipated, float(sim.network.m))


@dataclass(frozen=True)
class Timing:
    """How well the loop kept its deadlines so far (seconds)."""

    ticks: int
    overruns: int
    resyncs: int
    lateness_p50: float
    lateness_p99: float
    lateness_max: float
    priority: str
    """The runner thread's scheduling: ``fifo``, ``nice`` or ``normal`` (raise_priority)."""
    stale_share: float = 0.0
    """Share of the ticks a human drove whose command was stale (0.0 when none)."""
    human_ticks: int = 0
    """Ticks a human drove (the input said stale True or False)."""

    def as_dict(self) -> dict[str, float | int | str]:
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "resyncs": self.resyncs,
            "lateness_p50": self.lateness_p50,
            "lateness_p99": self.lateness_p99,
            "lateness_max": self.lateness_max,
            "priority": self.priority,
            "stale_share": self.stale_share,
            "human_ticks": self.human_ticks,
        }


def raise_priority() -> str:
    """Give the calling thread the scheduling priority a tick needs, as far as allowed.

    SCHED_FIFO (priority 10) when the process may (root, CAP_SYS_NICE or an rtprio limit):
    the woken runner then preempts ordinary work at once instead of waiting for a time
    slice, which on a busy machine removes nearly all the overruns at dt = 1 ms
    (docs/speed.md). The thread sleeps between ticks and stops catching up after ``RESYNC``,
    so it cannot hog a core. Otherwise a higher nice priority, otherwise nothing. Returns
    what it got: ``"fifo"``, ``"nice"`` or ``"normal"``.
    """
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # 0: this thread
        return "fifo"
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
        return "nice"
    except (AttributeError, OSError):
        return "normal"


def lateness_quantile(hist: list[int], total: int, p: float) -> float:
    """The p-quantile of the lateness histogram (s), at the upper edge of its bin."""
    return quantile(hist, total, p, LATENESS_BIN)
