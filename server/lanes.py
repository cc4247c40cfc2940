"""What each lane of a channel's link layer is told and what it reports (docs/model.md,
"Receiving over a link"): the rules of its receiver (``LaneRules``), the link layer a channel
is given (``Links``: the schedule and the rules) and each edge's counters (``LinkState``).
The receiver itself is server/receiver.py; how a block of ticks is planned, server/arrivals.py.

A *lane* is one direction of one edge: lane h carries the messages that half-edge h receives
(H = 2E lanes, half-edges as ``server.network`` numbers them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from server.receiver import Receiver
    from server.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: The receiver policies, by code (``LaneRules.policy``).
POLICIES = ("zero", "hold", "passive-hold")
ZERO, HOLD, PASSIVE_HOLD = 0, 1, 2
#: Arrival offsets of ``Schedule.emit`` (server.links): a lost message, a message not sent.
LOST, UNSENT = -1, 0
#: The controller acts only when a wave would overdraw the observer by more than this share
#: of what the lane has received: the sender's and the receiver's running sums of the same
#: energies differ by rounding, and a lossless link must be left untouched.
TDPA_SLACK = 1e-12
#: The send tick of an empty ring slot (below any real send tick).
EMPTY = -(2**62)


class Emitter(Protocol):
    """What the receiver needs of ``server.links.Schedule``."""

    def emit(self, k: int) -> tuple[IntArray, FloatArray]: ...


@dataclass(frozen=True)
class LaneRules:
    """What each lane's receiver does, shape (H,) each.

    policy : int codes into ``POLICIES``; scaling, tdpa : bool.
    """

    policy: IntArray
    scaling: BoolArray
    tdpa: BoolArray

    @classmethod
    def for_edges(
        cls, policy: Sequence[str], scaling: Sequence[bool], tdpa: Sequence[bool]
    ) -> LaneRules:
        """Rules from one value per edge; both lanes of an edge get its value."""
        bad = [p for p in policy if p not in POLICIES]
        if bad:
            raise ValueError(f"channel.policy: expected one of {POLICIES}, got {bad[0]!r}")
        if not len(policy) == len(scaling) == len(tdpa):
            raise ValueError(
                "channel.policy/scaling/tdpa: expected one value per edge each, got "
                f"{len(policy)}, {len(scaling)}, {len(tdpa)}"
            )
        codes = np.array([POLICIES.index(p) for p in policy], dtype=np.int64)
        sc = np.array(scaling, dtype=np.bool_)
        td = np.array(tdpa, dtype=np.bool_)
        return cls(np.tile(codes, 2), np.tile(sc, 2), np.tile(td, 2))

    @classmethod
    def uniform(cls, lanes: int, policy: str, scaling: bool, tdpa: bool) -> LaneRules:
        """The same rules on every lane of ``lanes`` (two per edge)."""
        e = lanes // 2
        return cls.for_edges([policy] * e, [scaling] * e, [tdpa] * e)

    @property
    def lanes(self) -> int:
        return len(self.policy)


@dataclass(frozen=True)
class Links:
    """A channel's link layer: when messages arrive (``schedule``, whose offsets never
    exceed ``max_ticks``) and what each lane's receiver does (``rules``)."""

    schedule: Emitter
    max_ticks: int
    rules: LaneRules

    @classmethod
    def for_scenario(cls, s: Scenario, start: int = 0) -> Links:
        """The link layer of scenario ``s``'s channel, its schedule starting at tick
        ``start`` (a live change builds it from the current tick)."""
        from server import links

        spec = links.LinkSpec.for_channel(s)
        schedule = links.Schedule(spec, s.sim.dt, links.seed(s, "channel"), start=start)
        ch, e = s.channel, len(s.edge_list())

        def per_edge(value: object) -> list[Any]:
            return list(value) if isinstance(value, list) else [value] * e

        rules = LaneRules.for_edges(per_edge(ch.policy), per_edge(ch.scaling), per_edge(ch.tdpa))
        return cls(schedule, spec.max_ticks, rules)


@dataclass(frozen=True)
class LinkState:
    """Each edge's link counters now (``Channel.link_state``), shape (E, 2) each: column 0
    the direction side i receives (from j), column 1 the one side j receives. Energies in
    m^2 before the paper's 1/m."""

    observer: FloatArray
    """W_h: E_sent of the newest wave received minus the energy given out."""
    observer_min: FloatArray
    emitted: FloatArray
    """Energy of every wave the sender emitted (sent or not), since the layer started."""
    given: FloatArray
    """Energy the receiver gave out since the layer started, the waves in flight then (the
    history) included: they count in each message's E_sent, not in ``emitted``, so that
    S_ch[k] m - S_ch[0] m = sum(emitted) - sum(given) - D."""
    reservoir: FloatArray
    sent: IntArray
    lost: IntArray
    dropped: IntArray
    held: IntArray
    actions: IntArray
    """How often the passivity controller damped a wave."""

    @classmethod
    def of(cls, rx: Receiver | None, edges: int) -> LinkState:
        """The counters of a receiver of 2 * ``edges`` lanes, or zeros for None."""
        if rx is None:
            z, zi = np.zeros((edges, 2)), np.zeros((edges, 2), dtype=np.int64)
            return cls(z, z, z, z, z, zi, zi, zi, zi, zi)

        def cols(a: NDArray[Any]) -> NDArray[Any]:
            return a.reshape(2, edges).T.copy()

        return cls(
            cols(rx.observer),
            cols(rx.observer_min),
            cols(rx.emitted),
            cols(rx.given),
            cols(rx.reservoir),
            cols(rx.sent),
            cols(rx.lost),
            cols(rx.dropped),
            cols(rx.held),
            cols(rx.actions),
        )
