"""K scenario variants stepped as one array: ``BatchSimulation.step(u_h)``, u_h (K, 2).

Row i of each step equals what ``Simulation(scenarios[i]).step(u_h[i])`` returns, to
1e-12 (docs/model.md, "A batch of variants"): the same tick, in the same order, with the
variants on the last axis of every array so that one numpy call serves all K. The channel
is server/batchchannel.py; the kinematic plant, the speed cap, z, the storages and the
supply W (with a moving reference's) are here. What cannot be batched runs per variant
behind the same arrays: the link layer's receivers (the arithmetic around them stays
batched) and the human links. The pymunk plant is refused (``refusal``). ``kernel="numba"``
runs the tick's arithmetic as compiled loops (server/batchkernel.py, the ``numba`` extra);
numpy is the default and the reference.

Arrays: the state x (2, n, 2, K) (part q/xi, robot, column x/y, variant); per-variant
vectors (K,) or (2, K); the views ``state`` (K, 2n, 2), ``z``, ``shown``, ``qr`` (K, 2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server import batchkernel, links
from server.batchchannel import BatchChannel, VariantChannel
from server.humanlinks import HumanLinks
from server.network import Network
from server.plant import Contacts
from server.receiver import Receiver
from server.reference import Motion
from server.rows import RowLayout
from server.scenario import Scenario
from server.simulation import QR_BLOCK, Simulation

try:  # numpy's einsum without its Python wrapper (called every tick)
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # pragma: no cover - another numpy layout
    _einsum = np.einsum

FloatArray = NDArray[np.float64]

__all__ = ["BatchRefused", "BatchSimulation", "batch_key", "refusal"]


class BatchRefused(ValueError):
    """The batch core cannot take these scenarios; the message names the key, its value
    and why."""


def refusal(scenario: Scenario) -> str | None:
    """Why the batch core cannot take this scenario at all (None: it can)."""
    if scenario.sim.plant != "kinematic":
        return (
            f"sim.plant = {scenario.sim.plant!r}: the contact plant steps one variant at a "
            "time (the batch core is kinematic only)"
        )
    return None


def batch_key(scenario: Scenario) -> tuple[object, ...]:
    """Scenarios with equal keys can share one BatchSimulation: the robot count, the tick
    period, the edge list and the row layout's extras (so the link layer, the human links
    and a moving reference are on for all of a batch or for none)."""
    return tuple(_key_parts(scenario))


def _key_parts(scenario: Scenario) -> list[tuple[str, object]]:
    """``batch_key``'s parts, each named by the scenario key it comes from."""
    layout = RowLayout.for_scenario(scenario)
    return [
        ("robots.count", scenario.robots.count),
        ("sim.dt", scenario.sim.dt),
        ("graph.edges", tuple(scenario.edge_list())),
        ("the row layout's extras", layout.extras),
    ]


def _check(scenarios: tuple[Scenario, ...]) -> None:
    """Raise BatchRefused unless every scenario can run and all share one batch key."""
    if not scenarios:
        raise BatchRefused("scenarios: expected at least one scenario, got none")
    for i, s in enumerate(scenarios):
        why = refusal(s)
        if why is not None:
            raise BatchRefused(f"variant {i}: {why}")
    key0 = _key_parts(scenarios[0])
    for i, s in enumerate(scenarios[1:], start=1):
        for (name, want), (_, got) in zip(key0, _key_parts(s), strict=True):
            if want != got:
                raise BatchRefused(
                    f"variant {i}: {name} = {got!r}, variant 0 has {want!r}: one batch "
                    "shares the robot count, sim.dt, the edges and the row layout"
                )


class BatchSimulation:
    """K kinematic scenarios that share a ``batch_key``, stepped one tick at a time.

    Attributes
    ----------
    K, n, dt, k : variants, robots, tick period (s), ticks stepped so far.
    scenarios : the K scenarios, in order.
    layout : the row layout of every variant.
    s0 : (K,): S[0] of each variant.
    kernel : ``numpy`` (the default, the reference) or ``numba`` (the compiled loops of
        server/batchkernel.py; agree with numpy to 1e-12; KernelUnavailable without
        numba).
    """

    def __init__(self, scenarios: Sequence[Scenario], kernel: str = "numpy") -> None:
        self.scenarios = tuple(scenarios)
        _check(self.scenarios)
        self.kernel = batchkernel.check(kernel)
        self._loops = batchkernel.loops() if kernel == "numba" else None
        first = self.scenarios[0]
        self.K = kk = len(self.scenarios)
        self.n = n = first.robots.count
        self.dt = dt = first.sim.dt
        self.k = 0
        self.layout = RowLayout.for_scenario(first)
        nets = [Network.from_scenario(s) for s in self.scenarios]
        self._motions = [Motion.of(s) for s in self.scenarios]
        x = np.zeros((2, n, 2, kk))
        x[0] = np.stack([np.array(s.initial_list(), dtype=np.float64) for s in self.scenarios], -1)
        self._x = x
        self._offsets = np.stack([net.offsets for net in nets], axis=-1)  # (n, 2, K)
        self._eta = x[0] + self._offsets
        self._m = np.array([float(net.m) for net in nets])
        delta = np.stack([net.delta for net in nets], axis=-1)  # (n, K)
        # Spread over the columns (a multiply of equal shapes is faster than a broadcast).
        self._delta = np.repeat(delta[:, None, :], 2, axis=1)
        self._acc_w = np.repeat((delta / self._m)[:, None, :], 2, axis=1)
        cap = [s.robots.max_speed for s in self.scenarios]
        self._cap = np.array([math.inf if c is None else c for c in cap])
        self._capped = any(c is not None for c in cap)
        self._qr = np.stack([np.array(m.at(0), dtype=np.float64) for m in self._motions], -1)
        self._moving = bool(any(m.moving for m in self._motions))
        self._qr_block = np.zeros((0, 2, kk))
        self._qr_k0 = 0
        # The link layer: a shadow Simulation per linked variant owns its receiver (and
        # its link summary); this batch drives the receiver.
        self._shadows: list[Simulation | None] = [
            Simulation(s) if links.active(s.channel) else None for s in self.scenarios
        ]
        receivers: list[Receiver | None] = [
            None if sh is None else sh.channel._rx for sh in self._shadows
        ]
        x_each = [x[:, :, :, i].reshape(2 * n, 2) for i in range(kk)]
        variants = [
            VariantChannel.of(s, net, xi, links.active(s.channel))
            for s, net, xi in zip(self.scenarios, nets, x_each, strict=True)
        ]
        # The channel sees the variants sorted by their lines' lengths, so that lines of
        # one length sit side by side in memory (docs/speed.md); the order is undone at
        # its boundary (the state in, mu, S_ch, D and q_r's supply out).
        order = sorted(range(kk), key=lambda i: variants[i].ticks.tolist())
        self._perm: NDArray[np.int64] | None = None
        self._inv = np.arange(kk)
        x_ch = x
        if order != list(range(kk)):
            self._perm = np.array(order, dtype=np.int64)
            self._inv = np.argsort(self._perm)
            x_ch = np.take(x, self._perm, axis=3)
            self._mu = np.zeros_like(x)
        self.channel = BatchChannel(
            nets[0],
            [variants[i] for i in order],
            x_ch,
            self._qr[:, order],
            dt,
            [receivers[i] for i in order],
            kernel,
        )
        self._w = np.zeros(kk)
        self._z = np.einsum("ick->ck", self._acc_w * x[0])
        self._vel = np.zeros((n, 2, kk))
        self._tmp2 = np.zeros((2, kk))
        self._half_m = 0.5 / self._m
        # The constants as the compiled loops take them: few arrays (docs/sweeps.md).
        self._per_robot = np.stack([self._delta, self._acc_w, self._offsets])
        self._per_variant = np.stack([self._m, self._half_m, self._cap])
        self._qr_sq = self._qr[0] * self._qr[0] + self._qr[1] * self._qr[1]
        humans = [
            HumanLinks.of(s, 0, self._z[:, i].copy(), np.zeros(2))
            for i, s in enumerate(self.scenarios)
        ]
        self._commands = [(i, hl.commands) for i, hl in enumerate(humans) if hl and hl.commands]
        self._displays = [(i, hl.display) for i, hl in enumerate(humans) if hl and hl.display]
        self._obstacles = [len(s.obstacles) for s in self.scenarios]
        self.s0: FloatArray = self._robot_storage() + self._wave() / self._m
        rl = self.layout
        # The rows by column, (width, K).
        self._cols = np.zeros((rl.width, kk))
        self._cols[rl.z] = self._z
        if rl.qr is not None:
            self._cols[rl.qr] = self._qr
        self._shown = self._z.copy() if self._displays else self._cols[rl.z]

    # -- views -------------------------------------------------------------------------------

    @property
    def state(self) -> FloatArray:
        """x = [q; xi] of each variant, shape (K, 2n, 2) (m): a view."""
        out: FloatArray = self._x.reshape(2 * self.n, 2, self.K).transpose(2, 0, 1)
        return out

    @property
    def z(self) -> FloatArray:
        """z of each variant, shape (K, 2) (m): a view, to read at once."""
        out: FloatArray = self._z.T
        return out

    @property
    def shown(self) -> FloatArray:
        """The z each variant's operator is shown, shape (K, 2) (m): z itself without a
        display link, else what arrived over it (``Simulation.shown_view``)."""
        out: FloatArray = self._shown.T
        return out

    @property
    def qr(self) -> FloatArray:
        """q_r of each variant at the current tick, shape (K, 2) (m): a view."""
        out: FloatArray = self._qr.T
        return out

    def _wave(self) -> FloatArray:
        """S_ch of each variant before 1/m, (K,), in the variants' order."""
        wave = self.channel.wave
        return wave if self._perm is None else wave[self._inv]

    def _robot_storage(self) -> FloatArray:
        """S_rob of each variant (K,), q_r at the current tick."""
        qbar = self._x[0] - self._qr[None]
        xi = self._x[1]
        out: FloatArray = (
            0.5 * (np.einsum("ick,ick->k", qbar, qbar) + np.einsum("ick,ick->k", xi, xi)) / self._m
        )
        return out

    # -- the tick ----------------------------------------------------------------------------

    def step(self, u_h: FloatArray, out: FloatArray | None = None) -> FloatArray:
        """Send u_h (K, 2) m/s for one tick; return each variant's sample of the tick
        applied, rows (K, layout.width) (written into ``out`` when given), row i as
        ``Simulation(scenarios[i]).step(u_h[i])`` gives it.

        Raises ValueError naming the first variant whose command is not finite, before
        anything moves.
        """
        kk, n, h, rl = self.K, self.n, self.dt, self.layout
        u_in = np.asarray(u_h, dtype=np.float64)
        if u_in.shape != (kk, 2):
            raise ValueError(f"u_h: expected shape ({kk}, 2) (m/s), got {u_in.shape}")
        if not np.isfinite(u_in).all():  # one pass; the rows only to name the culprit
            i = int(np.flatnonzero(~np.isfinite(u_in).all(axis=1))[0])
            raise ValueError(
                f"u_h of variant {i} must be two finite numbers (m/s), got {u_in[i].tolist()}"
            )
        x, ch, cols = self._x, self.channel, self._cols
        u = cols[rl.u_h]
        np.copyto(u, u_in.T)
        if rl.uhsent is not None:
            np.copyto(cols[rl.uhsent], u)  # as sent, before the command link
        if self._commands:
            for i, link in self._commands:
                link.send(self.k, float(u[0, i]), float(u[1, i]))
                link.receive(self.k)
                u[:, i] = link.value
        # The row of this tick, assembled by column (one contiguous row of K per column)
        # and handed out transposed at the end.
        m = self._m
        z, qr = cols[rl.z], self._qr  # z of this tick, before the step
        loops = self._loops
        if loops is not None:
            loops["begin_row"](
                cols,
                x,
                ch.wave,
                self._inv,
                self._per_variant,
                self._w,
                self.k * h,
                qr,
                self._qr_sq,
                rl.t,
                rl.x.start,
                rl.S_ch,
                rl.W,
                rl.S_rob,
            )
        else:
            cols[rl.t] = self.k * h
            np.copyto(cols[rl.x], x.reshape(4 * n, kk))
            np.divide(self._wave(), m, out=cols[rl.S_ch])
            np.copyto(cols[rl.W], self._w)
        if rl.D is not None:
            np.divide(ch.dissipated[self._inv], m, out=cols[rl.D])
        if rl.zshown is not None:
            np.copyto(cols[rl.zshown], self._shown)
        z_new = self._z
        if loops is not None:
            mu = self._couple()
            loops["integrate"](
                x,
                mu,
                u,
                self._per_robot,
                self._eta,
                self._per_variant,
                self._capped,
                h,
                z_new,
                z,
                qr,
                self._w,
            )
        else:
            flat = cols[rl.x]
            srob = cols[rl.S_rob]
            _einsum("ek,ek->k", flat, flat, out=srob)
            sum_q = x[0].sum(axis=0)  # (2, K)
            mu = self._couple()
            # S_rob = (|x|^2 - 2 q_r . sum q + n |q_r|^2) / (2 m), as Simulation.step has it.
            tmp2 = self._tmp2
            np.multiply(sum_q, qr, out=tmp2)
            srob -= 2.0 * (tmp2[0] + tmp2[1])
            srob += n * self._qr_sq
            srob *= self._half_m
            # W += h (z - q_r) . u_h
            np.subtract(z, qr, out=tmp2)
            tmp2 *= u
            tmp2 *= h
            self._w += tmp2[0]
            self._w += tmp2[1]
            vel = self._vel
            np.multiply(self._delta, u[None], out=vel)
            np.add(mu[0], vel, out=vel)
            if self._capped:
                self._cap_speed(vel)
            np.add(x[1], mu[1], out=x[1])
            vel *= h
            self._eta += vel
            np.subtract(self._eta, self._offsets, out=x[0])
            np.multiply(self._acc_w, x[0], out=vel)
            vel.sum(axis=0, out=z_new)
        self.k += 1
        if self._moving:
            self._move_reference()
        if self._displays:
            np.copyto(self._shown, z_new)
            for i, link in self._displays:
                link.send(self.k, float(z_new[0, i]), float(z_new[1, i]))
                link.receive(self.k)
                self._shown[:, i] = link.value
        rows = rl.empty(kk) if out is None else out
        np.copyto(rows, cols.T)
        np.copyto(cols[rl.z], z_new)  # the next row's z
        if rl.qr is not None:
            np.copyto(cols[rl.qr], self._qr)
        return rows

    def _couple(self) -> FloatArray:
        """The channel's tick at the current state; mu (2, n, 2, K) in the variants' order."""
        ch, perm = self.channel, self._perm
        if perm is None:
            ch.couple()
            return ch.mu
        np.take(self._x, perm, axis=3, out=ch.x)
        ch.couple()
        np.take(ch.mu, self._inv, axis=3, out=self._mu)
        return self._mu

    def _cap_speed(self, vel: FloatArray) -> None:
        """Each robot's speed capped at its variant's ``robots.max_speed`` (``cap_rows``)."""
        speed = np.sqrt(vel[:, 0] * vel[:, 0] + vel[:, 1] * vel[:, 1])  # (n, K)
        over = speed > self._cap[None, :]
        if over.any():
            f = np.where(over, self._cap[None, :] / np.where(over, speed, 1.0), 1.0)
            vel *= f[:, None, :]

    def _move_reference(self) -> None:
        """q_r of the new tick and its supply (``Simulation._move_reference``): W +=
        (1/m) sum_i (|q_i - q_r[k+1]|^2 - |q_i - q_r[k]|^2) / 2 at the new state, and the
        change of S_ch's offsets."""
        i = self.k - self._qr_k0
        if not 0 <= i < len(self._qr_block):
            self._qr_k0, i = self.k, 0
            self._qr_block = np.stack([mo.block(self.k, QR_BLOCK) for mo in self._motions], axis=-1)
        new = self._qr_block[i]  # (2, K)
        old = self._qr
        s = self._x[0].sum(axis=0)
        a_sq = new[0] * new[0] + new[1] * new[1]
        b_sq = old[0] * old[0] + old[1] * old[1]
        self._w += (
            0.5 * (self.n * (a_sq - b_sq)) - ((new[0] - old[0]) * s[0] + (new[1] - old[1]) * s[1])
        ) / self._m
        self._qr = np.array(new)
        self._qr_sq = a_sq
        if self._perm is None:
            self._w += self.channel.move_reference(self._qr) / self._m
        else:
            supply = self.channel.move_reference(self._qr[:, self._perm])
            self._w += supply[self._inv] / self._m

    # -- what the runs report ----------------------------------------------------------------

    def contacts(self) -> list[dict[str, object]]:
        """Each variant's contact counts (``Contacts.as_dict``): none on the kinematic plant."""
        return [Contacts.zeros(self.n, nob).as_dict() for nob in self._obstacles]

    def link_summaries(self) -> list[dict[str, Any] | None]:
        """Each variant's ``Simulation.link_summary()``: None where the link layer is off."""
        return [None if sh is None else sh.link_summary() for sh in self._shadows]
