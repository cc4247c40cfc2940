"""One variant's channel by half-edge: a scenario in, its coupling blocks, delay-line
lengths, wave directions and history out, as ``server.channel.Channel._build`` makes them.

``server.batchchannel.BatchChannel`` stacks K of these, variants last. Shapes per variant:
H half-edges (2 per edge: i's side first, then j's), blocks (H, 2, 2) acting on 2-vectors
[q; xi] of one column (x or y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from server.channel import edge_blocks
from server.network import Network
from server.scenario import Scenario

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = ["VariantChannel"]


@dataclass(frozen=True)
class VariantChannel:
    """One variant's channel as ``Channel._build`` makes it, by half-edge.

    gx, gs, mx, ms : (H, 2, 2): p = gx x_own + gs incoming, emitted = mx x_own + ms incoming
        (``edge_blocks``), the xi rows of gx and gs scaled by h as B's are.
    ticks : (H,) int: the line of what half-edge h receives (0: the neighbour's state now).
    c_dir : (H,): s_q per unit q_r of what half-edge h receives (``Channel._c_dir``).
    history : (2, H, 2): what each line holds before t = 0 (``Channel._history_messages``).
    energetic : whether the messages are waves with an energy (``scattering``).
    """

    gx: FloatArray
    gs: FloatArray
    mx: FloatArray
    ms: FloatArray
    ticks: IntArray
    c_dir: FloatArray
    history: FloatArray
    energetic: bool

    @classmethod
    def of(cls, scenario: Scenario, net: Network, x0: FloatArray, linked: bool) -> VariantChannel:
        """The channel of ``scenario`` (network ``net``, initial state ``x0`` (2n, 2));
        ``linked``: its link layer is on (every edge has a line of at least one tick)."""
        ch, dt, n, e = scenario.channel, scenario.sim.dt, net.n, net.n_edges
        h = 2 * e
        delays = np.array(scenario.per_edge(ch.delay), dtype=np.float64)
        ticks = np.rint(delays / dt).astype(np.int64)
        if ch.kind == "direct":
            ticks[:] = 0
        if linked:
            ticks = np.maximum(ticks, 1)
        ticks = np.concatenate([ticks, ticks])
        line = ticks > 0
        a2, b2 = np.concatenate([net.a, net.a]), np.concatenate([net.b, net.b])
        side_i = np.arange(h) < e
        gx = np.zeros((h, 2, 2))
        gs, mx, ms = gx.copy(), gx.copy(), gx.copy()
        for si in (True, False):
            for dl in (True, False):
                sel = (side_i == si) & (line == dl)
                if sel.any():
                    gx[sel], gs[sel], mx[sel], ms[sel] = edge_blocks(
                        ch.kind, a2[sel], b2[sel], ch.sigma, si, dl
                    )
        scale = np.array([1.0, dt])[None, :, None]  # q rows give mu^q, xi rows h mu^xi
        energetic = ch.kind == "scattering" and bool(line.any())
        c_dir = np.zeros(h)
        history = np.zeros((2, h, 2))
        partner = net.partner
        if energetic:
            sign = np.where(side_i[partner], 1.0, -1.0) * line
            c_dir = sign * math.sqrt(ch.sigma / 2)
        if ch.history == "steady" and bool(line.any()):
            emitter = net.owner[partner]
            x_em = np.stack([x0[emitter], x0[n + emitter]])
            if ch.kind == "scattering":
                sign3 = np.where(partner < e, 1.0, -1.0)[None, :, None]
                x_em = sign3 * ch.sigma * x_em / math.sqrt(2 * ch.sigma)
            history = x_em * line[None, :, None]
        return cls(gx * scale, gs * scale, mx, ms, ticks, c_dir, history, energetic)
