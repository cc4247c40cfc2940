"""A worker process's main loop (server/workerproc.py), driven in this process: a ``Worker``
on one end of a pipe, the test on the other as the API process (``server.workers``) would
be, and each trial's slot made here as ``ProcessRunner`` makes it. What comes back: the
replies and failures of requests, the batches of raw rows with their timing, the links, and
each trial's end."""

from __future__ import annotations

import pickle
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing import Pipe
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import pytest

from server.ends import TrialEnd
from server.overrides import apply_overrides
from server.runner import Timing
from server.scenario import Scenario
from server.simulation import Simulation
from server.slots import Slot
from server.steering import initial_model, retune, takeover_model
from server.workerproc import BATCH, PICKLED, PRIORITIES, Create, Out, Worker
from tests.servers import FAST

SPEC = "proportional:gain=1.0"


def scenario() -> Scenario:
    return Scenario.parse(FAST)


@contextmanager
def worker(grouped: bool = True) -> Iterator[Connection]:
    """A Worker (index 3) serving one end of a pipe on a thread; the other end."""
    ours, theirs = Pipe()
    w = Worker(theirs, 3, grouped)
    thread = threading.Thread(target=w.serve, name="test-worker", daemon=True)
    thread.start()
    try:
        yield ours
    finally:
        ours.send(("close", 0, 0))
        thread.join(5)
        assert not thread.is_alive()
        ours.close()


def read(conn: Connection) -> tuple[Any, ...]:
    """The next message: ("batch", header, rows) or the unpickled tuple."""
    # Every message comes within a tick or a links period; a bound, not a timing.
    assert conn.poll(5), "the worker sent nothing for 5 s"
    data = conn.recv_bytes()
    if data[:1] == b"B":
        head = BATCH.unpack_from(data)
        rows = np.frombuffer(data, np.float64, offset=BATCH.size).reshape(head[4], -1)
        return ("batch", head, rows)
    assert data[:1] == PICKLED
    msg: tuple[Any, ...] = pickle.loads(data[1:])
    return msg


def until(conn: Connection, kind: str, seen: list[tuple[Any, ...]]) -> tuple[Any, ...]:
    """Read until a message of ``kind``, past only the ones a running trial sends by itself
    (batches, links); every message read goes to ``seen``."""
    while True:
        msg = read(conn)
        seen.append(msg)
        if msg[0] == kind:
            return msg
        assert msg[0] in ("batch", "links"), f"expected {kind!r}, got {msg!r}"


def create(slot: Slot, s: Scenario, ticks: int, ops: tuple[Any, ...] = ()) -> Create:
    return Create(
        trial="t9",
        scenario=s,
        operator=SPEC,
        ticks=ticks,
        deadman=0.5,
        slot=slot.name,
        width=Simulation(s, live=True).layout.width,
        ops=ops,
        realtime=False,
    )


@pytest.mark.parametrize("change", ["none", "retune", "take_over"])
def test_a_trial_steps_to_its_end_and_sends_every_row_with_its_timing(change: str) -> None:
    s = scenario()
    width = Simulation(s, live=True).layout.width
    slot = Slot.create(width)
    # A change made before the start, replayed by the worker before the first tick.
    ops: tuple[Any, ...] = {
        "none": (),
        "retune": (("retune", 2.0, 0.3),),
        "take_over": (("take_over", s, 1.5, 0.4),),
    }[change]
    try:
        with worker() as conn:
            slot.put_command((0.0, 0.0, -1, float("-inf")), "model")
            conn.send(("create", 0, 7, create(slot, s, 60, ops)))
            conn.send(("start", 0, 7))
            seen: list[tuple[Any, ...]] = []
            (_, handle, end) = until(conn, "end", seen)
            tick = slot.tick()
    finally:
        slot.close()
    assert handle == 7 and isinstance(end, TrialEnd)
    assert (end.reason, end.ticks, end.error, end.lost) == ("duration", 60, None, None)
    assert end.timing is not None and end.timing.ticks == 60
    assert end.timing.priority == "normal"  # realtime=False: no priority asked for
    batches = [m for m in seen if m[0] == "batch"]
    heads = [m[1] for m in batches]
    assert [h[2] for h in heads] == [7] * len(heads)  # the handle
    assert sum(h[4] for h in heads) == 60  # k0 of each batch: the rows before it
    assert [h[3] for h in heads] == np.cumsum([0] + [h[4] for h in heads[:-1]]).tolist()
    # Each batch's timing is the runner's so far: its ticks, its priority by index.
    last = heads[-1]
    assert last[5] == 60 and PRIORITIES[last[1]] == end.timing.priority
    assert (last[6], last[7]) == (end.timing.overruns, end.timing.resyncs)
    # The rows are what the API process would have stepped, to the bit: the model drives
    # (the control the slot holds), from the same scenario.
    rows = np.concatenate([m[2] for m in batches])
    here = Simulation(s, live=True)
    model = initial_model(s, SPEC)
    if change == "retune":
        retune(model, 2.0, 0.3)
    elif change == "take_over":
        model = takeover_model(s, 1.5, 0.4)
    assert model is not None
    expected = here.layout.empty(60)
    for k in range(60):
        here.step(model.command(k * s.sim.dt, here.z_view, here.qr_view), expected[k])
    np.testing.assert_array_equal(rows, expected)
    assert not np.all(rows[:, here.layout.z] == rows[0, here.layout.z])  # z moved
    # The slot's newest tick is the last one stepped.
    assert tick is not None and tick.stepped == 60 and tick.latest.k == 59


def test_requests_are_answered_between_ticks_and_failures_name_the_worker() -> None:
    s = scenario()
    slot = Slot.create(Simulation(s, live=True).layout.width)
    seen: list[tuple[Any, ...]] = []
    try:
        with worker() as conn:
            # Changes made before the start are replayed in order at the create.
            ops = (("halt",), ("retune", 2.0, 0.5))
            conn.send(("create", 0, 1, create(slot, s, 100_000, ops)))
            conn.send(("start", 0, 1))
            conn.send(("pause", 11, 1))
            (_, rid, t) = until(conn, "reply", seen)
            assert rid == 11 and isinstance(t, float) and t >= 0.0
            conn.send(("halt", 12, 1))
            assert until(conn, "reply", seen) == ("reply", 12, t)  # paused: the same time
            conn.send(("retune", 13, 1, 3.0, 0.25))
            assert until(conn, "reply", seen) == ("reply", 13, t)
            conn.send(("take_over", 14, 1, s, 1.0, 1.0))
            assert until(conn, "reply", seen) == ("reply", 14, t)
            changed = Scenario.parse(apply_overrides(s.model_dump(), {"channel.delay": 0.2}))
            conn.send(("relink", 15, 1, changed))
            (_, rid, (t2, delays)) = until(conn, "reply", seen)
            assert rid == 15 and t2 == t and delays == [0.2] * len(s.edge_list())
            conn.send(("bogus", 16, 1))
            assert until(conn, "failed", seen) == (
                "failed",
                16,
                "bogus failed in worker 3: ValueError(\"unknown change 'bogus'\")",
            )
            conn.send(("pause", 17, 99))  # a trial this worker has not (it ended meanwhile)
            assert until(conn, "reply", seen) == ("reply", 17, None)
            conn.send(("resume", 18, 1))
            assert until(conn, "reply", seen) == ("reply", 18, t)
            conn.send(("estop", 19, 1))
            (_, rid, t3) = until(conn, "reply", seen)
            assert rid == 19 and t3 >= t
            conn.send(("halt", 0, 1))  # request id 0: no reply
            conn.send(("stop", 20, 1))
            end = until(conn, "end", seen)
            assert until(conn, "reply", seen) == ("reply", 20, None)  # after the end
            assert end[1] == 1 and end[2].reason == "stop" and end[2].ticks * s.sim.dt == t3
    finally:
        slot.close()
    replies = [m for m in seen if m[0] in ("reply", "failed")]
    assert [m[1] for m in replies] == list(range(11, 21))  # none for request id 0


@pytest.mark.parametrize("grouped", [True, False])
def test_a_workers_trials_share_its_tick_group_or_each_have_a_thread(grouped: bool) -> None:
    s = scenario()
    width = Simulation(s, live=True).layout.width
    slots = [Slot.create(width) for _ in range(2)]
    seen: list[tuple[Any, ...]] = []
    try:
        with worker(grouped) as conn:
            for handle, slot in enumerate(slots, 1):
                slot.put_command((0.0, 0.0, -1, float("-inf")), "model")
                conn.send(("create", 0, handle, create(slot, s, 30 * handle)))
            for handle in (1, 2):
                conn.send(("start", 0, handle))
            ends = [until(conn, "end", seen), until(conn, "end", seen)]
            conn.send(("ticks", 5, 0))
            (_, rid, timing) = until(conn, "reply", seen)
    finally:
        for slot in slots:
            slot.close()
    assert sorted((e[1], e[2].reason, e[2].ticks) for e in ends) == [
        (1, "duration", 30),
        (2, "duration", 60),
    ]
    assert rid == 5
    if not grouped:
        assert timing is None  # a thread per trial: no group to tell of
        return
    # One thread stepped both: every tick of the two, in at most as many rounds.
    assert timing["steps"] == 90 and 60 <= timing["rounds"] <= 90
    assert timing["priority"] == "normal"  # realtime=False: no priority asked for


def test_a_create_that_fails_ends_the_trial_naming_the_worker() -> None:
    s = scenario()
    with worker() as conn:
        conn.send(("create", 5, 2, create_named("no-such-slot", s)))
        (_, handle, end) = until(conn, "end", [])
        assert not conn.poll(0.2)  # no reply besides the end
    assert handle == 2
    assert (end.reason, end.ticks, end.t, end.contacts, end.link_summary, end.timing) == (
        "error",
        0,
        0.0,
        None,
        None,
        None,
    )
    assert end.error.startswith("worker 3 could not build the trial: ")
    assert "no-such-slot" in end.error


def create_named(name: str, s: Scenario) -> Create:
    return Create(
        trial="t9",
        scenario=s,
        operator=None,
        ticks=10,
        deadman=0.5,
        slot=name,
        width=Simulation(s, live=True).layout.width,
        ops=(),
        realtime=False,
    )


def test_a_running_trial_sends_its_links() -> None:
    s = scenario()
    slot = Slot.create(Simulation(s, live=True).layout.width)
    try:
        with worker() as conn:
            conn.send(("create", 0, 4, create(slot, s, 100_000)))
            conn.send(("start", 0, 4))
            seen: list[tuple[Any, ...]] = []
            (_, handle, snap, t) = until(conn, "links", seen)
            assert handle == 4 and t >= 0.0 and snap.m == float(Simulation(s).network.m)
            conn.send(("stop", 1, 4))
            assert until(conn, "end", seen)[2].reason == "stop"
            assert until(conn, "reply", seen) == ("reply", 1, None)
    finally:
        slot.close()


def test_a_message_to_a_closed_pipe_is_dropped() -> None:
    ours, theirs = Pipe()
    ours.close()
    out = Out(theirs)
    timing = Timing(1, 0, 0, 0.0, 0.0, 0.0, "normal")
    out.batch(1, 0, np.zeros((1, 3)), timing)  # the server is gone: nothing raised
    out.message(("end", 1, None))
    theirs.close()


@pytest.mark.parametrize("priority", PRIORITIES)
def test_a_batch_header_packs_the_timing(priority: str) -> None:
    ours, theirs = Pipe()
    try:
        timing = Timing(
            ticks=40,
            overruns=3,
            resyncs=1,
            lateness_p50=0.001,
            lateness_p99=0.004,
            lateness_max=0.02,
            priority=priority,
            stale_share=0.25,
            human_ticks=20,
        )
        rows = np.arange(6.0).reshape(2, 3)
        Out(theirs).batch(9, 38, rows, timing)
        msg = read(ours)
    finally:
        ours.close()
        theirs.close()
    assert msg[1] == (
        b"B",
        PRIORITIES.index(priority),
        9,
        38,
        2,
        40,
        3,
        1,
        20,
        5,
        0.001,
        0.004,
        0.02,
    )
    np.testing.assert_array_equal(msg[2], rows)


def test_main_ignores_the_servers_signals_and_serves_until_close(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # main() sets what a fresh worker process needs; here it runs on the test's main thread
    # (signal handlers are set only there), everything it changes put back after; the test
    # process's objects are not frozen.
    import gc
    import signal
    import sys

    from server.workerproc import SWITCH_INTERVAL, main

    frozen: list[int] = []
    monkeypatch.setattr(gc, "freeze", lambda: frozen.append(1))
    ours, theirs = Pipe()
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    interval = sys.getswitchinterval()
    try:
        ours.send(("close", 0, 0))
        main(theirs, 3)  # returns once it read close
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
        assert sys.getswitchinterval() == pytest.approx(SWITCH_INTERVAL)
        assert frozen == [1]  # what the forkserver imported, once
    finally:
        signal.signal(signal.SIGINT, before[0])
        signal.signal(signal.SIGTERM, before[1])
        sys.setswitchinterval(interval)
        ours.close()
        theirs.close()
