"""Who drives a live trial (server/steering.py): the participant, the model or nobody, and
the models that take over or are retuned, the same in the API process and in a worker."""

from __future__ import annotations

import numpy as np
import pytest

from server.operator import Idle, Proportional
from server.overrides import apply_overrides
from server.scenario import Scenario
from server.steering import CONTROLS, initial_model, retune, steer, takeover_model
from tests.servers import FAST

Z = np.array([2.0, 1.0])
QR = np.array([2.3, 1.4])


def human() -> tuple[float, float, int, bool]:
    return 0.25, -0.5, 7, True


def test_each_control_gives_its_input() -> None:
    model = Proportional(gain=1.0, vmax=10.0, dt=0.01)
    assert steer("human", model, human, 0.0, Z, QR) == (0.25, -0.5, 7, True)
    ux, uy, seq, stale = steer("model", model, human, 0.0, Z, QR)
    assert (ux, uy) == pytest.approx((0.3, 0.4)) and seq == -1 and stale is None
    assert steer("model", None, human, 0.0, Z, QR) == (0.0, 0.0, -1, None)
    assert steer("zero", model, human, 0.0, Z, QR) == (0.0, 0.0, -1, None)
    assert CONTROLS == ("human", "model", "zero")  # the slot's numbering


def test_the_models_of_a_trial() -> None:
    s = Scenario.parse(FAST)
    assert initial_model(s, None) is None
    driven = initial_model(s, "proportional:gain=2.5")
    assert isinstance(driven, Proportional) and driven.gain == 2.5 and driven.vmax == 1.0
    taken = takeover_model(s, 0.75, 0.5)
    assert isinstance(taken, Proportional) and (taken.gain, taken.vmax) == (0.75, 0.5)
    retune(taken, 2.0, 0.25)
    assert (taken.gain, taken.vmax) == (2.0, 0.25)
    idle = takeover_model(Scenario.parse(apply_overrides(FAST, {"operator.model": "none"})), 1, 1)
    assert isinstance(idle, Idle)
    retune(idle, 3.0, 3.0)  # a model without a gain keeps what it has
    assert not hasattr(idle, "gain")
    retune(None, 1.0, 1.0)  # no model: nothing to retune
