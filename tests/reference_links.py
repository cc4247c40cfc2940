"""A slow, obvious implementation of docs/model.md, "Receiving over a link", to check the
vectorised ``server.receiver`` against: one Python object per lane, the messages in flight a
plain list (no ring), every rule written out with ``if``s, in the order the page states them.

Also a stand-in for ``server.links.Schedule`` built from arrays (``Arrivals``), so that the
receiver is tested on schedules chosen here, independently of how the link models draw them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LOST, UNSENT = -1, 0
SLACK = 1e-12


@dataclass
class Message:
    sigma: int  # send tick
    arrive: int  # arrival tick
    time: float  # arrival time within the arrival tick (s)
    m: FloatArray  # (2, 2)
    e: float
    esent: float  # the sender's cumulative emitted energy, this wave included


@dataclass
class Lane:
    """One receiving half-edge."""

    policy: str
    scaling: bool
    tdpa: bool
    c: FloatArray
    dt: float
    energetic: bool
    flight: list[Message] = field(default_factory=list)
    sigma_used: float = -math.inf
    m_prev: FloatArray | None = None
    e_prev: float = 0.0
    esent: float = 0.0
    seen: float = 0.0
    emitted: float = 0.0
    given: float = 0.0
    reservoir: float = 0.0
    observer: float = 0.0
    observer_min: float = 0.0
    dissipated: float = 0.0
    sent: int = 0
    lost: int = 0
    dropped: int = 0
    held: int = 0
    actions: int = 0

    def energy(self, m: FloatArray) -> float:
        if not self.energetic:
            return 0.0
        return 0.5 * self.dt * float(((m - self.c) ** 2).sum())

    def preload(self, k: int, msgs: list[FloatArray]) -> None:
        """Messages in flight before tick k, oldest first, one a tick from k on."""
        d = len(msgs)
        for i, m in enumerate(msgs):
            e = self.energy(m)
            self.esent += e
            self.flight.append(Message(k + i - d, k + i, 0.0, m.copy(), e, self.esent))
        self.sigma_used = k - d - 1
        self.m_prev = msgs[0].copy()
        self.e_prev = self.energy(msgs[0])

    def receive(self, k: int) -> FloatArray:
        here = [msg for msg in self.flight if msg.arrive == k]
        self.flight = [msg for msg in self.flight if msg.arrive != k]
        for msg in here:
            self.seen = max(self.seen, msg.esent)
        cand: Message | None = None
        if here:
            if self.scaling:
                cand = max(here, key=lambda msg: msg.sigma)
            else:  # the last to arrive; the later sent on a tie
                cand = max(here, key=lambda msg: (msg.time, msg.sigma))
        extras = [msg for msg in here if msg is not cand]
        fresh = cand is not None and (not self.scaling or cand.sigma > self.sigma_used)
        if cand is not None and not fresh:
            extras.append(cand)
        self.dropped += len(extras)
        waste = sum(msg.e for msg in extras)
        if self.policy == "passive-hold":
            self.reservoir += waste
        else:
            self.dissipated += waste
        assert self.m_prev is not None
        if not self.energetic:
            if fresh:
                assert cand is not None
                self.sigma_used = cand.sigma
                self.m_prev = cand.m.copy()
                return cand.m.copy()
            self.held += 1
            return self.m_prev.copy()
        c = self.c
        if fresh:
            assert cand is not None
            f2 = 1.0
            if self.scaling:
                wanted = float(cand.sigma - self.sigma_used)
                if self.policy == "passive-hold" and wanted > 1.0 and cand.e > 0:
                    pay = min((wanted - 1.0) * cand.e, self.reservoir)
                    self.reservoir -= pay
                    f2 = 1.0 + pay / cand.e
            planned = f2 * cand.e
            base = cand.m
            self.sigma_used = cand.sigma
            self.m_prev = cand.m.copy()
            self.e_prev = cand.e
        else:
            self.held += 1
            f2 = 1.0
            if self.scaling or self.policy == "zero":
                base, planned = c, 0.0
            elif self.policy == "hold":
                base, planned = self.m_prev, self.e_prev
                self.dissipated -= self.e_prev  # given out, never in flight
            else:  # passive-hold: what the reservoir can pay for
                base = self.m_prev
                planned = min(self.e_prev, self.reservoir)
                f2 = planned / self.e_prev if self.e_prev > 0 else 1.0
                self.reservoir -= planned
        if self.tdpa:
            avail = self.seen - self.given
            if planned > avail + SLACK * self.seen:
                beta2 = max(0.0, avail) / planned
                self.dissipated += (1.0 - beta2) * planned
                planned *= beta2
                f2 *= beta2
                self.actions += 1
        self.given += planned
        self.observer = self.seen - self.given
        self.observer_min = min(self.observer_min, self.observer)
        if f2 == 1.0:
            return base.copy()
        return c + math.sqrt(f2) * (base - c)

    def send(self, k: int, m: FloatArray, offset: int, time: float) -> None:
        e = self.energy(m)
        self.esent += e
        self.emitted += e
        if offset != UNSENT:
            self.sent += 1
        if offset == LOST:
            self.lost += 1
        if offset < 1:
            self.dissipated += e
            return
        self.flight.append(Message(k, k + offset, time, m.copy(), e, self.esent))

    @property
    def in_flight(self) -> float:
        return sum(msg.e for msg in self.flight)


@dataclass
class Arrivals:
    """A schedule given as arrays: ``offsets[k]``, ``times[k]`` of shape (L,) for tick k
    (the ``Schedule.emit`` contract); ``max_ticks`` the largest offset."""

    offsets: IntArray
    times: FloatArray
    start: int = 0

    @property
    def max_ticks(self) -> int:
        return max(1, int(self.offsets.max()))

    def emit(self, k: int) -> tuple[IntArray, FloatArray]:
        return self.offsets[k - self.start], self.times[k - self.start]


def random_arrivals(
    rng: np.random.Generator,
    ticks: int,
    lanes: int,
    base: int | IntArray,
    jitter: float = 0.0,
    loss: float = 0.0,
    burst: float = 1.0,
    send_every: int = 1,
    start: int = 0,
) -> Arrivals:
    """Random arrivals: a delay of ``base`` ticks (per lane, or one) plus a step or ramp
    that changes with time, N(0, jitter) ticks of jitter, Gilbert-Elliott losses of rate
    ``loss`` in bursts of ``burst``, one message every ``send_every`` ticks."""
    base_l = np.broadcast_to(np.asarray(base, dtype=np.float64), (lanes,))
    k = np.arange(start, start + ticks)[:, None]
    drift = np.where((k // 37) % 2 == 1, 0.5 * base_l[None, :], 0.0)
    raw = base_l[None, :] + drift + jitter * rng.standard_normal((ticks, lanes))
    offsets = np.maximum(1, np.rint(raw)).astype(np.int64)
    times = rng.uniform(0.0, 1.0, (ticks, lanes)) * 0.01
    if loss > 0:
        bad = np.zeros(lanes, dtype=bool)
        p_gb, p_bg = loss / ((1 - loss) * burst), 1.0 / burst
        for t in range(ticks):
            u = rng.uniform(size=lanes)
            bad = np.where(bad, u >= p_bg, u < p_gb)
            offsets[t, bad] = LOST
    unsent = (k % send_every != 0) & np.ones((1, lanes), dtype=bool)
    offsets[unsent] = UNSENT
    return Arrivals(offsets, times, start)
