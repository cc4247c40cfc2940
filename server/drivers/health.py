"""What a driver reports to whoever runs it: its :class:`Health` (may the robots move, and
if not why), the :class:`DriverEvent` records for a trial's event log, and
:class:`DriverError` for what a driver cannot do.

Health and events flow from a driver's I/O side (link up or down, poses arriving or going
stale, the dead-man) through :class:`server.drivers.base.Driver` to the runner, which pauses
the trial and shows the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

EventKind = Literal["link-lost", "link-restored", "unhealthy", "healthy", "dead-man", "error"]


class DriverError(RuntimeError):
    """A driver that cannot do what was asked (bad configuration, closed, failed I/O)."""


@dataclass(frozen=True, slots=True)
class Health:
    """Whether the robots may move, and if not why.

    Attributes
    ----------
    ok : bool
        True when commands reach the robots as given.
    reason : str
        Empty when ok; else a sentence for the console and the trial's events, e.g.
        ``"pose from robot 3 is 0.41 s old (limit 0.2 s)"`` or ``"link lost: ..."``.
    link : bool
        Whether the link to the robots is up.
    pose_age : tuple of float, length n
        Seconds since each robot's latest pose arrived; ``inf`` before the first.
    """

    ok: bool
    reason: str = ""
    link: bool = True
    pose_age: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, object]:
        return {
            "ok": self.ok,
            "reason": self.reason,
            "link": self.link,
            "pose_age": [a if math.isfinite(a) else None for a in self.pose_age],
        }


@dataclass(frozen=True, slots=True)
class DriverEvent:
    """Something a trial's event log should record: when (``time.monotonic()`` s), what
    kind, and a sentence."""

    t: float
    kind: EventKind
    message: str
