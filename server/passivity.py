"""The energy arithmetic of a receiver's passive-hold and controlled lanes, tick by tick
(docs/model.md, "Receiving over a link"): what each passive-hold reservoir takes in and pays
out, and the passivity controller's damping.

Everything else a receiver does is decided from the arrivals alone (server/arrivals.py); these
lanes need the energies of the waves, so ``Passivity.tick`` runs on them, and on them alone,
at every tick of a block whose plan has ``special`` (a controller on some lane, or a
reservoir that may hold energy). Arrays of shape (S,) are these S lanes' (``lanes``, indices
into the receiver's H); energies before the paper's 1/m, in m^2.

Without a reservoir that may hold energy, the controller's test at a tick needs only the
energies of the waves it uses and of the newest received, all sent before they arrive: so
``ahead`` tests, at once, every tick whose waves have all been sent, with the same float
operations as ``tick`` (running maxima and sums are exact in any grouping that keeps their
order), and ``tick`` runs only where the controller acts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from server.arrivals import Plan, accumulate_rows
from server.lanes import TDPA_SLACK

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


class Passivity:
    """The passive-hold and controlled lanes of a receiver.

    Parameters
    ----------
    ph, tdpa : arrays with shape (H,)
        Which lanes are passive-hold, which are controlled.
    reservoir : array with shape (H,)
        What the reservoirs hold now.
    c_rows : array with shape (2, H, 2)
        Each lane's rest wave, in V's row order.
    actions : array with shape (H,)
        The receiver's count of the controller's actions (added to here).
    ahead_loop : optional
        server/tickkernel.py's ``controller_ahead`` for ``ahead`` (the same bits).
    """

    def __init__(
        self,
        ph: BoolArray,
        tdpa: BoolArray,
        reservoir: FloatArray,
        c_rows: FloatArray,
        actions: IntArray,
        ahead_loop: Callable[..., Any] | None = None,
    ) -> None:
        special = ph | tdpa
        self._ahead_loop = ahead_loop  # tickkernel's compiled ``ahead``, or None: numpy's
        self.lanes = np.flatnonzero(special)
        self._tdpa = tdpa[self.lanes]
        self._tdpa_any = bool(self._tdpa.any())
        self._all_tdpa = bool(self._tdpa.all())
        self._ph = ph[self.lanes]
        self._ph_any = bool(self._ph.any())
        self._every = len(self.lanes) == len(ph)  # every lane is one of these
        self._pos = np.cumsum(special) - 1  # a lane's place among these
        self.res = reservoir[self.lanes].copy()
        self.rsum = float(self.res.sum())
        self._c = c_rows
        self._actions = actions
        self.given = np.zeros((1, len(self.lanes)))
        self._given_now = self.given[0]
        self._seen = np.zeros(len(self.lanes))

    def start(self, pl: Plan, given: FloatArray, seen: FloatArray) -> None:
        """A new block, from the receiver's sums so far (``given``, ``seen`` shape (H,))."""
        spec = pl.special
        assert spec is not None
        sp = self.lanes

        def cols(a: NDArray[Any]) -> NDArray[Any]:
            """These lanes' columns: the plan's own arrays (read only) when they are all."""
            return a if self._every else a[:, sp]

        self._planned = cols(pl.planned)
        self._used = cols(spec.used)
        self._prev = cols(spec.prev)
        self._newest = cols(pl.newest)
        if self._ph_any:
            self._gap = np.where(self._ph, cols(spec.gap), 0.0)
            self._gap_any = rows_of(np.any(self._gap > 0, axis=1))
        else:  # no reservoir pays: the same zeros
            self._gap = np.zeros((pl.ticks, len(sp)))
            self._gap_any = [False] * pl.ticks
        self._phrep = cols(spec.ph_repeat)
        self._phrep_any = rows_of(np.any(self._phrep, axis=1))
        self._wpos = self._pos[pl.waste_lane]
        # the newest send tick any of these lanes has received by each tick (nondecreasing):
        # ``ahead`` may test tick i from tick k on once this is below k
        self._newest_sig = cols(pl.newest_sig).max(axis=1) - pl.k0 if len(sp) else None
        # given after each tick of the block (row 0: before it), for the receiver's sums
        self.given = np.empty((pl.ticks + 1, len(sp)))
        self.given[0] = given[sp]
        self._given_now = self.given[0]
        self._seen = seen[sp]

    def ahead(self, pl: Plan, i: int, energy: FloatArray, esent: FloatArray) -> int:
        """Block ticks i, i + 1, ... as far as their waves have all been sent (``esent``
        summed up to tick k0 + i): run the controller's test on them at once; the ticks
        before the first where it acts are done (as ``tick`` would do them: nothing is
        scaled, the energy given is summed). Returns that tick (or the first not tested),
        which ``tick`` must then do. Only for a plan that is not ``live``."""
        assert not pl.live and self._newest_sig is not None
        end = int(np.searchsorted(self._newest_sig, i, side="left"))
        end = max(end, i + 1)  # tick i's waves were sent before it
        if self._ahead_loop is not None:  # tickkernel's controller_ahead: the same bits
            self.given[i] = self._given_now
            j, seen_j = self._ahead_loop(
                energy, esent, self._planned, self._newest, self._tdpa, self._all_tdpa,
                TDPA_SLACK, self.given, self._seen, i, end,
            )  # fmt: skip
            if j:
                self._given_now, self._seen = self.given[i + j], seen_j
            return int(i + j)
        plan_e = energy[self._planned[i:end]]  # (m, S)
        seen = accumulate_rows(np.maximum, esent[self._newest[i:end]])
        np.maximum(seen, self._seen, out=seen)
        run = np.empty((end - i + 1, len(self.lanes)))
        run[0] = self._given_now
        run[1:] = plan_e
        given = accumulate_rows(np.add, run)  # given[j]: before tick i + j
        avail = seen - given[:-1]
        act = plan_e > avail + TDPA_SLACK * seen
        if not self._all_tdpa:
            act &= self._tdpa
        acts = act.any(axis=1)
        j = int(acts.argmax()) if acts.any() else end - i
        if j:
            rows = self.given[i + 1 : i + j + 1]
            rows[...] = given[1 : j + 1]
            self._given_now = rows[-1]
            self._seen = seen[j - 1].copy()
        return i + j

    def tick(
        self,
        pl: Plan,
        i: int,
        a: int,
        b: int,
        energy: FloatArray,
        esent: FloatArray,
        out: FloatArray,
    ) -> float:
        """Block tick i (its unused arrivals ``pl.waste_*[a:b]``): the reservoirs, what they
        pay, the controller; scales these lanes' waves in ``out`` (shape (2, H, 2)).
        ``energy``, ``esent``: the receiver's pools (flat). Returns what the controller
        damped (to D)."""
        ef = energy
        plan_e = ef[self._planned[i]]
        g2: FloatArray | None = None
        damped = 0.0
        if pl.live:
            res = self.res
            if b > a:
                ph = pl.waste_ph[a:b]
                w = ef[pl.waste_ix[a:b][ph]]
                res += np.bincount(self._wpos[a:b][ph], weights=w, minlength=len(res))
            if self._gap_any[i]:
                e_c = ef[self._used[i]]
                # f^2 = sigma_k - sigma_{k-1} in ticks; above 1 only what the reservoir pays
                pay = np.minimum(self._gap[i] * e_c, res)
                res -= pay
                g2 = np.where(pay > 0, 1.0 + pay / np.where(e_c > 0, e_c, 1.0), 1.0)
                plan_e = plan_e + pay
            if self._phrep_any[i]:
                rep = self._phrep[i]
                e_prev = ef[self._prev[i]]
                # all of the last wave if the reservoir holds it, else all it holds
                give = np.where(rep, np.minimum(e_prev, res), 0.0)
                a2 = np.where(e_prev > 0, give / np.where(e_prev > 0, e_prev, 1.0), 1.0)
                res -= give
                plan_e = plan_e + give
                g2 = np.where(rep, a2, 1.0 if g2 is None else g2)
            self.rsum = float(res.sum())
        if self._tdpa_any:
            seen = self._seen
            np.maximum(seen, esent[self._newest[i]], out=seen)
            avail = seen - self._given_now
            act = plan_e > avail + TDPA_SLACK * seen
            if not self._all_tdpa:
                act &= self._tdpa
            if act.any():
                b2 = np.where(act, np.maximum(avail, 0.0) / np.where(act, plan_e, 1.0), 1.0)
                damped = float(((1.0 - b2) * plan_e).sum())
                plan_e = b2 * plan_e
                g2 = b2 if g2 is None else g2 * b2
                self._actions[self.lanes[act]] += 1
        given = self.given[i + 1]
        np.add(self._given_now, plan_e, out=given)
        self._given_now = given
        if g2 is not None:
            scaled = g2 != 1.0
            if scaled.any():
                lanes = self.lanes[scaled]
                f = np.sqrt(g2[scaled])[None, :, None]
                c = self._c[:, lanes]
                # u = c + f (m - c); exactly m where f = 1, so an untouched link changes nothing
                out[:, lanes] = c + f * (out[:, lanes] - c)
        return damped


def rows_of(flags: BoolArray) -> list[bool]:
    """A row's flags as Python bools (read once a tick, cheaper than numpy's)."""
    return [bool(v) for v in flags.tolist()]
