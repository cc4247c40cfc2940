"""Who drives a live trial, and the u_h each tick gets from it: the one home of these rules,
whether the trial steps in the API process or in a worker process (``server.workerproc``).

- ``human``: the participant's command, as the dead-man rule applies it
  (``server.command.applied``), stale when it ran out;
- ``model``: the operator model's command (a trial created with ``operator``, or a model that
  took over when the participant left under ``display.on_disconnect = "model"``);
- ``zero``: nothing drives (and a ``model`` control without a model gives zero too).

A model that takes over is built fresh from the trial's scenario with the trial's current
gain and vmax (:func:`takeover_model`), and a live ``operator.gain``/``operator.vmax`` change
retunes a proportional model (:func:`retune`): the worker builds and retunes its own model by
the same functions, so the ticks it steps get exactly the commands the API process's would.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from server.operator import OperatorModel, Proportional, make_operator, with_operator
from server.scenario import Scenario

FloatArray = NDArray[np.float64]
Control = Literal["human", "model", "zero"]
#: The controls in the order the shared slot numbers them (``server.slots``).
CONTROLS: tuple[Control, ...] = ("human", "model", "zero")
#: u_h (m/s), the seq echoed, and stale (None: no human drives this tick).
Input = tuple[float, float, int, "bool | None"]


def steer(
    control: Control,
    model: OperatorModel | None,
    human: Callable[[], tuple[float, float, int, bool]],
    t: float,
    z: FloatArray,
    qr: FloatArray,
) -> Input:
    """u_h for the tick at trial time ``t`` (s) with z (m, shape (2,)) and q_r (m, shape
    (2,)): the participant's (``human()``) under ``human`` control, the model's under
    ``model``, else zero. Only the participant's ticks say whether they are stale."""
    if control == "human":
        return human()
    if control == "model" and model is not None:
        uh_x, uh_y = model.command(t, z, qr)
        return uh_x, uh_y, -1, None
    return 0.0, 0.0, -1, None


def initial_model(scenario: Scenario, spec: str | None) -> OperatorModel | None:
    """The model a trial created with ``operator = spec`` is driven by (None: none)."""
    return make_operator(with_operator(scenario, spec)) if spec else None


def takeover_model(scenario: Scenario, gain: float, vmax: float) -> OperatorModel:
    """The scenario's operator model, built now to take over from a participant who left,
    with the trial's current gain (1/s) and vmax (m/s)."""
    model = make_operator(scenario)
    retune(model, gain, vmax)
    return model


def retune(model: OperatorModel | None, gain: float, vmax: float) -> None:
    """A live ``operator.gain``/``operator.vmax`` change: a proportional model takes both;
    other models keep theirs (they were built from their own parameters)."""
    if isinstance(model, Proportional):
        model.gain, model.vmax = gain, vmax
