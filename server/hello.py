"""The ``hello`` message a client gets when it joins a live trial: what its role may see of
the trial's scenario, display and state (``protocol.Hello``). A participant gets only what
``[display]`` shows it, and a trial time that does not say how late its frames are
(``LiveTrial.shown_t``); observers and the experimenter get everything, and the columns of
the rows."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from server import protocol
from server.protocol import HEARTBEAT

if TYPE_CHECKING:
    from server.trial import LiveTrial

#: The ``[display]`` flags a participant may have switched off (the others see all).
SHOWN = ("z", "reference", "obstacles", "trail", "robots", "graph", "condition")


def hello(trial: LiveTrial, role: str) -> dict[str, Any]:
    """The ``hello`` of a client of ``role`` joining ``trial`` now (event loop)."""
    s, d = trial.scenario, trial.display
    sees_all = role != "participant"
    show = {k: (True if sees_all else bool(getattr(d, k))) for k in SHOWN}
    msg: dict[str, Any] = protocol.hello(
        role=role,
        trial=trial.id,
        state=trial.state,
        t=trial.runner.t if sees_all else trial.shown_t(),
        dt=s.sim.dt,
        rate=d.rate,
        field={"width": s.field.width, "height": s.field.height},
        display=show,
        vmax=trial.vmax,
        deadman=d.deadman,
        command_rate=d.command_rate,
        heartbeat=HEARTBEAT,
        drag_gain=d.drag_gain,
        control=trial.control,
    )
    if show["reference"]:
        qr = trial.sim.layout.qr  # the rows carry q_r iff it moves
        moving = qr is not None
        # q_r at join: the newest tick's, never delayed (as the frames' qr).
        at = trial.runner.latest.row[qr].tolist() if qr is not None else s.reference.position
        msg["reference"] = list(at)
        msg["reference_moves"] = moving
        msg["tolerance"] = s.reference.tolerance
    if show["obstacles"]:
        msg["obstacles"] = [o.model_dump(mode="json") for o in s.obstacles]
    if show["trail"]:
        trail = trial.broadcaster.trail if sees_all else trial.broadcaster.shown_trail
        msg["trail"] = list(trail.points)
    if show["robots"]:
        msg["robots"] = {
            "count": s.robots.count,
            "radius": s.robots.radius,
            "accessible": list(s.robots.accessible),
            "offsets": [list(p) for p in s.offset_list()],
        }
    if show["graph"]:
        msg["graph"] = [list(e) for e in s.edge_list()]
    if show["condition"]:
        msg["condition"] = trial.record.condition
    if sees_all:
        msg["participant"] = trial.record.participant
        msg["scenario"] = trial.record.scenario_name
        msg["columns"] = trial.sim.layout.columns()
    return msg
