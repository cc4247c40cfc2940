"""What a trial's fan-out delivered: the latency of its frames and how many each role got.

Measured in the API process (``server.broadcast``), per trial, and for the clients the
fan-out process has adopted in that process (``server.fanout``: its counts and latency bins
come back every ``server.fanoutproc.REPORT`` s):

- **frame latency**: seconds from a frame's encoding (one stamp per published tick, taken
  before its roles' frames are encoded) to the end of its websocket send, for every frame to
  every client, in a :class:`server.histogram.Histogram` of ``FRAME_LATENCY_BIN`` bins
  (one list increment per frame sent: no allocation); p50, p99 and max over the trial;
- **frames** offered to, sent to and dropped for the clients of each role (a frame is
  dropped when a newer one replaces it before it went out: ``Client.offer_frame``); a
  client that leaves keeps counting in its role's totals;
- **observer_frame_share**: the worst observer's share of its frames, sent / (sent +
  dropped), over every observer the trial had (1.0 when none). The frame still waiting in a
  client's slot is neither sent nor dropped: one not yet due to be counted.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, Protocol

from server.histogram import Histogram
from server.protocol import Role

#: Frame latency histogram: bins of this width (s), FRAME_LATENCY_BINS of them (the last,
#: from 1 s on, open-ended).
FRAME_LATENCY_BIN = 50e-6
FRAME_LATENCY_BINS = 20_000
ROLES: tuple[Role, ...] = ("participant", "observer", "experimenter")


class Counted(Protocol):
    """A client's frame counters (``server.broadcast.Client``)."""

    role: Role
    frames_offered: int
    frames_sent: int
    frames_dropped: int


def share(client: Counted) -> float | None:
    """The client's share of its frames: sent / (sent + dropped); None before any."""
    due = client.frames_sent + client.frames_dropped
    return client.frames_sent / due if due else None


class FrameStats:
    """One trial's frame latency and frame counts (event loop writes; any thread reads)."""

    def __init__(self) -> None:
        self.latency = Histogram(FRAME_LATENCY_BIN, FRAME_LATENCY_BINS)
        # Counters of the clients that left, per role: offered, sent, dropped.
        self._gone = {role: [0, 0, 0] for role in ROLES}
        self._worst_gone = 1.0
        #: Brings in what was counted elsewhere and not yet merged, before a reading (the
        #: fan-out process's ``server.fanout.Fanout.settle``; None: nothing is).
        self.settle: Callable[[], None] | None = None

    def sent(self, seconds: float) -> None:
        """A frame's send ended ``seconds`` after its encoding."""
        self.latency.add(seconds)

    def merge(self, bins: Iterable[tuple[int, int]], largest: float) -> None:
        """Frame latencies counted elsewhere (the fan-out process, ``server.fanout``): (bin,
        count) pairs in ``latency``'s bins, and the largest of them (s)."""
        latency, counts, n = self.latency, self.latency.counts, 0
        for b, count in bins:
            counts[b] += count
            n += count
        latency.total += n
        if largest > latency.largest:
            latency.largest = largest

    def left(self, client: Counted) -> None:
        """A client left: its counters join its role's totals."""
        gone = self._gone[client.role]
        gone[0] += client.frames_offered
        gone[1] += client.frames_sent
        gone[2] += client.frames_dropped
        if client.role == "observer":
            got = share(client)
            if got is not None and got < self._worst_gone:
                self._worst_gone = got

    def result(self, clients: Iterable[Counted]) -> dict[str, Any]:
        """The trial's frame numbers so far, ``clients`` being those still connected:
        ``frame_latency_p50``, ``_p99``, ``_max`` (s; None before a frame was sent),
        ``frames_sent``, ``frames_dropped`` (all roles), ``observer_frame_share`` and
        ``frames_by_role`` (role -> offered, sent, dropped). Off the event loop this first
        waits for the fan-out process's counts so far (``settle``)."""
        if self.settle is not None:
            self.settle()
        by_role = {role: list(counts) for role, counts in self._gone.items()}
        worst = self._worst_gone
        for c in tuple(clients):  # a copy: the event loop may add one meanwhile
            counts = by_role[c.role]
            counts[0] += c.frames_offered
            counts[1] += c.frames_sent
            counts[2] += c.frames_dropped
            if c.role == "observer":
                got = share(c)
                if got is not None and got < worst:
                    worst = got
        latency = self.latency
        return {
            "frame_latency_p50": latency.quantile(0.50),
            "frame_latency_p99": latency.quantile(0.99),
            "frame_latency_max": latency.largest if latency.total else None,
            "frames_sent": sum(c[1] for c in by_role.values()),
            "frames_dropped": sum(c[2] for c in by_role.values()),
            "observer_frame_share": worst,
            "frames_by_role": {
                role: {"offered": c[0], "sent": c[1], "dropped": c[2]}
                for role, c in by_role.items()
            },
        }
