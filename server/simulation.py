"""The simulation core: one scenario, one network, one channel, one plant; ``step(u_h)``.

Sans-I/O, as the ``websockets`` protocol objects are: no clock, socket, file or event loop in
here. Headless runs, the real-time server, the tests and the benchmarks all drive this one
object, so they all compute the same numbers.

A tick k (docs/model.md): the channel gives mu from x[k]; each robot's velocity is
mu_i^q + delta_i u_h[k] (capped at ``robots.max_speed``); the plant moves the bodies and
q[k+1] is read back from them (q = eta - d); xi[k+1] = xi[k] + h mu^xi.
``step`` returns the *sample* of tick k (a :class:`Sample`, one row laid out by
``server.rows.RowLayout``): t_k, the state x[k] at which u_h[k] was applied, u_h[k], and the
energy S[k] with the supply W[k] = sum_{j<k} h zbar[j]^T u_h[j].

A moving reference (``reference.motion``, server/reference.py) gives q_r[k] = q_r(k h): S_rob
is measured against it, and its move between ticks, which changes S at a fixed state, is
supply from outside, added to W (docs/model.md, "A moving reference").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server import links
from server.channel import Channel
from server.export import columns
from server.humanlinks import HumanLinks
from server.lanes import Links
from server.network import Network
from server.plant import Contacts, KinematicPlant, Plant
from server.reference import Motion
from server.rows import RowLayout
from server.scenario import Scenario
from server.speed import cap_rows

FloatArray = NDArray[np.float64]

#: Ticks of q_r(t) computed at once (the hot loop reads them one by one).
QR_BLOCK = 1024

__all__ = ["Sample", "Simulation", "columns", "make_plant"]


@dataclass(frozen=True, slots=True)
class Sample:
    """One tick's sample: one row of ``samples.csv``, laid out by ``layout``
    (:class:`server.rows.RowLayout`). The properties are views into ``row``."""

    row: FloatArray
    layout: RowLayout

    @property
    def t(self) -> float:
        return float(self.row[self.layout.t])

    @property
    def z(self) -> FloatArray:
        """Shape (2,): mean position of the accessible robots (m)."""
        return self.row[self.layout.z]

    @property
    def u_h(self) -> FloatArray:
        """Shape (2,): the operator command applied over this tick (m/s)."""
        return self.row[self.layout.u_h]

    @property
    def q(self) -> FloatArray:
        """Shape (n, 2): biased positions q_i (m)."""
        return self.layout.positions(self.row)

    @property
    def xi(self) -> FloatArray:
        """Shape (n, 2): integral states xi_i."""
        return self.layout.integrals(self.row)

    @property
    def s_rob(self) -> float:
        return float(self.row[self.layout.S_rob])

    @property
    def s_ch(self) -> float:
        return float(self.row[self.layout.S_ch])

    @property
    def w(self) -> float:
        return float(self.row[self.layout.W])


def _links_of(scenario: Scenario) -> Links | None:
    """The channel's link layer, None when it is off (today's constant lines)."""
    return Links.for_scenario(scenario) if links.active(scenario.channel) else None


def make_plant(scenario: Scenario) -> Plant:
    """The plant that ``sim.plant`` names, at the scenario's initial body positions."""
    if scenario.sim.plant == "kinematic":
        eta0 = np.array(scenario.initial_list()) + np.array(scenario.offset_list())
        return KinematicPlant(eta0, n_obstacles=len(scenario.obstacles))
    from server.physics import PymunkPlant  # pymunk loads only when a scenario needs it

    return PymunkPlant.from_scenario(scenario)


class Simulation:
    """The robot network of one scenario, stepped one tick at a time.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    plant : Plant, optional
        What moves the bodies; by default the one ``scenario.sim.plant`` names.
    live : bool
        A live (server) trial: its rows carry ``D`` and ``zshown`` whatever the scenario,
        since any link can be switched on while it runs (``RowLayout.for_scenario``).
    """

    def __init__(self, scenario: Scenario, plant: Plant | None = None, live: bool = False) -> None:
        self.scenario = scenario
        self.network = net = Network.from_scenario(scenario)
        self.dt = scenario.sim.dt
        #: q_r(t) (server/reference.py).
        self.motion = Motion.of(scenario)
        #: The starting reference q_r(0), shape (2,) (m): ``reference.position`` but for a
        #: multisine (its centre); the channel's rest waves keep it. q_r at the current
        #: tick is ``qr_view``.
        self.q_r = np.array(self.motion.at(0), dtype=np.float64)
        n = net.n
        x0 = np.zeros((2 * n, 2))
        x0[:n] = scenario.initial_list()
        self.channel = Channel(
            net,
            scenario.channel.kind,
            np.array(scenario.per_edge(scenario.channel.delay)),
            scenario.channel.sigma,
            scenario.channel.history,
            self.dt,
            x0,
            self.q_r,
            _links_of(scenario),
        )
        self.plant = plant if plant is not None else make_plant(scenario)
        if self.plant.count != n:
            raise ValueError(f"plant has {self.plant.count} robots, the scenario {n}")
        self.k = 0
        self.w = 0.0
        self._n = n
        self.layout = rl = RowLayout.for_scenario(scenario, live=live)
        # Where step() writes, as plain ints and one slice (the hot loop).
        self._at = (rl.t, rl.z.start, rl.u_h.start, rl.x, rl.S_rob, rl.S_ch, rl.W)
        self._m = float(net.m)
        self._acc_w = net.delta / net.m  # z = acc_w @ q
        self._offsets = net.offsets
        self._max_speed = scenario.robots.max_speed
        # q_r at the current tick: the array qr_view gives, and its floats (the hot loop).
        self._moving = self.motion.moving
        self._qr_now = self.q_r if not self._moving else self.q_r.copy()
        self._qr_block: list[list[float]] = []
        self._qr_k0 = 0
        self._qr = (float(self._qr_now[0]), float(self._qr_now[1]))
        self._qr_sq = float(self._qr_now @ self._qr_now)
        self._z = self._acc_w @ self.state[:n]
        self._zxy: list[float] = self._z.tolist()
        self.s0 = self.storage()
        # The optional columns (None when the layout has none of them).
        self._extra = (
            rl.D,
            None if rl.zshown is None else rl.zshown.start,
            None if rl.qr is None else rl.qr.start,
            None if rl.uhsent is None else rl.uhsent.start,
        )
        self._has_extra = self._extra != (None, None, None, None)
        #: The human's links (server.humanlinks), None when no [display] link key is set:
        #: then step() takes today's path and the participant is shown z at once.
        self.human = HumanLinks.of(scenario, 0, self._z, np.zeros(2))

    # -- state -----------------------------------------------------------------------------

    @property
    def state(self) -> FloatArray:
        """x = [q; xi], shape (2n, 2): rows q_1..q_n then xi_1..xi_n, columns x, y."""
        return self.channel.state

    @property
    def t(self) -> float:
        return self.k * self.dt

    @property
    def n(self) -> int:
        return self._n

    @property
    def q(self) -> FloatArray:
        """Shape (n, 2): biased positions q_i (m), a copy."""
        return self.state[: self._n].copy()

    @property
    def xi(self) -> FloatArray:
        return self.state[self._n :].copy()

    @property
    def eta(self) -> FloatArray:
        """Shape (n, 2): body positions eta_i = q_i + d_i (m)."""
        return self.state[: self._n] + self._offsets

    @property
    def z(self) -> FloatArray:
        """Shape (2,): z, mean of q_i over the accessible robots (m), a copy."""
        return self._z.copy()

    @property
    def qr_view(self) -> FloatArray:
        """Shape (2,): q_r at the current tick (m), without a copy, for a caller that reads
        it at once (the hot loop, the operator models): ``q_r`` itself when the reference
        does not move."""
        return self._qr_now

    @property
    def qr(self) -> FloatArray:
        """Shape (2,): q_r at the current tick (m), a copy."""
        return self._qr_now.copy()

    def robot_storage(self) -> float:
        """S_rob = (1/m) sum_i (|q_i - q_r|^2 + |xi_i|^2) / 2, q_r at the current tick."""
        x = self.state
        qbar = x[: self._n] - self._qr_now
        return (
            0.5
            * (float(np.vdot(qbar, qbar)) + float(np.vdot(x[self._n :], x[self._n :])))
            / (self._m)
        )

    def storage(self) -> float:
        """S = S_rob + S_ch, the paper's total storage (eq. totalstrfunc)."""
        return self.robot_storage() + self.channel.wave_energy / self._m

    def contacts(self) -> Contacts:
        return self.plant.contacts()

    @property
    def z_view(self) -> FloatArray:
        """z without a copy, for a caller that reads it at once (the hot loop)."""
        return self._z

    # -- what the participant is shown ---------------------------------------------------

    @property
    def shown_z(self) -> FloatArray:
        """Shape (2,): the z the participant is shown at the current tick (m), a copy: the
        newest-sent frame that has arrived over the display link, held (z itself without
        a display link)."""
        return self.shown_view.copy()

    @property
    def shown_view(self) -> FloatArray:
        """``shown_z`` without a copy, for a caller that reads it at once (the hot loop)."""
        link = None if self.human is None else self.human.display
        return self._z if link is None else link.value

    @property
    def shown_tick(self) -> int:
        """The tick whose state the participant is shown (``shown_z`` is z of that tick):
        the current tick without a display link; 0 until the first frame arrives."""
        link = None if self.human is None else self.human.display
        return self.k if link is None else link.tick

    def set_human_links(self, scenario: Scenario) -> None:
        """Apply the ``[display]`` link keys (``delay``, ``jitter``, ``loss``,
        ``command_*``) of a validated scenario from the current tick on, between two
        steps: messages in flight keep their arrival ticks, a link switched on starts from
        what was shown and what the robots got, a link switched off delivers at once."""
        if self.human is None:
            self.human = HumanLinks.of(scenario, self.k, self._z, self.channel.u_h.copy())
            return
        self.human.update(scenario, self.k, self._z, self.channel.u_h.copy())
        if self.human.display is None and self.human.commands is None:
            self.human = None

    def sample(
        self, u_h: tuple[float, float] = (0.0, 0.0), out: FloatArray | None = None
    ) -> Sample:
        """The current tick's sample without stepping (u_h as it would be applied).

        ``out``: a row (``layout.width`` floats) to write into instead of a new array.
        """
        rl = self.layout
        row = rl.empty() if out is None else out
        row[rl.t] = self.k * self.dt
        row[rl.z] = self._z
        row[rl.u_h] = u_h
        row[rl.x] = self.state.reshape(-1)
        self._write_extra(row, float(u_h[0]), float(u_h[1]))
        row[rl.S_rob] = self.robot_storage()
        row[rl.S_ch] = self.channel.wave_energy / self._m
        row[rl.W] = self.w
        return Sample(row, rl)

    def _write_extra(self, row: FloatArray, sent_x: float, sent_y: float) -> None:
        """The optional columns of the current tick: D, the z shown, the command as sent
        (``sent_x``, ``sent_y``, m/s), and q_r."""
        at_d, at_zs, at_qr, at_sent = self._extra
        if at_d is not None:
            row[at_d] = self.channel.dissipated / self._m
        if at_zs is not None:
            shown = self.shown_view
            row[at_zs] = shown[0]
            row[at_zs + 1] = shown[1]
        if at_qr is not None:
            row[at_qr] = self._qr[0]
            row[at_qr + 1] = self._qr[1]
        if at_sent is not None:
            row[at_sent] = sent_x
            row[at_sent + 1] = sent_y

    # -- the tick --------------------------------------------------------------------------

    def step(
        self, u_h: tuple[float, float] | FloatArray = (0.0, 0.0), out: FloatArray | None = None
    ) -> Sample:
        """Send u_h (m/s, shape (2,)) for one tick; return the sample of the tick applied
        (written into ``out``, a row of ``layout.width`` floats, when given).

        Without a command link the robots get u_h at once; with one (``display.command_*``)
        they get the newest-sent command that has arrived, held, zero until one arrives,
        and the row's u_h is what they got (so W is measured at the robots' port); the
        row's ``uhsent`` (when the layout has it) is u_h as sent.

        Raises ValueError for a non-finite command: the core never integrates a NaN.
        """
        uh_x, uh_y = sent_x, sent_y = float(u_h[0]), float(u_h[1])
        if not (math.isfinite(uh_x) and math.isfinite(uh_y)):
            raise ValueError(f"u_h must be two finite numbers (m/s), got ({uh_x!r}, {uh_y!r})")
        human = self.human
        if human is not None and human.commands is not None:
            link = human.commands
            link.send(self.k, uh_x, uh_y)
            link.receive(self.k)
            uh_x, uh_y = float(link.value[0]), float(link.value[1])
        h, rl = self.dt, self.layout
        at_t, at_z, at_uh, at_x, at_srob, at_sch, at_w = self._at
        ch = self.channel
        row = rl.empty() if out is None else out
        zx, zy = self._zxy
        row[at_t] = self.k * h
        row[at_z] = zx
        row[at_z + 1] = zy
        row[at_uh] = uh_x
        row[at_uh + 1] = uh_y
        flat = ch.flat
        row[at_x] = flat
        row[at_sch] = ch.wave_energy / self._m
        row[at_w] = self.w
        if self._has_extra:
            self._write_extra(row, sent_x, sent_y)
        sq = float(np.vdot(flat, flat))
        ch_u_h = ch.u_h
        ch_u_h[0] = uh_x
        ch_u_h[1] = uh_y
        ch.couple()
        sx, sy = ch.sum_q.tolist()
        qrx, qry = self._qr
        row[at_srob] = 0.5 * (sq - 2.0 * (sx * qrx + sy * qry) + self._n * self._qr_sq) / self._m
        self.w += h * ((zx - qrx) * uh_x + (zy - qry) * uh_y)

        vel = ch.velocity if self._max_speed is None else cap_rows(ch.velocity, self._max_speed)
        ch.xi[:] = ch.xi_next
        q = ch.q
        np.subtract(self.plant.step(vel, h), self._offsets, out=q)
        z = self._acc_w @ q
        self._z = z
        self._zxy = z.tolist()
        self.k += 1
        if self._moving:
            self._move_reference(q)
        if human is not None and human.display is not None:
            # The frame of the new tick leaves now; what has arrived is shown.
            human.display.send(self.k, self._zxy[0], self._zxy[1])
            human.display.receive(self.k)
        return Sample(row, rl)

    def _move_reference(self, q: FloatArray) -> None:
        """q_r of the new tick, and its supply: W += (1/m) sum_i (|q_i[k+1] - q_r[k+1]|^2 -
        |q_i[k+1] - q_r[k]|^2) / 2, what the move adds to S_rob at the fixed state q[k+1]
        (docs/model.md, "A moving reference")."""
        i = self.k - self._qr_k0
        if not 0 <= i < len(self._qr_block):
            self._qr_k0, i = self.k, 0
            self._qr_block = self.motion.block(self.k, QR_BLOCK).tolist()
        ax, ay = self._qr_block[i]
        bx, by = self._qr
        if ax == bx and ay == by:
            return
        sx, sy = q.sum(axis=0).tolist()
        a_sq = ax * ax + ay * ay
        self.w += (
            0.5 * (self._n * (a_sq - self._qr_sq)) - ((ax - bx) * sx + (ay - by) * sy)
        ) / self._m
        self._qr = (ax, ay)
        self._qr_sq = a_sq
        self._qr_now[0] = ax
        self._qr_now[1] = ay
        # S_ch's offsets follow q_r too (waves in flight fixed): the same kind of supply.
        self.w += self.channel.move_reference(self._qr_now) / self._m

    # -- links -------------------------------------------------------------------------------

    def link_summary(self) -> dict[str, Any] | None:
        """The summary's ``links`` block (docs/model.md, "Receiving over a link"): D and
        each edge's observer minimum and counts, energies after 1/m as S is; None when the
        channel's link layer is off."""
        ch = self.channel
        if not ch.links_active:
            return None
        st, m = ch.link_state(), self._m
        names = [f"{i + 1}-{j + 1}" for i, j in self.network.edges.tolist()]
        return {
            "dissipated": ch.dissipated / m,
            "edges": [
                {
                    "edge": name,
                    "observer_min": (st.observer_min[e] / m).tolist(),
                    "actions": st.actions[e].tolist(),
                    "sent": st.sent[e].tolist(),
                    "lost": st.lost[e].tolist(),
                    "dropped": st.dropped[e].tolist(),
                    "held": st.held[e].tolist(),
                }
                for e, name in enumerate(names)
            ],
        }

    # -- live changes ----------------------------------------------------------------------

    def apply_links(self, scenario: Scenario) -> None:
        """Apply a live change of any link key (``[channel]`` and ``[display]``, docs/links.md)
        from ``scenario``, validated (``server.params``), between two ticks.

        The one place a live link change lands. A channel whose link layer is off before and
        after only changes its constant delays (``Channel.retime``: today's path, today's
        numbers); otherwise the channel's links are rebuilt (``Channel.set_links``, a
        schedule from the current tick), keeping the messages in flight. The human links
        (display, commands) are set when ``[display]`` changed. Each part builds the new
        state beside the old one and swaps it in whole, so a failure leaves that part as it
        was.
        """
        old = self.scenario
        if scenario.channel != old.channel:
            # Once on, the layer stays on (its rings hold what is in flight).
            if self.channel.links_active or links.active(scenario.channel):
                self.channel.set_links(Links.for_scenario(scenario, start=self.k))
            else:
                self.channel.retime(np.array(scenario.per_edge(scenario.channel.delay)))
        if scenario.display != old.display:
            self.set_human_links(scenario)
        self.scenario = scenario
