"""The websocket fan-out (server/broadcast.py) without a server: a client's slot and queue,
each role's frame from a sample row, the trail, and the broadcaster's display clock."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np
import orjson
import pytest

from server import broadcast, fanclient, protocol
from server.broadcast import TRAIL_POINTS, TRAIL_SPACING, Broadcaster, Client, Frames, Trail
from server.frameclock import FrameClock
from server.framestats import FRAME_LATENCY_BIN, FrameStats
from server.linkwatch import LINKS_RATE
from server.protocol import Role
from server.rows import RowLayout
from server.runner import Latest
from server.scenario import Scenario
from server.shown import ShownRing
from server.simulation import Simulation
from tests.servers import FAST

OFFSETS = [[0.3, 0.2], [0.0, 0.15], [-0.35, 0.175], [-0.4, -0.2], [0.0, -0.175], [0.35, -0.1]]


def scenario(**display: Any) -> Scenario:
    return Scenario.parse({**FAST, "robots": {"offsets": OFFSETS}, "display": display})


def tick(s: Scenario, k: int = 3, seq: int = 41) -> Latest:
    """The runner's newest tick after k + 1 ticks of u_h = (0.2, -0.1)."""
    sim = Simulation(s)
    for _ in range(k):
        sim.step((0.2, -0.1))
    return Latest(k, sim.step((0.2, -0.1)).row.copy(), seq)


def named(s: Scenario, row: np.ndarray) -> dict[str, float]:
    return dict(zip(Simulation(s).layout.columns(), row.tolist(), strict=True))


# -- Client ----------------------------------------------------------------------------------


class Socket:
    def __init__(self, fail_close: bool = False) -> None:
        self.log: list[str] = []
        self.fail_close = fail_close

    async def send(self, text: str) -> None:
        self.log.append(text)
        await asyncio.sleep(0)

    async def close(self, code: int, reason: str) -> None:
        if self.fail_close:
            raise ConnectionError("gone")
        self.log.append(f"close {code} {reason}")


def test_control_messages_go_in_order_before_the_newest_frame() -> None:
    async def run() -> tuple[Socket, Client]:
        sock = Socket()
        client = Client("participant", sock.send, sock.close)
        assert not client.sees_all
        client.offer_frame("f1")
        client.send("hello")
        client.offer_frame("f2")  # f1 never went out: dropped for f2
        client.send("status")
        pump = asyncio.create_task(client.pump())
        while "f2" not in sock.log:
            await asyncio.sleep(0)
        client.offer_frame("f3")
        while "f3" not in sock.log:
            await asyncio.sleep(0)
        client.send("bye")
        client.close(1000, "done")
        client.send("after the close")
        client.offer_frame("f4")
        await asyncio.wait_for(pump, 5)
        return sock, client

    sock, client = asyncio.run(run())
    assert sock.log == ["hello", "status", "f2", "f3", "bye", "close 1000 done"]
    assert (client.frames_sent, client.frames_dropped) == (2, 1)


def test_each_send_hands_off_first_and_each_dropped_frame_is_counted() -> None:
    async def run() -> tuple[list[str], Client]:
        log: list[str] = []

        async def send(text: str) -> None:
            log.append(text)

        client = Client("observer", send, Socket().close, handoff=lambda: log.append("handoff"))
        for k in range(4):
            client.offer_frame(f"f{k}")  # three never went out
        client.send("hello")
        pump = asyncio.create_task(client.pump())
        while "f3" not in log:
            await asyncio.sleep(0)
        client.close(1000, "done")
        await asyncio.wait_for(pump, 5)
        return log, client

    log, client = asyncio.run(run())
    assert log == ["handoff", "hello", "handoff", "f3"]
    assert client.frames_dropped == 3


def test_a_close_on_a_gone_socket_ends_the_pump_quietly() -> None:
    async def run() -> Socket:
        sock = Socket(fail_close=True)
        client = Client("observer", sock.send, sock.close)
        assert client.sees_all and Client("experimenter", sock.send, sock.close).sees_all
        client.send("last")
        client.close(1011, "x")
        await asyncio.wait_for(client.pump(), 5)
        return sock

    assert asyncio.run(run()).log == ["last"]


# -- Frames ----------------------------------------------------------------------------------


def test_a_participant_frame_shows_z_and_the_echo_by_default() -> None:
    s = scenario()
    latest = tick(s)
    msg = Frames(s, 1.25).participant(latest, 99.5)
    assert (msg["type"], msg["v"]) == ("frame", 1)  # as sent: the model would default v
    cols = named(s, latest.row)
    parsed = protocol.parse_server(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))
    assert isinstance(parsed, protocol.Frame)
    assert parsed.model_dump(exclude_none=True) == {
        "v": 1,
        "type": "frame",
        "t": cols["t"],
        "k": 3,
        "ts": 99.5,
        "u": (cols["uh_x"], cols["uh_y"]),
        "seq": 41,
        "z": (cols["z_x"], cols["z_y"]),
    }
    assert cols["t"] == pytest.approx(0.03) and cols["uh_x"] == 0.2


def test_a_participant_frame_shows_the_robots_when_the_display_says() -> None:
    s = scenario(z=False, robots=True)
    latest = tick(s)
    msg = Frames(s, 0.0).participant(latest, 1.0)
    cols = named(s, latest.row)
    assert "z" not in msg
    q = np.array([[cols[f"q{i}_x"], cols[f"q{i}_y"]] for i in range(1, 7)])
    np.testing.assert_array_equal(msg["q"], q)
    np.testing.assert_allclose(msg["eta"], q + np.array(OFFSETS), rtol=0, atol=1e-15)


def test_an_observer_frame_carries_every_robot_the_energy_and_the_metrics() -> None:
    s = scenario(z=False)  # the display flags are the participant's: observers see all
    latest = tick(s)
    frames = Frames(s, 2.5)
    msg = frames.observer(latest, 7.0, {"samples": 4}, 3)
    assert (msg["type"], msg["v"]) == ("frame", 1)
    cols = named(s, latest.row)
    parsed = protocol.parse_server(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))
    assert isinstance(parsed, protocol.Frame)
    assert (parsed.t, parsed.k, parsed.ts, parsed.seq) == (cols["t"], 3, 7.0, 41)
    assert parsed.u == (cols["uh_x"], cols["uh_y"]) and parsed.z == (cols["z_x"], cols["z_y"])
    q = [(cols[f"q{i}_x"], cols[f"q{i}_y"]) for i in range(1, 7)]
    xi = [(cols[f"xi{i}_x"], cols[f"xi{i}_y"]) for i in range(1, 7)]
    assert parsed.q == q and parsed.xi == xi
    np.testing.assert_allclose(parsed.eta, np.array(q) + OFFSETS, rtol=0, atol=1e-15)
    assert parsed.energy is not None and parsed.energy.model_dump() == {
        "S_rob": cols["S_rob"],
        "S_ch": cols["S_ch"],
        "W": cols["W"],
        "S0": 2.5,
    }
    assert parsed.metrics == {"samples": 4} and parsed.overruns == 3
    assert cols["W"] != 0.0 and cols["S_ch"] != cols["S_rob"]


# -- Trail -----------------------------------------------------------------------------------


def test_the_trail_keeps_a_point_every_spacing() -> None:
    trail = Trail()
    for k in range(25):
        trail.add(k * 0.01, np.array([k, -k]))
    # t = 0, 0.05, 0.10, 0.15, 0.20 (a point is due at t, give or take 1e-12).
    assert trail.points == [(0.0, 0.0), (5.0, -5.0), (10.0, -10.0), (15.0, -15.0), (20.0, -20.0)]
    assert trail.spacing == TRAIL_SPACING == 0.05


def test_a_full_trail_drops_every_other_point_and_doubles_its_spacing() -> None:
    trail = Trail()
    for k in range(TRAIL_POINTS - 1):
        trail.add(k * TRAIL_SPACING, np.array([k, 0.0]))
    assert len(trail.points) == TRAIL_POINTS - 1 and trail.spacing == TRAIL_SPACING
    trail.add((TRAIL_POINTS - 1) * TRAIL_SPACING, np.array([TRAIL_POINTS - 1, 0.0]))
    assert len(trail.points) == TRAIL_POINTS // 2 and trail.spacing == 2 * TRAIL_SPACING
    assert [p[0] for p in trail.points[:3]] == [0.0, 2.0, 4.0]
    # The next point was due the old spacing after the last one; then every new spacing.
    t_last = (TRAIL_POINTS - 1) * TRAIL_SPACING
    for dt, kept in [(0.5, False), (1.0, True), (2.0, False), (2.9, False), (3.0, True)]:
        before = len(trail.points)
        trail.add(t_last + dt * TRAIL_SPACING, np.array([-dt, 0.0]))
        assert len(trail.points) == before + kept, dt
    assert trail.points[-2:] == [(-1.0, 0.0), (-3.0, 0.0)]


# -- Broadcaster -----------------------------------------------------------------------------


class Counting(Frames):
    def __init__(self, s: Scenario) -> None:
        super().__init__(s, 0.5)
        self.built: list[str] = []

    def participant(self, latest: Latest, ts: float) -> dict[str, Any]:
        self.built.append("participant")
        return super().participant(latest, ts)

    def observer(
        self,
        latest: Latest,
        ts: float,
        metrics: dict[str, Any] | None,
        overruns: int,
        links: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        self.built.append("observer")
        return super().observer(latest, ts, metrics, overruns, links)


class Slot(Client):
    """A client that only records what it is offered (no socket, no pump)."""

    def __init__(self, role: Any, log: list[tuple[str, str]]) -> None:
        super().__init__(role, Socket().send, Socket().close)
        self.log = log

    def offer_frame(self, text: str, at: float | None = None, wire: bytes | None = None) -> None:
        self.log.append((self.role, text))

    def send(self, text: str) -> None:
        self.log.append((f"{self.role} control", text))

    def close(self, code: int, reason: str) -> None:
        self.log.append((f"{self.role} close", f"{code} {reason}"))


def fan_out(s: Scenario) -> tuple[Broadcaster, Counting, list[Latest]]:
    frames = Counting(s)
    now = [tick(s, 0, -1)]
    b = Broadcaster(frames, lambda: now[0], lambda: ({"samples": 1}, 2), rate=50.0)
    assert b.period == 1.0 / 50.0
    return b, frames, now


def test_one_encoding_per_role_and_the_participant_first() -> None:
    async def run() -> None:
        s = scenario()
        b, frames, now = fan_out(s)
        log: list[tuple[str, str]] = []
        observers = [Slot("observer", log) for _ in range(3)]
        participant = Slot("participant", log)
        for c in [*observers, participant]:
            b.add(c)
        # Each joining client got the newest frame at once, as its role sees it.
        assert [r for r, _ in log] == ["observer"] * 3 + ["participant"]
        joined = {r: protocol.parse_server(t) for r, t in log}
        assert isinstance(joined["observer"], protocol.Frame) and joined["observer"].q
        assert isinstance(joined["participant"], protocol.Frame)
        assert joined["participant"].q is None and joined["participant"].k == 0
        log.clear()
        frames.built.clear()
        now[0] = tick(s, 5, 9)
        b.publish()
        assert frames.built.count("participant") == 1 and frames.built.count("observer") == 1
        assert [r for r, _ in log] == ["participant"] + ["observer"] * 3
        texts = {r: t for r, t in log}
        seen = protocol.parse_server(texts["participant"])
        full = protocol.parse_server(texts["observer"])
        assert isinstance(seen, protocol.Frame) and seen.k == 5 and seen.q is None
        assert isinstance(full, protocol.Frame) and full.k == 5 and full.overruns == 2
        assert full.metrics == {"samples": 1}
        b.publish()  # the same tick again: nothing new to send
        assert len(log) == 4
        b.discard(observers[0])
        now[0] = tick(s, 6, 10)
        b.publish()
        assert len(log) == 7

    asyncio.run(run())


def test_the_trail_grows_with_no_one_watching_and_starts_over_on_reset() -> None:
    async def run() -> None:
        s = scenario()
        b, _, now = fan_out(s)
        for k in (0, 1, 5, 10):
            now[0] = tick(s, k, -1)
            b.publish()
        z = [named(s, tick(s, k).row) for k in (0, 5, 10)]
        assert b.trail.points == [(c["z_x"], c["z_y"]) for c in z]
        log: list[tuple[str, str]] = []
        b.add(Slot("observer", log))
        b.reset(Counting(s))
        assert b.trail.points == []
        b.publish()  # k = 10 again, but a new simulation: published
        assert len(log) == 2 and len(b.trail.points) == 1

    asyncio.run(run())


def test_control_messages_reach_every_client_as_its_role_sees_them() -> None:
    async def run() -> None:
        s = scenario()
        b, _, _ = fan_out(s)
        log: list[tuple[str, str]] = []
        b.add(Slot("participant", log))
        b.add(Slot("experimenter", log))
        log.clear()
        b.send_all(lambda sees_all: {"type": "status", "all": sees_all, "x": np.array([1.5])})
        assert sorted(log) == [
            ("experimenter control", '{"type":"status","all":true,"x":[1.5]}'),
            ("participant control", '{"type":"status","all":false,"x":[1.5]}'),
        ]
        log.clear()
        b.close_all(1000, "trial finished")
        assert sorted(log) == [
            ("experimenter close", "1000 trial finished"),
            ("participant close", "1000 trial finished"),
        ]

    asyncio.run(run())


def test_the_task_starts_once_and_stops() -> None:
    async def run() -> None:
        b, _, _ = fan_out(scenario())
        b.start()
        task = b._task
        assert task is not None and task.get_name() == "broadcast"
        b.start()
        assert b._task is task
        await asyncio.sleep(0)
        await b.aclose()
        assert task.cancelled() and b._task is None
        await b.aclose()  # again: nothing to do

    asyncio.run(run())


class Stop(Exception):
    pass


def test_frames_leave_on_display_deadlines_and_never_burst(monkeypatch: pytest.MonkeyPatch) -> None:
    """The broadcaster's loop on a clock of our own: a frame every period, on the grid of
    the period; a publish that takes long makes the next one go at once; one that falls
    behind by more than a whole period skips the frames it missed instead of sending them in
    a burst, and the frames after it stay on the grid."""
    clock = [100.0]
    sleeps: list[float] = []
    published: list[float] = []
    costs = {2: 0.015, 5: 0.05, 7: 0.03}  # s spent in publish number 2, 5 and 7

    async def sleep_until(on: Any, when: float) -> None:
        assert on is loop  # the loop's clock, not another
        sleeps.append(round(when - 100.0, 9))
        clock[0] = when

    loop = SimpleNamespace(time=lambda: clock[0], call_soon=lambda f: f())
    monkeypatch.setattr(broadcast, "asyncio", SimpleNamespace(get_running_loop=lambda: loop))
    monkeypatch.setattr(broadcast, "sleep_until", sleep_until)
    b, _, _ = fan_out(scenario())  # 50 Hz: period 20 ms

    # The participant's clock like the observers' here (both due at each wake-up): this
    # is the observers' rule (the participant's: the test after this one).
    b.participant_clock = FrameClock(b.period, b.clock.retry)

    def publish(later: Any, participant: bool, seeing: bool) -> tuple[bool, bool]:
        assert participant and seeing
        published.append(round(clock[0] - 100.0, 9))
        clock[0] += costs.get(len(published), 0.0)
        if len(published) == 9:
            raise Stop
        return True, True

    monkeypatch.setattr(b, "_publish", publish)
    with pytest.raises(Stop):
        asyncio.run(b._run())
    # 2 took 15 ms: 3 waits only 5 ms, until its deadline. 5 took 50 ms: 6 (due at 0.12) is
    # 30 ms late, more than a period: it is skipped, and 7 (due at 0.14) goes at once; 8
    # keeps its deadline (0.16). 8 took 30 ms: 9 (0.18) goes at once, 10 ms late (less than
    # a period), and 10 keeps its deadline.
    assert published == [0.02, 0.04, 0.06, 0.08, 0.10, 0.15, 0.16, 0.19, 0.20]
    assert sleeps == [0.02, 0.04, 0.06, 0.08, 0.10, 0.16, 0.20]
    assert b.clock.late == 1 and b.clock.idle == 0


# -- the participant's display link and the observers' links block ----------------------------


def rows_of(layout: RowLayout, ticks: int, dt: float) -> np.ndarray:
    """Rows whose every column says its tick (t = k dt, the rest k + column / 100), with
    zshown of tick k = z of tick k - 3 (what a 3-tick display link shows)."""
    rows = np.empty((ticks, layout.width))
    for k in range(ticks):
        rows[k] = k + np.arange(layout.width) / 100
        rows[k, layout.t] = k * dt
    assert layout.zshown is not None
    for k in range(ticks):
        rows[k, layout.zshown] = rows[max(0, k - 3), layout.z]
    return rows


def test_a_delayed_participant_frame_is_the_shown_ticks_state() -> None:
    s = scenario(robots=True)
    layout = RowLayout(6, ("D", "zshown"))
    rows = rows_of(layout, 12, s.sim.dt)
    ring = ShownRing(layout.width, lag=3, dt=s.sim.dt)
    for k in range(12):
        ring.put(k, rows[k])
    frames = Frames(s, 0.0, layout, shown=ring.get)
    msg = frames.participant(Latest(11, rows[11], 5, shown=8), 2.0)
    assert (msg["t"], msg["k"], msg["seq"], msg["ts"]) == (8 * s.sim.dt, 8, 5, 2.0)
    np.testing.assert_array_equal(msg["z"], rows[8, layout.z])
    np.testing.assert_array_equal(msg["u"], rows[8, layout.u_h])
    np.testing.assert_array_equal(msg["q"], layout.positions(rows[8]))
    assert protocol.parse_server(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))
    # Observers see the newest tick.
    seen = frames.observer(Latest(11, rows[11], 5, shown=8), 2.0, None, 0)
    assert seen["k"] == 11 and seen["t"] == 11 * s.sim.dt


def test_a_shown_tick_older_than_the_ring_falls_back_to_zshown_without_robots() -> None:
    s = scenario(robots=True)
    layout = RowLayout(6, ("D", "zshown"))
    rows = rows_of(layout, 12, s.sim.dt)
    frames = Frames(s, 0.0, layout, shown=lambda k: None)
    msg = frames.participant(Latest(11, rows[11], 5, shown=8), 2.0)
    assert (msg["t"], msg["k"]) == (8 * s.sim.dt, 8)
    np.testing.assert_array_equal(msg["z"], rows[8, layout.z])  # the row's zshown
    assert "q" not in msg and "eta" not in msg
    # No display link (shown None or the tick itself): the newest tick, as before.
    for shown in (None, 11):
        plain = frames.participant(Latest(11, rows[11], 5, shown=shown), 2.0)
        assert plain["k"] == 11
        np.testing.assert_array_equal(plain["z"], rows[11, layout.z])


LINKS_BLOCK = {
    "active": True,
    "observer": np.array([[0.1, -0.2], [0.0, 0.3]]),
    "emitted": np.array([[1.0, 2.0], [3.0, 4.0]]),
    "given": np.array([[0.9, 2.2], [3.0, 3.7]]),
    "lost": np.array([[1, 2], [0, 0]]),
    "actions": np.array([[0, 0], [0, 0]]),
    "broken": [True, False],
    "dissipated": 0.5,
}


def test_an_observer_frame_with_links_is_a_protocol_frame() -> None:
    s = scenario()
    msg = Frames(s, 0.0).observer(tick(s), 1.0, None, 0, LINKS_BLOCK)
    parsed = protocol.parse_server(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))
    assert isinstance(parsed, protocol.Frame) and parsed.links is not None
    assert parsed.links.observer == [(0.1, -0.2), (0.0, 0.3)]
    assert parsed.links.broken == [True, False] and parsed.links.lost == [(1, 2), (0, 0)]
    assert "links" not in Frames(s, 0.0).observer(tick(s), 1.0, None, 0)


def test_the_links_are_looked_at_at_links_rate_and_only_observers_get_them() -> None:
    s = scenario()
    ticks = iter(range(10_000))
    looked: list[int] = []

    def links() -> dict[str, Any]:
        looked.append(1)
        return LINKS_BLOCK

    def latest() -> Latest:
        return Latest(next(ticks), tick(s).row, -1)

    async def run() -> tuple[list[str], list[str]]:
        b = Broadcaster(Frames(s, 0.0), latest, lambda: (None, 0), rate=60.0, links=links)
        seen: dict[str, list[str]] = {"participant": [], "observer": []}
        for role in seen:
            c = Client(role, Socket().send, Socket().close)  # type: ignore[arg-type]
            c.offer_frame = lambda text, at, wire=None, log=seen[role]: log.append(text)  # type: ignore[method-assign]
            b.clients.add(c)
        for _ in range(60):
            b.publish()
        return seen["participant"], seen["observer"]

    part, obs = asyncio.run(run())
    assert len(looked) == LINKS_RATE  # 60 frames at 60 Hz: a second, every sixth frame
    assert sum('"links"' in t for t in obs) == len(looked)
    assert not any('"links"' in t for t in part)
    # Without clients the links are still looked at (the passivity events are stored).
    looked.clear()
    b = Broadcaster(Frames(s, 0.0), latest, lambda: (None, 0), rate=60.0, links=links)
    for _ in range(12):
        b.publish()
    assert len(looked) == 2


def test_the_shown_trail_is_the_z_the_participant_was_shown() -> None:
    s = scenario()
    layout = RowLayout(6, ("D", "zshown"))
    rows = rows_of(layout, 40, s.sim.dt)  # zshown of tick k: z of tick k - 3
    at = iter(range(40))

    def latest() -> Latest:
        k = next(at)
        return Latest(k, rows[k], -1, max(0, k - 3))

    b = Broadcaster(Frames(s, 0.0, layout), latest, lambda: (None, 0), rate=60.0)
    for _ in range(38):  # ticks 0..37, shown up to 34
        b.publish()
    # A point every 0.05 s = 5 ticks: the same z at the same times, the shown trail's
    # reached 3 ticks later (z of tick 35 is not shown yet).
    assert len(b.trail.points) == 8 and len(b.shown_trail.points) == 7
    assert b.shown_trail.points == b.trail.points[:7]
    assert b.trail.points[1] == tuple(rows[5, layout.z].tolist())


# -- a moving reference (issue 12): q_r rides the frames ------------------------------------


def qr_rows(layout: RowLayout, ticks: int, dt: float) -> np.ndarray:
    """Rows as ``rows_of``'s, with q_r of tick k = (1 + k / 100, 2 - k / 100)."""
    rows = rows_of(layout, ticks, dt)
    assert layout.qr is not None
    for k in range(ticks):
        rows[k, layout.qr] = (1.0 + k / 100, 2.0 - k / 100)
    return rows


def test_a_moving_reference_rides_the_frames_of_every_role_shown_it() -> None:
    layout = RowLayout(6, ("D", "zshown", "qr"))
    rows = qr_rows(layout, 5, 0.01)
    latest = Latest(4, rows[4], 2)
    for s in (scenario(), scenario(reference=True)):
        frames = Frames(s, 0.0, layout)
        for msg in (frames.participant(latest, 1.0), frames.observer(latest, 1.0, None, 0)):
            parsed = protocol.parse_server(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))
            assert isinstance(parsed, protocol.Frame) and parsed.qr == (1.04, 1.96), msg
    # A participant not shown q_r gets none of it; observers see everything.
    hidden = Frames(scenario(reference=False), 0.0, layout)
    assert "qr" not in hidden.participant(latest, 1.0)
    np.testing.assert_array_equal(hidden.observer(latest, 1.0, None, 0)["qr"], (1.04, 1.96))


def test_a_delayed_participant_frame_carries_the_current_q_r() -> None:
    """The display link delays z and the robots, never the task: the frame of shown tick 8
    sent at tick 11 carries tick 11's q_r, also when the ring no longer holds tick 8."""
    s = scenario(robots=True)
    layout = RowLayout(6, ("D", "zshown", "qr"))
    rows = qr_rows(layout, 12, s.sim.dt)
    ring = ShownRing(layout.width, lag=3, dt=s.sim.dt)
    for k in range(12):
        ring.put(k, rows[k])
    latest = Latest(11, rows[11], 5, shown=8)
    for got in (ring.get, lambda k: None):
        msg = Frames(s, 0.0, layout, shown=got).participant(latest, 2.0)
        assert msg["k"] == 8
        np.testing.assert_array_equal(msg["z"], rows[8, layout.z])
        np.testing.assert_array_equal(msg["qr"], rows[11, layout.qr])
        assert tuple(msg["qr"]) == (1.11, 1.89)
        assert protocol.parse_server(orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY))


def test_a_still_reference_leaves_every_frame_as_it_was() -> None:
    """motion = "none": the rows carry no q_r and no frame a ``qr`` key (today's bytes)."""
    s = scenario(robots=True)
    latest = tick(s)
    frames = Frames(s, 0.0)
    assert frames.layout.qr is None
    part = frames.participant(latest, 1.0)
    assert list(part) == ["type", "v", "t", "k", "ts", "u", "seq", "z", "q", "eta"]
    seen = frames.observer(latest, 1.0, None, 0)
    assert list(seen) == [
        *("type", "v", "t", "k", "ts", "u", "seq", "z", "q", "eta", "xi", "energy"),
        *("metrics", "overruns"),
    ]
    assert b"qr" not in orjson.dumps(part, option=orjson.OPT_SERIALIZE_NUMPY)


def test_without_a_ring_or_z_shown_a_delayed_frame_falls_back_to_what_it_may_show() -> None:
    layout = RowLayout(6, ("D", "zshown"))
    rows = rows_of(layout, 12, 0.01)
    late = Latest(11, rows[11], 5, shown=8)
    # No ring at all (a display link switched on live): the shown tick's zshown, no robots.
    msg = Frames(scenario(robots=True), 0.0, layout).participant(late, 2.0)
    assert msg["k"] == 8 and "q" not in msg
    np.testing.assert_array_equal(msg["z"], rows[11, layout.zshown])
    # A display that hides z hides it in the fallback too.
    hidden = Frames(scenario(z=False), 0.0, layout, shown=lambda k: None).participant(late, 2.0)
    assert hidden["k"] == 8 and "z" not in hidden


def test_a_live_layout_without_a_shown_tick_trails_the_newest_z() -> None:
    """Rows with zshown (every live trial's) but no display link: the shown trail is z."""
    s = scenario()
    layout = RowLayout(6, ("D", "zshown"))
    rows = rows_of(layout, 12, s.sim.dt)
    at = iter(range(12))

    def latest() -> Latest:
        k = next(at)
        return Latest(k, rows[k], -1)

    b = Broadcaster(Frames(s, 0.0, layout), latest, lambda: (None, 0), 60.0)
    for _ in range(12):
        b.publish()
    assert b.shown_trail.points == b.trail.points and len(b.trail.points) == 3


def test_below_links_rate_frames_every_frame_looks_at_the_links() -> None:
    s = scenario()
    ticks = iter(range(100))
    looked: list[int] = []
    b = Broadcaster(
        Frames(s, 0.0),
        lambda: Latest(next(ticks), tick(s).row, -1),
        lambda: (None, 0),
        rate=12.0,  # round(12 / LINKS_RATE) = 1
        links=lambda: looked.append(1) or LINKS_BLOCK,  # type: ignore[func-returns-value]
    )
    for _ in range(4):
        b.publish()
    assert len(looked) == 4


# -- what the fan-out delivered (FrameStats) --------------------------------------------------


class Ticking:
    """A stand-in for the ``time`` module: ``monotonic`` advances by ``step`` each call."""

    def __init__(self, step: float) -> None:
        self.now = 100.0
        self.step = step

    def monotonic(self) -> float:
        self.now += self.step
        return self.now

    def time(self) -> float:
        return 1.7e9


def test_a_frames_latency_runs_from_its_encoding_to_the_end_of_its_send(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = Ticking(0.0)
    monkeypatch.setattr(broadcast, "time", clock)
    monkeypatch.setattr(fanclient, "time", clock)

    async def run() -> Client:
        sent: list[str] = []

        async def send(text: str) -> None:
            clock.now += 0.004  # the send takes 4 ms
            sent.append(text)

        client = Client("observer", send, Socket().close)
        client.frame_stats = stats = FrameStats()
        client.offer_frame("f1", at=clock.now - 0.001)  # encoded 1 ms before it is offered
        pump = asyncio.create_task(client.pump())
        while "f1" not in sent:
            await asyncio.sleep(0)
        client.offer_frame("f2")  # no stamp: encoded now
        while "f2" not in sent:
            await asyncio.sleep(0)
        client.close(1000, "done")
        await asyncio.wait_for(pump, 5)
        assert stats.latency.total == 2 and stats.latency.largest == pytest.approx(0.005)
        bins = [i for i, n in enumerate(stats.latency.counts) for _ in range(n)]
        assert bins == sorted(int(x / FRAME_LATENCY_BIN) for x in (0.005, 0.004)), bins
        return client

    client = asyncio.run(run())
    assert (client.frames_offered, client.frames_sent, client.frames_dropped) == (2, 2, 0)


def test_a_client_without_stats_sends_all_the_same() -> None:
    async def run() -> Client:
        sock = Socket()
        client = Client("observer", sock.send, sock.close)
        client.offer_frame("f1")
        client.close(1000, "done")
        client._ready.set()
        pump = asyncio.create_task(client.pump())
        await asyncio.wait_for(pump, 5)
        return client

    client = asyncio.run(run())
    assert client.frame_stats is None and client.frames_offered == 1


def test_the_broadcasters_stats_count_each_role_and_the_clients_that_left(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = Ticking(0.0)
    monkeypatch.setattr(broadcast, "time", clock)
    monkeypatch.setattr(fanclient, "time", clock)

    async def run() -> None:
        s = scenario()
        b, _, now = fan_out(s)
        log: list[tuple[str, str]] = []
        slow = Client("observer", Socket().send, Socket().close)  # never pumped: drops
        participant = Slot("participant", log)
        for c in (slow, participant):
            b.add(c)
        assert slow.frame_stats is b.frame_stats is participant.frame_stats
        for k in range(1, 4):
            now[0] = tick(s, k, k)
            b.publish()
        got = b.stats()
        assert got["frames_by_role"]["observer"] == {"offered": 4, "sent": 0, "dropped": 3}
        assert got["observer_frame_share"] == 0.0
        assert got["frame_latency_p50"] is None  # nothing went out
        b.discard(slow)
        b.discard(slow)  # twice: counted once
        assert slow not in b.clients
        after = b.stats()
        assert after["frames_by_role"]["observer"] == {"offered": 4, "sent": 0, "dropped": 3}
        assert after["observer_frame_share"] == 0.0  # the worst, though it left
        # The participant's Slot records its offers (no counters): none counted.
        assert after["frames_by_role"]["participant"]["offered"] == 0

    asyncio.run(run())


class Stamped(Client):
    """A client that records each frame's encoding stamp (no socket, no pump)."""

    def __init__(self, role: Any, log: list[tuple[str, float | None]]) -> None:
        super().__init__(role, Socket().send, Socket().close)
        self.log = log

    def offer_frame(self, text: str, at: float | None = None, wire: bytes | None = None) -> None:
        self.log.append((self.role, at))


def test_each_publish_stamps_its_frames_once_before_encoding(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = Ticking(1.0)  # every reading of the clock is a second later
    monkeypatch.setattr(broadcast, "time", clock)
    monkeypatch.setattr(fanclient, "time", clock)

    async def run() -> None:
        s = scenario()
        b, _, now = fan_out(s)
        log: list[tuple[str, float | None]] = []
        b.add(Stamped("observer", log))
        b.add(Stamped("participant", log))
        assert log == [("observer", 101.0), ("participant", 102.0)]  # each join its own
        log.clear()
        now[0] = tick(s, 1, 1)
        b.publish()
        assert log == [("participant", 103.0), ("observer", 103.0)]

    asyncio.run(run())


# -- the frames' direct write (Client's ``wire``) ---------------------------------------------


class Wired:
    """A client's wire: what was written, and what the next write answers."""

    def __init__(self, answer: bool | None = True) -> None:
        self.written: list[bytes] = []
        self.answer = answer

    def __call__(self, frame: bytes) -> bool | None:
        if self.answer:
            self.written.append(frame)
        return self.answer


def payload(frame: bytes) -> bytes:
    """A whole unmasked frame's payload (RFC 6455 5.2)."""
    n = frame[1]
    return frame[2:] if n < 126 else frame[4:] if n == 126 else frame[10:]


def test_a_frame_with_nothing_queued_before_it_goes_on_the_wire_at_once() -> None:
    async def run() -> None:
        sock, wire, stats = Socket(), Wired(), FrameStats()
        client = Client("observer", sock.send, sock.close, wire=wire)
        client.frame_stats = stats
        client.offer_frame("f1", wire=b"F1")
        assert wire.written == [b"F1"] and sock.log == []  # no task needed
        assert (client.frames_offered, client.frames_sent, client.frames_dropped) == (1, 1, 0)
        assert stats.latency.total == 1
        client.offer_frame("f2")  # no bytes for the wire: the slot, sent by the task
        assert wire.written == [b"F1"]
        pump = asyncio.create_task(client.pump())
        while client.frames_sent < 2:
            await asyncio.sleep(0)
        assert sock.log == ["f2"]
        pump.cancel()

    asyncio.run(run())


def test_a_frame_never_overtakes_a_control_message_queued_before_it() -> None:
    async def run() -> None:
        sock, wire = Socket(), Wired()
        client = Client("participant", sock.send, sock.close, wire=wire)
        client.send("hello")
        client.offer_frame("f1", wire=b"F1")  # behind the hello: the slot
        assert wire.written == []
        pump = asyncio.create_task(client.pump())
        while client.frames_sent < 1:
            await asyncio.sleep(0)
        assert sock.log == ["hello", "f1"]
        client.offer_frame("f2", wire=b"F2")  # nothing queued now: the wire
        assert wire.written == [b"F2"] and sock.log == ["hello", "f1"]
        pump.cancel()

    asyncio.run(run())


def test_a_frame_waits_while_the_task_is_sending() -> None:
    async def run() -> None:
        release = asyncio.Event()
        log: list[str] = []

        async def slow_send(text: str) -> None:
            log.append(text)
            await release.wait()

        wire = Wired()
        client = Client("observer", slow_send, Socket().close, wire=wire)
        client.send("status")
        pump = asyncio.create_task(client.pump())
        while not log:
            await asyncio.sleep(0)
        client.offer_frame("f1", wire=b"F1")  # the status is still going out
        assert wire.written == [] and client.frames_dropped == 0
        release.set()
        while "f1" not in log:
            await asyncio.sleep(0)
        assert log == ["status", "f1"]
        pump.cancel()

    asyncio.run(run())


def test_a_frame_the_wire_skips_is_counted_dropped_and_one_it_declines_takes_the_slot() -> None:
    async def run() -> None:
        sock, wire = Socket(), Wired(answer=False)
        client = Client("observer", sock.send, sock.close, wire=wire)
        client.offer_frame("f1", wire=b"F1")  # the client has not taken the last one
        assert (client.frames_offered, client.frames_sent, client.frames_dropped) == (1, 0, 1)
        assert not client._ready.is_set()  # nothing for the task
        wire.answer = None  # cannot now (an urgent request in flight)
        client.offer_frame("f2", wire=b"F2")
        assert client._frame == "f2" and client._ready.is_set()
        wire.answer = True
        client.offer_frame("f3", wire=b"F3")  # replaces f2, not yet sent
        assert wire.written == [b"F3"] and client._frame is None
        assert (client.frames_offered, client.frames_sent, client.frames_dropped) == (3, 1, 2)

    asyncio.run(run())


def test_after_a_close_nothing_goes_on_the_wire() -> None:
    async def run() -> None:
        sock, wire = Socket(), Wired()
        client = Client("observer", sock.send, sock.close, wire=wire)
        client.close(1000, "bye")
        await client.pump()
        client.offer_frame("f1", wire=b"F1")
        assert wire.written == [] and sock.log == ["close 1000 bye"]

    asyncio.run(run())


def test_publish_writes_one_wire_frame_per_role_and_says_whether_the_tick_was_new() -> None:
    async def run() -> None:
        s = scenario()
        b, _, now = fan_out(s)
        wires = {role: Wired() for role in ("participant", "observer", "experimenter")}
        clients = {r: Client(r, Socket().send, Socket().close, wire=w) for r, w in wires.items()}  # type: ignore[arg-type]
        for c in clients.values():
            b.clients.add(c)
        now[0] = tick(s, 2, 5)
        assert b.publish() is True
        assert b.publish() is False  # the same tick again
        for role, w in wires.items():
            (frame,) = w.written
            assert frame[0] == 0x81
            msg = orjson.loads(payload(frame))
            assert msg["type"] == "frame" and msg["k"] == 2
            assert ("eta" in msg) == (role != "participant")
        assert wires["observer"].written == wires["experimenter"].written

    asyncio.run(run())


#: Tries of a scheduling property on a possibly loaded machine.
WINDOWS = 3


def test_fan_outs_at_one_rate_wake_in_the_same_loop_turn() -> None:
    async def run() -> list[str]:
        s = scenario()
        loop = asyncio.get_running_loop()
        order: list[str] = []
        ks = {"a": 0, "b": 0}
        pending = [False]

        def mark() -> None:  # runs once every callback ready in this turn has run
            order.append("|")
            pending[0] = False

        def latest(name: str) -> Latest:
            if not pending[0]:
                pending[0] = True
                loop.call_soon(mark)
            ks[name] += 1
            order.append(name)
            return Latest(ks[name], tick(s).row, -1)

        fans = []
        for name in ("a", "b"):
            fan = Broadcaster(
                Frames(s, 0.0), lambda name=name: latest(name), lambda: (None, 0), rate=20.0
            )
            fan.start()
            fans.append(fan)
            await asyncio.sleep(0.013)  # b starts 13 ms after a
        order.append("S")  # both run from here on
        await asyncio.sleep(0.2)
        for fan in fans:
            await fan.aclose()
        return order

    def paired(turns: list[str]) -> bool:
        return len(turns) >= 3 and all(
            set(t) == {"a", "b"} and t.count("a") == t.count("b") for t in turns
        )

    # A loaded machine (CI) can stall the loop mid-run, and the catch-up after it splits
    # turns: the rule holds if one of a few 0.2 s windows is clean. Two clocks (b's 13 ms
    # after a's) never share a turn, so a broken rule fails every window.
    tried: list[list[str]] = []
    for _ in range(WINDOWS):
        order = asyncio.run(run())
        # (The turn that S fell in may be cut by it: it is left out.)
        tried.append([t for t in "".join(order).split("S", 1)[1].split("|")[1:] if t])
        # Every turn that published had both trials' frames, as many of each (a stall of
        # more than a period makes each publish twice in one turn: the frame due, then the
        # next).
        if paired(tried[-1]):
            break
    assert paired(tried[-1]), tried


def test_in_a_shared_turn_every_trials_participant_goes_before_any_observer() -> None:
    """Trials whose frames are due together write their participants' frames first, then
    their observers': a participant does not wait behind the other trials' observers."""

    async def run() -> list[str]:
        s = scenario()
        log: list[tuple[str, str]] = []
        ks = [0]

        def latest() -> Latest:  # a new tick at every look
            ks[0] += 1
            return Latest(ks[0], tick(s).row, -1)

        fans = [Broadcaster(Frames(s, 0.0), latest, lambda: (None, 0), 20.0) for _ in "abc"]
        for fan in fans:
            for role in ("observer", "participant", "observer"):
                fan.add(Slot(role, log))
        log.clear()
        for fan in fans:
            fan.start()
        for _ in range(100):  # until three display frames went (20 Hz), at most 5 s
            await asyncio.sleep(0.05)
            if len(log) >= 27:
                break
        for fan in fans:
            await fan.aclose()
        return [role for role, _ in log]

    roles = asyncio.run(run())
    # (A turn the closing cut short may follow: only the first three are whole.)
    turns = [roles[i : i + 9] for i in range(0, 27, 9)]
    for turn in turns:  # one frame per client of each trial, the three participants' first
        assert turn == ["participant"] * 3 + ["observer"] * 6, roles
    # (A publish called on its own, as the tests above do, still offers every role at once.)


def test_the_loop_looks_again_on_the_loops_clock_until_a_tick_lands(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The broadcaster's loop on a clock of our own: a frame that found no new tick looks
    again every half tick (dt = 10 ms: 5 ms) until one lands; the frames after it stay on
    the grid."""
    clock = [100.0]
    slept: list[float] = []
    looks: list[float] = []
    fresh = iter([True, False, False, True, True, False, False, False, True, True])

    async def sleep_until(on: Any, when: float) -> None:
        assert on is loop  # the loop's clock, not another
        slept.append(round(when - 100.0, 9))
        clock[0] = when

    loop = SimpleNamespace(time=lambda: clock[0], call_soon=lambda f: f())
    monkeypatch.setattr(broadcast, "asyncio", SimpleNamespace(get_running_loop=lambda: loop))
    monkeypatch.setattr(broadcast, "sleep_until", sleep_until)
    b, _, _ = fan_out(scenario())  # 50 Hz: period 20 ms; retry 5 ms

    b.participant_clock = FrameClock(b.period, b.clock.retry)  # the observers' rule here

    def publish(later: Any, participant: bool, seeing: bool) -> tuple[bool, bool]:
        assert participant and seeing
        looks.append(round(clock[0] - 100.0, 9))
        try:
            new = next(fresh)
        except StopIteration:
            raise Stop from None
        return new, new

    monkeypatch.setattr(b, "_publish", publish)
    with pytest.raises(Stop):
        asyncio.run(b._run())
    # 0.02 new; 0.04 none, again at 0.045 none, 0.05 new; 0.06 new; 0.08 none, 0.085 and
    # 0.09 none, 0.095 new; 0.10 new; then the end of the made-up ticks.
    assert looks == [0.02, 0.04, 0.045, 0.05, 0.06, 0.08, 0.085, 0.09, 0.095, 0.1, 0.12]
    assert slept == looks
    assert b.clock.retry == pytest.approx(0.005) and b.clock.idle == 0


def test_a_stalled_loop_sends_the_participant_its_frame_late_and_skips_the_observers(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The participant's clock against the observers', on a clock of our own: a publish
    that stalls the loop for 50 ms (a full garbage collection took 32) skips the observers'
    frame that fell more than a period behind, but the participant's goes late, and its next
    ones go one per new tick (a tick every 10 ms) until they are back on the grid: none of
    its periods is lost, and none gets two frames at once."""
    clock = [100.0]
    seen = {"participant": -1, "seeing": -1}
    sent: dict[str, list[float]] = {"participant": [], "seeing": []}

    async def sleep_until(on: Any, when: float) -> None:
        clock[0] = when

    loop = SimpleNamespace(time=lambda: clock[0], call_soon=lambda f: f())
    monkeypatch.setattr(broadcast, "asyncio", SimpleNamespace(get_running_loop=lambda: loop))
    monkeypatch.setattr(broadcast, "sleep_until", sleep_until)
    b, _, _ = fan_out(scenario())  # 50 Hz: period 20 ms; retry 5 ms

    def publish(later: Any, participant: bool, seeing: bool) -> tuple[bool, bool]:
        if clock[0] > 100.2 + 1e-9:
            raise Stop
        k = math.floor(round((clock[0] - 100.0) / 0.01, 9))  # the newest tick: one per 10 ms
        fresh = []
        for role, due in (("participant", participant), ("seeing", seeing)):
            new = due and k > seen[role]
            if new:
                seen[role] = k
                sent[role].append(round(clock[0] - 100.0, 9))
            fresh.append(new)
        if len(sent["participant"]) == 3 and participant:
            clock[0] += 0.05  # the third frame's publish stalls the loop
        return fresh[0], fresh[1]

    monkeypatch.setattr(b, "_publish", publish)
    with pytest.raises(Stop):
        asyncio.run(b._run())
    # Frame 3 (due 0.06) ends at 0.11: frame 4 (0.08) is 30 ms late. The observers skip it
    # (more than a period) and take frame 5 (0.10) at once, then 6 at 0.12 and on.
    assert sent["seeing"] == [0.02, 0.04, 0.06, 0.11, 0.12, 0.14, 0.16, 0.18, 0.2]
    assert b.clock.late == 1
    # The participant: frame 4 at once with tick 11; frame 5 (0.10) waits for tick 12,
    # looking again every 5 ms (0.115, 0.12); frame 6 (0.12) for tick 13 (0.125, 0.13);
    # frame 7 (0.14) on time, with tick 14.
    assert sent["participant"] == [0.02, 0.04, 0.06, 0.11, 0.12, 0.13, 0.14, 0.16, 0.18, 0.2]
    assert b.participant_clock.late == 0 and b.participant_clock.idle == 0
    assert b.stats()["participant_unpublished"] == {"late": 0, "no_tick": 0}


def test_the_retry_is_half_a_tick_or_half_a_period_whichever_is_shorter() -> None:
    s = scenario()  # dt = 10 ms
    for rate, retry in [(50.0, 0.005), (240.0, 0.5 / 240)]:
        b = Broadcaster(Frames(s, 0.0), lambda: tick(s), lambda: (None, 0), rate=rate)
        assert b.clock.retry == pytest.approx(retry) and b.clock.period == pytest.approx(1 / rate)


def test_a_new_tick_with_no_one_watching_is_still_news() -> None:
    s = scenario()
    now = [tick(s, 0, -1)]
    b = Broadcaster(Frames(s, 0.0), lambda: now[0], lambda: (None, 0), rate=50.0)
    assert b.publish() is True and b.publish() is False
    now[0] = tick(s, 1, -1)
    assert b.publish() is True


def test_only_observers_frames_carry_the_links_on_the_wire_too() -> None:
    async def run() -> dict[str, dict[str, Any]]:
        s = scenario()
        b = Broadcaster(
            Frames(s, 0.0), lambda: tick(s), lambda: (None, 0), rate=50.0, links=lambda: LINKS_BLOCK
        )
        wires = {role: Wired() for role in ("participant", "observer")}
        for role, w in wires.items():
            b.clients.add(Client(role, Socket().send, Socket().close, wire=w))  # type: ignore[arg-type]
        b.publish()
        return {r: orjson.loads(payload(w.written[0])) for r, w in wires.items()}

    got = asyncio.run(run())
    assert got["observer"]["links"] == orjson.loads(
        orjson.dumps(LINKS_BLOCK, option=orjson.OPT_SERIALIZE_NUMPY)
    )
    assert "links" not in got["participant"]


def test_the_stats_count_the_periods_without_a_frame() -> None:
    s = scenario()
    b = Broadcaster(Frames(s, 0.0), lambda: tick(s), lambda: (None, 0), rate=50.0)
    b.clock.late, b.clock.idle = 3, 7
    stats = b.stats()
    assert stats["frames_unpublished"] == {"late": 3, "no_tick": 7}
    assert stats["frames_sent"] == 0


def test_frames_on_the_wire_are_counted_one_by_one_with_their_latency() -> None:
    async def run() -> tuple[Client, FrameStats]:
        wire, stats = Wired(), FrameStats()
        client = Client("observer", Socket().send, Socket().close, wire=wire)
        client.frame_stats = stats
        for k in range(3):
            client.offer_frame(f"f{k}", wire=b"F")
        wire.answer = False
        for k in range(2):
            client.offer_frame(f"g{k}", wire=b"G")
        return client, stats

    client, stats = asyncio.run(run())
    assert (client.frames_offered, client.frames_sent, client.frames_dropped) == (5, 3, 2)
    assert stats.latency.total == 3
    latency = stats.latency.quantile(1.0)
    assert latency is not None and latency < FRAME_LATENCY_BIN * 20  # encoded just before


def test_each_clocks_look_publishes_its_roles_frame_alone_and_the_observers_go_later(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``_publish`` for one role (the participant's clock looking again, or the observers'
    alone) sends that role's frame and not the other's; a tick each role showed already is
    not new to it; the observers' frame (with its links block) goes in the callback handed
    to ``later``, stamped with the encoding time, as through ``publish(later)``."""
    s = scenario()
    k = [5]
    monkeypatch.setattr(broadcast, "time", Ticking(0.001))
    b = Broadcaster(
        Frames(s, 0.0),
        lambda: Latest(k[0], tick(s).row, -1),
        lambda: (None, 0),
        rate=60.0,
        links=lambda: LINKS_BLOCK,
    )
    seen: list[tuple[str, int, bool, float | None]] = []
    roles: tuple[Role, ...] = ("participant", "observer")
    for role in roles:
        c = Client(role, Socket().send, Socket().close)

        def offer(text: str, at: float | None, wire: bytes | None = None, r: str = role) -> None:
            msg = orjson.loads(text)
            seen.append((r, msg["k"], "links" in msg, at))

        c.offer_frame = offer  # type: ignore[method-assign,assignment]
        b.clients.add(c)
    later: list[Callable[[], None]] = []
    assert b._publish(later.append, True, False) == (True, False)  # the participant's look
    assert [(r, kk) for r, kk, _, _ in seen] == [("participant", 5)] and not later
    assert b._publish(later.append, True, False) == (False, False)  # tick 5 again
    assert b._publish(later.append, False, True) == (False, True)  # the observers': new to them
    assert len(seen) == 1 and len(later) == 1
    later.pop()()
    who, kk, links, at = seen[-1]
    assert (who, kk, links) == ("observer", 5, True)  # every 6th frame at 60 Hz: this one
    assert at is not None and at == pytest.approx(100.0 + 0.001 * 2)  # its encoding's stamp
    k[0] = 6
    assert b.publish(later.append) is True  # both roles, the observers' later
    assert [(r, kk) for r, kk, _, _ in seen[-1:]] == [("participant", 6)] and len(later) == 1
    later.pop()()
    assert [(r, kk) for r, kk, _, _ in seen[-1:]] == [("observer", 6)]


def test_the_fanout_process_gets_a_roles_frame_only_when_a_client_of_it_is_adopted() -> None:
    s = scenario()
    b, _, now = fan_out(s)
    published: list[tuple[bytes, float]] = []
    part = Client("participant", Socket().send, Socket().close)
    direct = Client("observer", Socket().send, Socket().close)
    adopted = Client("observer", Socket().send, Socket().close)
    adopted.adopted = SimpleNamespace(send=lambda text: None, close=lambda code, why: None)
    b.clients |= {part, direct, adopted}
    now[0] = tick(s, 1, 4)
    b.publish()  # no publisher told yet: the adopted client's frame goes nowhere
    assert adopted.frames_offered == 0
    b.clients.discard(adopted)
    b.fanout = lambda wire, at: published.append((wire, at))
    now[0] = tick(s, 2, 5)
    b.publish()
    assert published == []  # nobody adopted: nothing for the fan-out process
    b.clients.add(adopted)
    now[0] = tick(s, 3, 6)
    b.publish()
    assert len(published) == 1 and b'"energy"' in published[0][0]  # the observers', once
    assert isinstance(published[0][1], float)  # with its encoding's stamp
    assert (part.frames_offered, direct.frames_offered, adopted.frames_offered) == (3, 3, 0)
