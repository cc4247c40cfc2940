"""The degraded rule: when a trial's timing says it did not run as it should have.

A trial is *degraded* when its real-time loop or its fan-out fell short of what a study can
rely on. Each check below compares one number of the trial's timing (``LiveTrial.timing``:
``runner.Timing.as_dict`` and ``Broadcaster.stats``) with one named threshold; each that
fails gives a reason, a sentence naming the threshold and both values. No reasons: not
degraded. The thresholds are those of issue 14's "done when" (lateness p99 < 2 ms, every
observer at least 97% of its frames, no frame loss for the participant) and the loop's own
limits:

- lateness p99 > ``DEGRADED_P99`` (2 ms);
- overruns / ticks > ``DEGRADED_OVERRUN_SHARE`` (1%);
- resyncs > ``DEGRADED_RESYNCS`` (0: the machine stalled for more than ``runner.RESYNC``);
- stale share > ``DEGRADED_STALE_SHARE`` (1% of the ticks a human drove had a command
  the dead-man rule zeroed, ``server.command.applied``);
- the worst observer's share of its frames < ``DEGRADED_OBSERVER_SHARE`` (97%);
- frames dropped for the participant > ``DEGRADED_PARTICIPANT_DROPPED`` (0).

A value exactly at its threshold is not degraded. A check whose number the timing lacks is
skipped: a trial recorded before these numbers existed (an old database's ``timing`` with
lateness, overruns and resyncs only) is judged by what it has, and a trial with no timing at
all (never started) is unknown (None).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: Most lateness p99 (s) of a trial that is not degraded.
DEGRADED_P99 = 2e-3
#: Most share of the ticks that overran (overruns / ticks).
DEGRADED_OVERRUN_SHARE = 0.01
#: Most resyncs.
DEGRADED_RESYNCS = 0
#: Most share of the human's ticks whose command was stale.
DEGRADED_STALE_SHARE = 0.01
#: Least share of its frames the worst observer got.
DEGRADED_OBSERVER_SHARE = 0.97
#: Most frames dropped for the participant.
DEGRADED_PARTICIPANT_DROPPED = 0


def _number(timing: Mapping[str, Any], key: str) -> float | None:
    value = timing.get(key)
    return None if isinstance(value, bool) or not isinstance(value, int | float) else value


def reasons(timing: Mapping[str, Any]) -> list[str]:
    """Why a trial of this ``timing`` is degraded (empty: it is not); see the module."""
    out: list[str] = []
    p99 = _number(timing, "lateness_p99")
    if p99 is not None and p99 > DEGRADED_P99:
        out.append(
            f"lateness p99 {p99 * 1e3:.3g} ms is over DEGRADED_P99 = {DEGRADED_P99 * 1e3:g} ms"
        )
    overruns, ticks = _number(timing, "overruns"), _number(timing, "ticks")
    if overruns is not None and ticks:
        share = overruns / ticks
        if share > DEGRADED_OVERRUN_SHARE:
            out.append(
                f"{overruns:g} overruns in {ticks:g} ticks ({share:.3%}) is over "
                f"DEGRADED_OVERRUN_SHARE = {DEGRADED_OVERRUN_SHARE:.0%}"
            )
    resyncs = _number(timing, "resyncs")
    if resyncs is not None and resyncs > DEGRADED_RESYNCS:
        out.append(f"{resyncs:g} resyncs is over DEGRADED_RESYNCS = {DEGRADED_RESYNCS}")
    stale = _number(timing, "stale_share")
    if stale is not None and stale > DEGRADED_STALE_SHARE:
        human = _number(timing, "human_ticks")
        of = "" if human is None else f" of {human:g} human ticks"
        out.append(
            f"a stale command on {stale:.3%}{of} is over "
            f"DEGRADED_STALE_SHARE = {DEGRADED_STALE_SHARE:.0%}"
        )
    observer = _number(timing, "observer_frame_share")
    if observer is not None and observer < DEGRADED_OBSERVER_SHARE:
        out.append(
            f"the worst observer got {observer:.3%} of its frames, under "
            f"DEGRADED_OBSERVER_SHARE = {DEGRADED_OBSERVER_SHARE:.0%}"
        )
    roles = timing.get("frames_by_role")
    participant = roles.get("participant") if isinstance(roles, Mapping) else None
    dropped = _number(participant, "dropped") if isinstance(participant, Mapping) else None
    if dropped is not None and dropped > DEGRADED_PARTICIPANT_DROPPED:
        out.append(
            f"{dropped:g} frames dropped for the participant is over "
            f"DEGRADED_PARTICIPANT_DROPPED = {DEGRADED_PARTICIPANT_DROPPED}"
        )
    return out


def of_record(timing: Mapping[str, Any] | None) -> list[str] | None:
    """A stored trial's reasons: those recorded with its timing; for a timing recorded
    before they were (no ``degraded`` key), the rule applied to what it has; None when the
    trial has no timing."""
    if timing is None:
        return None
    stored = timing.get("degraded")
    if isinstance(stored, list):
        return [str(r) for r in stored]
    return reasons(timing)
