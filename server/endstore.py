"""A live trial's end, stored: ``finished`` with its summary, or ``interrupted`` with why.

What flows through here: in, the :class:`server.ends.TrialEnd` of the trial's stepping (its
runner's, or a lost worker's) and the trial's own reason to be interrupted, if it was told
to stop so (the server shutting down, the storage failing); out, the rows stored (the
trial's state, ticks, timing and, when finished, its ``summary.json``; a ``finish`` or an
``interrupted`` event), why it is interrupted (None: finished) and the reason its last
status message gives. ``LiveTrial._on_end`` calls it in the thread that ended the stepping,
never on the event loop: a finished trial waits for the writer, so that whoever sees
``finished`` finds every sample.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
from typing import Any

from server.ends import TrialEnd
from server.recorder import Recorder
from server.rows import RowLayout
from server.scenario import Scenario
from server.summary import measure

log = logging.getLogger(__name__)

#: The reason of a trial that the server interrupted on its way out.
SHUTDOWN = "the server shut down"

#: Why a trial that would be finished is interrupted when the writer neither stored its end
#: nor said why.
NOT_STORED = "storage: the end of the trial was not stored"


def interrupted_by(end: TrialEnd, interrupting: str | None) -> str | None:
    """Why a trial whose stepping ended with ``end`` is interrupted (None: it finished):
    its stepping was lost (its worker died), an error ended its tick, else
    ``interrupting``, the reason it was stopped as interrupted (None: it was not)."""
    if end.lost is not None:
        return end.lost
    if end.error is not None:
        return f"error in the tick: {end.error}"
    return interrupting


def status_reason(end: TrialEnd, why: str | None) -> str:
    """The reason the trial's last status message gives: the error that ended its tick, why
    it is interrupted (but for a server shutdown), else the end's own (``duration``,
    ``stop``, ...)."""
    if end.error is not None and end.lost is None:
        return f"error: {end.error}"
    if why is not None and why != SHUTDOWN:
        return why
    return end.reason


def store_end(
    recorder: Recorder,
    trial: str,
    end: TrialEnd,
    why: str | None,
    *,
    scenario: Scenario,
    layout: RowLayout,
    s0: float,
    timing: dict[str, Any] | None,
    now: float,
) -> str | None:
    """Store the end of trial ``trial`` at wall time ``now``: ``finished`` with its summary
    (measured from its stored rows with ``scenario``, the one that drove it, ``layout`` and
    ``s0``) when ``why`` is None, else ``interrupted`` with ``why``. Return why it is
    interrupted: ``why``, or the storage's failure when a finished end was not stored (a
    trial whose samples are not all stored is never ``finished``). Blocks until the writer
    is done."""
    if why is None:
        finished = threading.Event()

        def finish(conn: sqlite3.Connection) -> None:
            summary = measure(
                conn, trial, layout, scenario, end.contacts, s0, end.ticks, timing, end.link_summary
            )
            conn.execute(
                "UPDATE trials SET state = 'finished', ended = ?, ticks = ?, summary = ?, "
                "timing = ? WHERE id = ?",
                (now, end.ticks, summary, None if timing is None else json.dumps(timing), trial),
            )
            conn.execute(
                "INSERT INTO events (trial, wall, t, kind, data) VALUES (?, ?, ?, 'finish', ?)",
                (trial, now, end.t, json.dumps({"reason": end.reason})),
            )

        # Not kept for later when the storage fails: it is interrupted below instead.
        recorder.submit(finish, after=finished.set, retry=False)
        _flush(recorder, trial)
        if not finished.is_set():
            why = recorder.failure or NOT_STORED
    if why is not None:
        # Stored now, or (the storage failing) as soon as it can be, after the samples.
        recorder.update_trial(trial, state="interrupted", ended=now, ticks=end.ticks, timing=timing)
        recorder.event(trial, end.t, "interrupted", {"reason": why})
        if end.lost is not None or end.error is not None or why.startswith("storage:"):
            log.error("trial %s interrupted at t = %.3f s: %s", trial, end.t, why)
        _flush(recorder, trial)
    return why


def _flush(recorder: Recorder, trial: str) -> None:
    try:
        recorder.flush()
    except Exception:
        log.exception("trial %s: writing its end failed", trial)
