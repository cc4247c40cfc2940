"""Link schedules (server/links.py): each model's statistics over long runs, exact replay of
steps and traces, reproducibility and independence of the draws, and the human links."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from server import links
from server.links import CHUNK, JITTER_SPAN, LOST, UNSENT, LinkSpec, Schedule
from server.scenario import Scenario

DT = 0.01


def scenario(channel: dict[str, Any] | None = None, **tables: Any) -> Scenario:
    data: dict[str, Any] = {"sim": {"plant": "kinematic", "dt": DT, "seed": 7}}
    if channel is not None:
        data["channel"] = channel
    data.update(tables)
    return Scenario.parse(data)


def schedule(s: Scenario, start: int = 0, stream: links.Stream = "channel") -> Schedule:
    spec = {
        "channel": LinkSpec.for_channel,
        "display": LinkSpec.for_display,
        "commands": LinkSpec.for_commands,
    }[stream](s)
    return Schedule(spec, s.sim.dt, links.seed(s, stream), start=start)


def run(s: Scenario, ticks: int, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and within-tick times of ticks start .. start + ticks - 1, shape (ticks, L)."""
    sch = schedule(s, start)
    d, w = zip(*(sch.emit(k) for k in range(start, start + ticks)), strict=True)
    return np.array(d), np.array(w)


# -- what switches the layer on ----------------------------------------------------------


@pytest.mark.parametrize(
    "channel",
    [
        {"delay_model": "uniform", "delay_min": 0.1, "delay_max": 0.2},
        {"jitter": 0.01},
        {"loss": 0.1},
        {"send_every": 2},
        {"scaling": True},
        {"tdpa": True},
        {"loss": [0.0, 0.0, 0.0, 0.0, 0.0, 0.1]},
    ],
)
def test_each_key_that_activates_the_link_layer(channel: dict[str, Any]) -> None:
    assert links.active(scenario(channel).channel)


@pytest.mark.parametrize(
    "channel",
    [
        {},
        {"policy": "hold"},
        {"loss_burst": 3.0},
        {"delay_min": 0.1, "delay_max": 0.2, "delay_period": 2.0},
        {"delay_steps": [[0.0, 0.1]]},
    ],
)
def test_todays_scenarios_and_policy_alone_leave_it_off(channel: dict[str, Any]) -> None:
    assert not links.active(scenario(channel).channel)


def test_human_links_are_active_when_any_key_is_not_zero() -> None:
    assert not links.human_active(scenario().display)
    for key in ("delay", "jitter", "loss", "command_delay", "command_jitter", "command_loss"):
        assert links.human_active(scenario(display={key: 0.1}).display), key


def test_seeds_are_one_stream_each_of_the_scenarios_seed() -> None:
    s = scenario()
    got = {name: links.seed(s, name).entropy for name in ("channel", "display", "commands")}
    assert got == {name: [7, links.STREAMS[name]] for name in got}
    assert len(set(links.STREAMS.values())) == 3


# -- the spec ------------------------------------------------------------------------------


def test_a_channel_has_one_lane_per_half_edge_in_the_order_of_the_half_edges() -> None:
    s = scenario({"delay": [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], "loss": 0.1})
    spec = LinkSpec.for_channel(s)
    assert spec.lanes == 12
    assert spec.delay.tolist() == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6] * 2
    assert spec.max_ticks == 60


def test_max_ticks_counts_the_largest_delay_and_the_jitters_span() -> None:
    s = scenario(
        {
            "delay_model": ["uniform", "constant", "steps", "constant", "constant", "trace"],
            "delay": 0.2,
            "delay_min": 0.1,
            "delay_max": 0.7,
            "delay_steps": [[1.0, 0.9]],
            "trace": [[0.0, 0.3], [2.0, 0.4]],
            "jitter": [0.0, 0.0, 0.0, 0.0, 0.0, 0.2],
        }
    )
    spec = LinkSpec.for_channel(s)
    assert spec.longest.tolist() == [0.7, 0.2, 0.9, 0.2, 0.2, 0.4] * 2
    assert spec.max_ticks == round((0.4 + JITTER_SPAN * 0.2) / DT) == 120
    offsets, _ = run(s, 3 * CHUNK)
    assert offsets.max() <= spec.max_ticks
    assert LinkSpec.for_channel(scenario({"delay": 0.0, "loss": 0.1})).max_ticks == 1


def test_human_links_have_one_lane_each() -> None:
    s = scenario(display={"delay": 0.2, "command_delay": 0.05, "command_loss": 0.5})
    frames, commands = LinkSpec.for_display(s), LinkSpec.for_commands(s)
    assert (frames.lanes, commands.lanes) == (1, 1)
    assert (frames.max_ticks, commands.max_ticks) == (20, 5)
    frames_at, commands_at = schedule(s, stream="display"), schedule(s, stream="commands")
    d = np.array([frames_at.emit(k)[0][0] for k in range(1000)])
    assert (d == 20).all()
    c = np.array([commands_at.emit(k)[0][0] for k in range(20_000)])
    assert set(np.unique(c)) == {LOST, 5}
    assert abs((c == LOST).mean() - 0.5) < 0.02


def test_a_schedule_refuses_another_tick_period_and_negative_ticks() -> None:
    spec = LinkSpec.for_channel(scenario({"loss": 0.1}))
    seed = np.random.SeedSequence(1)
    with pytest.raises(
        ValueError, match=re.escape("dt: expected the spec's tick period 0.01, got 0.02")
    ):
        Schedule(spec, 0.02, seed)
    with pytest.raises(ValueError, match="start: expected a tick >= 0, got -1"):
        Schedule(spec, DT, seed, start=-1)
    with pytest.raises(ValueError, match="k: expected a tick >= 0, got -3"):
        Schedule(spec, DT, seed).emit(-3)


# -- reproducibility -----------------------------------------------------------------------

BUSY = {
    "delay_model": ["uniform", "random-walk", "steps", "trace", "constant", "uniform"],
    "delay": 0.3,
    "delay_min": 0.1,
    "delay_max": 0.6,
    "delay_period": 0.37,
    "delay_steps": [[0.0, 0.2], [5.0, 0.5], [20.0, 0.1]],
    "trace": [[1.0, 0.25], [13.3, 0.45]],
    "jitter": 0.03,
    "loss": 0.2,
    "loss_burst": [1.0, 3.0, 1.0, 7.5, 3.0, 1.5],
    "send_every": [1, 1, 3, 1, 2, 1],
}


def test_the_same_seed_gives_the_same_schedule_and_another_seed_another() -> None:
    s = scenario(BUSY)
    a, wa = run(s, 2 * CHUNK + 5)
    b, wb = run(s, 2 * CHUNK + 5)
    assert np.array_equal(a, b) and np.array_equal(wa, wb)
    other = Scenario.parse({**s.model_dump(), "sim": {**s.sim.model_dump(), "seed": 8}})
    c, _ = run(other, 2 * CHUNK + 5)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("start", [1, CHUNK - 1, CHUNK, 3 * CHUNK + 17, 40 * CHUNK + 3])
def test_a_schedule_from_any_tick_gives_what_one_from_zero_gives(start: int) -> None:
    s = scenario(BUSY)
    ticks = 2 * CHUNK
    whole, within = run(s, start + ticks)
    late, late_within = run(s, ticks, start=start)
    assert np.array_equal(whole[start:], late)
    assert np.array_equal(within[start:], late_within)


def test_any_call_pattern_gives_the_same_answers() -> None:
    s = scenario(BUSY)
    whole, _ = run(s, 6 * CHUNK)
    sch = schedule(s)
    rng = np.random.default_rng(3)
    for k in rng.integers(0, 6 * CHUNK, 300):
        assert np.array_equal(sch.emit(int(k))[0], whole[k]), k


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
@pytest.mark.parametrize(
    "channel",
    [
        {"loss": 0.2, "loss_burst": 3.0},  # static offsets, losses marked in them
        {"jitter": 0.01, "delay": 0.3},  # the compiled loop writes both arrays
        {"delay_model": "uniform", "delay_min": 0.1, "delay_max": 0.6},
        {"delay_model": "steps", "delay_steps": [[0.0, 0.2], [5.0, 0.5]], "loss": 0.1},
        BUSY,
    ],
)
def test_a_chunks_arrays_are_written_again_only_when_no_view_of_them_lives(
    kernel: str, channel: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A schedule writes the next chunk into the arrays of the chunk before the last when
    nothing else holds them: a view kept of a chunk's rows keeps its values (its arrays are
    not written again), and every chunk's answers are a fresh schedule's."""
    if kernel == "numba":
        pytest.importorskip("numba")
    monkeypatch.setenv(links.arrivalkernel.KERNEL_ENV, kernel)
    s = scenario(channel)
    want_d, want_w = run(s, 6 * CHUNK)
    sch = schedule(s)
    kept_d, kept_w = sch.emit(3)  # views of chunk 0, kept to the end
    at_first = kept_d.copy(), kept_w.copy()
    ids = []
    for c in range(6):
        for k in (c * CHUNK, c * CHUNK + 517, (c + 1) * CHUNK - 1):
            d, w = sch.emit(k)
            assert d.dtype == np.int64 and w.dtype == np.float64
            assert d.tobytes() == want_d[k].tobytes() and w.tobytes() == want_w[k].tobytes()
        del d, w
        ids.append((id(sch._offsets), id(sch._within)))
    assert kept_d.tobytes() == at_first[0].tobytes()
    assert kept_w.tobytes() == at_first[1].tobytes()
    assert ids[2][0] != ids[0][0] and ids[2][1] != ids[0][1]  # chunk 0's, held by the views
    if kernel == "numba" or sch._static:  # (numpy's passes make new offsets)
        assert ids[5][0] == ids[3][0] and ids[4][0] != ids[3][0]  # two arrays in turn, once free
    if not sch._static and (kernel == "numba" or channel.get("delay_model") == "steps"):
        # the times too: the loops' draws, or the delays put into them (numpy draws its
        # jitter and its uniforms into new arrays)
        assert ids[5][1] == ids[3][1] and ids[4][1] != ids[3][1]
    with pytest.raises(ValueError):  # written again, and read-only again
        sch.emit(5 * CHUNK)[0][0] = 3


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
@pytest.mark.parametrize(
    "channel",
    [
        {"loss": 0.2, "loss_burst": 3.0},  # static: the offsets alone
        {"jitter": 0.01, "delay": 0.3},
        {"delay_model": "uniform", "delay_min": 0.1, "delay_max": 0.6},
        {"delay_model": "steps", "delay_steps": [[0.0, 0.2], [5.0, 0.5]]},
    ],
)
def test_a_large_schedule_makes_its_second_chunks_arrays_when_built(
    kernel: str, channel: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """From PREFAULT_VALUES numbers a chunk array on, a schedule writes the arrays of its
    second chunk when it is built (their pages then, not in the trial's 1025th tick), and
    its chunks are the same numbers as without; below, it makes none."""
    if kernel == "numba":
        pytest.importorskip("numba")
    monkeypatch.setenv(links.arrivalkernel.KERNEL_ENV, kernel)
    s = scenario(channel)
    want_d, want_w = run(s, 3 * CHUNK)
    small = schedule(s)  # 12 lanes: below PREFAULT_VALUES
    assert small._older[0] is None or small._older[0].size == 0
    monkeypatch.setattr(links, "PREFAULT_VALUES", CHUNK * 12)
    sch = schedule(s)
    made = sch._older
    assert made[0].shape == (CHUNK, 12) and made[0].dtype == np.int64
    assert (made[1] is None) == sch._static
    if made[1] is not None:
        assert made[1].shape == (CHUNK, 12) and made[1].dtype == np.float64
    ids = id(made[0]), id(made[1])
    del made
    for k in range(0, 3 * CHUNK, 97):
        d, w = sch.emit(k)
        assert d.tobytes() == want_d[k].tobytes() and w.tobytes() == want_w[k].tobytes()
        if k // CHUNK == 1 and (kernel == "numba" or sch._static):
            assert id(sch._offsets) == ids[0]  # the arrays made when it was built
            if not sch._static:  # the compiled draws write the times into theirs too
                assert id(sch._within) == ids[1]
        del d, w


def test_emit_gives_read_only_views() -> None:
    d, w = schedule(scenario(BUSY)).emit(0)
    with pytest.raises(ValueError):
        d[0] = 3
    with pytest.raises(ValueError):
        w[0] = 0.0


# -- send_every ----------------------------------------------------------------------------


def test_send_every_sends_exactly_on_its_ticks_and_unsent_beats_lost() -> None:
    s = scenario({"send_every": [1, 2, 3, 7, 1000, 1], "loss": 0.5, "delay": 0.2})
    offsets, _ = run(s, 3 * CHUNK)
    ks = np.arange(3 * CHUNK)[:, None]
    every = np.array([1, 2, 3, 7, 1000, 1] * 2)
    assert np.array_equal(offsets == UNSENT, ks % every != 0)
    assert set(np.unique(offsets[ks % every == 0])) == {LOST, 20}


# -- statistics over long runs -----------------------------------------------------------


def bursts(lost: np.ndarray) -> np.ndarray:
    """The lengths of the runs of True in each column of ``lost`` (shape (N, L)), all
    columns together; runs cut by the ends are left out."""
    out: list[np.ndarray] = []
    for col in lost.T:
        edges = np.flatnonzero(np.diff(col.astype(np.int8)))
        starts, ends = edges[col[edges + 1]] + 1, edges[~col[edges + 1]] + 1
        if len(ends) and len(starts) and ends[0] < starts[0]:
            ends = ends[1:]
        m = min(len(starts), len(ends))
        out.append(ends[:m] - starts[:m])
    return np.concatenate(out)


def sent_losses(s: Scenario, ticks: int) -> np.ndarray:
    """Whether each sent message was lost, per lane, shape (messages, L)."""
    offsets, _ = run(s, ticks)
    every = np.array(s.edge_values(s.channel.send_every) * 2)
    assert (every == every[0]).all()
    return offsets[:: every[0]] == LOST


def test_independent_losses_have_the_rate_and_no_memory() -> None:
    lost = sent_losses(scenario({"loss": 0.2}), 20_000)  # 240,000 messages
    n, k = lost.size, int(lost.sum())
    assert stats.binomtest(k, n, 0.2).pvalue > 1e-3
    # No memory: a loss is as likely after a loss as after a delivery.
    before, after = lost[:-1].ravel(), lost[1:].ravel()
    table = [[np.sum(~before & ~after), np.sum(~before & after)]]
    table.append([np.sum(before & ~after), np.sum(before & after)])
    assert stats.chi2_contingency(table).pvalue > 1e-3
    # Runs of independent losses are geometric: mean 1 / (1 - loss).
    assert abs(bursts(lost).mean() - 1 / 0.8) < 0.01


@pytest.mark.parametrize(
    ("loss", "burst", "every"),
    [(0.2, 3.0, 1), (0.05, 8.0, 1), (0.2, 4.0, 3), (0.5, 1.5, 1), (0.4, 1.2, 1), (0.4, 1.2, 2)],
)
def test_bursty_losses_have_the_rate_and_the_mean_burst(
    loss: float, burst: float, every: int
) -> None:
    s = scenario({"loss": loss, "loss_burst": burst, "send_every": every})
    lost = sent_losses(s, 60_000 * every)  # 720,000 messages
    # The chain's samples are correlated: the rate's variance grows by (1 + lam)/(1 - lam).
    b = 1 / burst
    a = loss * b / (1 - loss)
    lam = 1 - a - b
    sd = np.sqrt(loss * (1 - loss) / lost.size * (1 + lam) / (1 - lam))
    assert abs(lost.mean() - loss) < 4 * sd
    runs = bursts(lost)
    assert abs(runs.mean() - burst) < 4 * np.sqrt(burst * (burst - 1) / len(runs)) + 1e-9
    # Bursts are geometric with mean burst: P(length = m) = b (1 - b)^(m - 1).
    top = 6
    observed = [np.sum(runs == m) for m in range(1, top)] + [np.sum(runs >= top)]
    p = [b * (1 - b) ** (m - 1) for m in range(1, top)] + [(1 - b) ** (top - 1)]
    assert stats.chisquare(observed, np.array(p) * len(runs)).pvalue > 1e-3


def arrival(offsets: np.ndarray, within: np.ndarray) -> np.ndarray:
    """(T + J) of each message (s), from its offset and its time within the arrival tick."""
    return (offsets - 0.5) * DT + within


def test_uniform_delays_are_uniform_between_their_bounds() -> None:
    s = scenario({"delay_model": "uniform", "delay_min": 0.1, "delay_max": 0.35, "delay": 1})
    offsets, within = run(s, 20_000)
    t = arrival(offsets, within).ravel()
    assert t.min() >= 0.1 - 1e-12 and t.max() < 0.35 + 1e-12
    assert offsets.min() == 10 and offsets.max() == 35
    assert stats.kstest(t, "uniform", args=(0.1, 0.25)).pvalue > 1e-3
    # Independent from message to message.
    assert abs(stats.pearsonr(t[:-12], t[12:]).statistic) < 0.01


@pytest.mark.parametrize("kernel", ["numpy", "numba"])
@pytest.mark.parametrize("jitter", [0.0, 0.01])
def test_uniform_lanes_beside_constant_ones_each_keep_their_own_delay(
    kernel: str, jitter: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Uniform lanes among constant ones are drawn between their bounds, the constant
    lanes keep their delay (both plus the jitter when there is one), by either kernel."""
    if kernel == "numba":
        pytest.importorskip("numba")
    monkeypatch.setenv(links.arrivalkernel.KERNEL_ENV, kernel)
    models = ["uniform", "constant"] * 3
    channel = {"delay_model": models, "delay_min": 0.1, "delay_max": 0.6, "delay": 0.3}
    s = scenario({**channel, "jitter": jitter})
    lanes = np.array([m == "uniform" for m in LinkSpec.for_channel(s).model])
    assert lanes.any() and not lanes.all()
    offsets, within = run(s, 3 * CHUNK)
    t = arrival(offsets, within)
    drawn, kept = t[:, lanes].ravel(), t[:, ~lanes].ravel()
    assert drawn.min() < 0.15 and drawn.max() > 0.55  # spread over [0.1, 0.6]
    assert abs(drawn.mean() - 0.35) < 0.01
    assert abs(kept.mean() - 0.3) < 1e-3 and kept.std() <= jitter + 1e-9


def test_a_random_walk_stays_in_its_bounds_starts_at_delay_and_is_linear_between_knots() -> None:
    period = 0.2
    s = scenario(
        {
            "delay_model": "random-walk",
            "delay_min": 0.1,
            "delay_max": 0.6,
            "delay": 0.5,
            "delay_walk": 0.1,
            "delay_period": period,
        }
    )
    offsets, within = run(s, 100_000)
    t = arrival(offsets, within)
    assert t.min() >= 0.1 - 1e-12 and t.max() <= 0.6 + 1e-12
    assert np.allclose(t[0], 0.5)
    for start in (0.15, 0.2, 0.35, 0.6):
        moved = scenario({**s.channel.model_dump(), "delay": start})
        first, first_within = run(moved, 1)
        assert np.allclose(arrival(first, first_within), start), start
    knots = t[:: round(period / DT)]
    # Between knots, T is the straight line (the midpoints are the knots' means).
    mid = t[round(period / DT) // 2 :: round(period / DT)][: len(knots) - 1]
    assert np.allclose(mid, (knots[:-1] + knots[1:]) / 2, atol=1e-12)
    # It wanders over the whole band, and reflects at both ends.
    assert knots.min() < 0.12 and knots.max() > 0.58


def test_a_random_walks_steps_have_the_std_it_was_given() -> None:
    # Bounds far away: the steps are the free walk's, N(0, walk^2) per knot.
    s = scenario(
        {
            "delay_model": "random-walk",
            "delay_min": 0.0,
            "delay_max": 1000.0,
            "delay": 500.0,
            "delay_walk": 0.05,
            "delay_period": 0.01,
        },
        sim={"plant": "kinematic", "dt": DT, "seed": 7, "duration": 1000.0},
    )
    offsets, within = run(s, 40_000)
    t = arrival(offsets, within)
    steps = np.diff(t, axis=0).ravel()
    assert abs(steps.std() / 0.05 - 1) < 0.01
    assert abs(steps).max() < 7 * 0.05  # no jump where one block of knots meets the next
    # Over 1000 knots (blocks of 256 and their sums) the walk spreads as sqrt(1000) steps.
    far = (t[1000::1000] - t[:-1000:1000]).ravel()
    assert abs(np.sqrt(np.mean(far**2)) / (0.05 * np.sqrt(1000)) - 1) < 0.15
    assert abs(steps.mean()) < 4 * 0.05 / np.sqrt(len(steps))
    assert stats.normaltest(steps[:5000]).pvalue > 1e-3


def test_the_default_walk_step_is_a_quarter_of_the_band() -> None:
    s = scenario({"delay_model": "random-walk", "delay_min": 0.2, "delay_max": 1.0})
    assert LinkSpec.for_channel(s).delay_walk.tolist() == [0.2] * 12


TRUNCATED = stats.truncnorm(-JITTER_SPAN, JITTER_SPAN)


def test_jitter_has_its_std_and_is_truncated() -> None:
    s = scenario({"delay": 1.0, "jitter": 0.02})
    offsets, within = run(s, 20_000)
    j = (arrival(offsets, within) - 1.0).ravel()
    assert abs(j.std() / (0.02 * TRUNCATED.std()) - 1) < 0.01
    assert abs(j).max() <= JITTER_SPAN * 0.02 + 1e-12
    assert stats.kstest(j / 0.02, TRUNCATED.cdf).pvalue > 1e-3


def order(offsets: np.ndarray, within: np.ndarray) -> np.ndarray:
    """Whether each lane's messages arrive in the order they were sent, shape (L,)."""
    ks = np.arange(len(offsets))[:, None]
    key = (ks + offsets) + within / DT
    sent = offsets >= 1
    return np.array(
        [bool((np.diff(key[sent[:, h], h]) > 0).all()) for h in range(offsets.shape[1])]
    )


def test_jitter_reorders_messages_and_nothing_else_does() -> None:
    offsets, within = run(scenario({"delay": 0.3, "jitter": 0.02}), 5_000)
    assert not order(offsets, within).any()
    calm = scenario({"delay": [0.0, 0.3, 0.5, 1.0, 0.2, 0.01], "loss": 0.3, "send_every": 2})
    offsets, within = run(calm, 5_000)
    assert order(offsets, within).all()


def test_steps_are_replayed_exactly() -> None:
    steps = [[0.5, 0.2], [1.234, 0.9], [3.0, 0.05], [7.77, 0.333]]
    s = scenario({"delay_model": "steps", "delay": 0.4, "delay_steps": steps})
    offsets, within = run(s, 1_000)
    t = np.arange(1_000) * DT
    expected = np.full(1_000, 0.4)
    for t0, value in steps:
        expected[t >= t0] = value
    assert np.array_equal(offsets, np.repeat(np.rint(expected / DT)[:, None], 12, axis=1))
    assert np.allclose(arrival(offsets, within), expected[:, None])


def test_per_edge_steps_apply_to_their_own_edge() -> None:
    steps = [[[0.0, 0.1]], [[0.0, 0.2]], [[0.0, 0.3]], [[0.0, 0.4]], [[0.0, 0.5]], [[1.0, 0.6]]]
    steps[0] = [[0.0, 0.1], [0.5, 0.9], [2.0, 0.1]]
    s = scenario({"delay_model": "steps", "delay": 0.05, "delay_steps": steps})
    offsets, _ = run(s, 200)
    assert offsets[0].tolist() == [10, 20, 30, 40, 50, 5] * 2
    assert offsets[150].tolist() == [90, 20, 30, 40, 50, 60] * 2
    assert offsets[199].tolist() == [90, 20, 30, 40, 50, 60] * 2


def test_a_trace_is_replayed_exactly() -> None:
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.001, 0.05, 2_000))
    delays = rng.uniform(0.0, 0.8, 2_000)
    rows = [[float(a), float(b)] for a, b in zip(t, delays, strict=True)]
    s = scenario({"delay_model": "trace", "delay": 0.25, "trace": rows})
    ticks = int(t[-1] / DT) + 100
    offsets, _ = run(s, ticks)
    sigma = np.arange(ticks) * DT
    at = np.searchsorted(t, sigma, side="right") - 1
    expected = np.where(at >= 0, delays[np.maximum(at, 0)], 0.25)
    want = np.maximum(1, np.rint(expected / DT)).astype(np.int64)
    assert np.array_equal(offsets, np.repeat(want[:, None], 12, axis=1))


def test_a_per_edge_trace_names_its_edges_either_way_round() -> None:
    rows = [[0.0, "1-2", 0.1], [0.0, "3-2", 0.2], [0.5, "1-2", 0.3]]
    rows += [[0.0, f"{i}-{i % 6 + 1}", 0.05 * i] for i in range(3, 7)]
    s = scenario({"delay_model": "trace", "trace": rows})
    offsets, _ = run(s, 100)
    assert offsets[0].tolist() == [10, 20, 15, 20, 25, 30] * 2
    assert offsets[60].tolist() == [30, 20, 15, 20, 25, 30] * 2


def test_delays_below_half_a_tick_still_take_one() -> None:
    offsets, within = run(scenario({"delay": 0.0, "loss": 0.1}), 100)
    assert set(np.unique(offsets)) == {LOST, 1}
    assert (within == 0).all()


# -- independence of the draws -------------------------------------------------------------


def test_changing_the_jitter_leaves_the_losses_and_the_delays_alone() -> None:
    base = {"delay_model": "uniform", "delay_min": 0.1, "delay_max": 0.5, "loss": 0.3}
    a, _ = run(scenario({**base, "loss_burst": 2.0, "jitter": 0.01}), 3_000)
    b, _ = run(scenario({**base, "loss_burst": 2.0, "jitter": 0.05}), 3_000)
    assert np.array_equal(a == LOST, b == LOST)
    c, wc = run(scenario({**base, "loss": 0.0}), 3_000)
    d, wd = run(scenario({**base, "loss": 0.0, "jitter": 0.0, "send_every": 2}), 3_000)
    sent = d != UNSENT
    assert np.array_equal(c[sent], d[sent]) and np.array_equal(wc[sent], wd[sent])


def test_changing_the_delay_leaves_the_jitter_and_the_losses_alone() -> None:
    a, wa = run(scenario({"delay": 0.5, "jitter": 0.02, "loss": 0.2}), 3_000)
    b, wb = run(scenario({"delay": 1.0, "jitter": 0.02, "loss": 0.2}), 3_000)
    assert np.array_equal(a == LOST, b == LOST)
    kept = a != LOST
    assert np.allclose(arrival(a, wa)[kept] - 0.5, arrival(b, wb)[kept] - 1.0)


def test_a_higher_loss_loses_what_a_lower_one_lost_and_more() -> None:
    a, _ = run(scenario({"loss": 0.1}), 3_000)
    b, _ = run(scenario({"loss": 0.3}), 3_000)
    assert ((a == LOST) <= (b == LOST)).all() and (b == LOST).sum() > (a == LOST).sum()


# -- properties over random links ----------------------------------------------------------

FEW = settings(max_examples=25, deadline=None, derandomize=True, database=None)


@st.composite
def channels(draw: st.DrawFn) -> dict[str, Any]:
    """A random [channel] of the six-robot ring: per-edge models, jitter, loss, bursts."""
    models = draw(
        st.lists(
            st.sampled_from(["constant", "uniform", "steps", "random-walk", "trace"]),
            min_size=6,
            max_size=6,
        )
    )
    lo = draw(st.floats(0.0, 0.3))
    hi = lo + draw(st.floats(0.0, 0.5))
    times = sorted(set(draw(st.lists(st.floats(0.0, 30.0), min_size=1, max_size=5))))
    rows = [[t, draw(st.floats(0.0, 0.8))] for t in times]
    loss = draw(st.floats(0.0, 0.6))
    burst = draw(st.sampled_from([1.0, 2.0, 5.0]))
    burst = max(burst, loss / (1 - loss)) if burst > 1 else burst
    return {
        "delay_model": models,
        "delay": (lo + hi) / 2,
        "delay_min": lo,
        "delay_max": hi,
        "delay_period": draw(st.sampled_from([0.01, 0.13, 1.0])),
        "delay_steps": rows,
        "trace": rows,
        "jitter": draw(st.sampled_from([0.0, 0.003, 0.05])),
        "loss": loss,
        "loss_burst": burst,
        "send_every": draw(st.sampled_from([1, 2, 5])),
    }


@FEW
@given(channels(), st.integers(0, 2**32), st.integers(0, 5_000), st.integers(1, 3_000))
def test_any_link_gives_valid_offsets_whatever_tick_it_starts_from(
    channel: dict[str, Any], seed: int, start: int, ticks: int
) -> None:
    s = Scenario.parse({"sim": {"plant": "kinematic", "dt": DT, "seed": seed}, "channel": channel})
    spec = LinkSpec.for_channel(s)
    whole, within = run(s, start + ticks)
    late, late_within = run(s, ticks, start=start)
    assert np.array_equal(whole[start:], late) and np.array_equal(within[start:], late_within)
    sent = (whole != LOST) & (whole != UNSENT)
    assert (whole[sent] >= 1).all() and (whole[sent] <= spec.max_ticks).all()
    assert ((within >= 0) & (within < DT)).all()
    every = np.array(s.edge_values(s.channel.send_every) * 2)
    assert np.array_equal(whole == UNSENT, np.arange(start + ticks)[:, None] % every != 0)


# -- corners -------------------------------------------------------------------------------


def test_chunks_shrink_for_many_lanes_to_a_power_of_two() -> None:
    lanes = (0, 1, 12, 2000, 2048, 2049, 4096, 100_000, 10**7)
    assert [links.chunk_ticks(n) for n in lanes] == [1024] * 5 + [512, 512, 16, 16]


def test_unused_bounds_are_the_nominal_delay() -> None:
    s = scenario(
        {
            "delay_model": ["uniform", "constant", "random-walk", "steps", "trace", "constant"],
            "delay": [0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
            "delay_min": 0.1,
            "delay_max": 0.9,
            "delay_walk": 0.05,
            "delay_steps": [[0.0, 0.2]],
            "trace": [[0.0, 0.25]],
        }
    )
    spec = LinkSpec.for_channel(s)
    assert spec.delay_min.tolist() == [0.1, 0.4, 0.1, 0.6, 0.7, 0.8] * 2
    assert spec.delay_max.tolist() == [0.9, 0.4, 0.9, 0.6, 0.7, 0.8] * 2
    assert spec.delay_walk.tolist() == [0.0, 0.0, 0.05, 0.0, 0.0, 0.0] * 2
    assert spec.model == ("uniform", "constant", "random-walk", "steps", "trace", "constant") * 2
    assert [t.shape for t in spec.table] == [(0, 2)] * 3 + [(1, 2), (1, 2), (0, 2)] * 1 + (
        [(0, 2)] * 3 + [(1, 2), (1, 2), (0, 2)]
    )
    # The longest delay of a table counts the nominal delay before its first row.
    assert spec.longest.tolist() == [0.9, 0.4, 0.9, 0.6, 0.7, 0.8] * 2


def test_before_the_first_step_each_edge_has_its_own_delay() -> None:
    delays = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    s = scenario({"delay_model": "steps", "delay": delays, "delay_steps": [[1.0, 0.05]]})
    offsets, _ = run(s, 200)
    assert offsets[99].tolist() == [10, 20, 30, 40, 50, 60] * 2
    assert offsets[100].tolist() == [5] * 12


def test_a_walk_between_equal_bounds_stays_put() -> None:
    s = scenario({"delay_model": "random-walk", "delay_min": 0.3, "delay_max": 0.3, "delay": 0.3})
    offsets, within = run(s, 3_000)
    assert np.allclose(arrival(offsets, within), 0.3)


def test_robots_without_edges_have_no_lanes() -> None:
    s = Scenario.parse({"robots": {"count": 1, "accessible": [1]}, "sim": {"plant": "kinematic"}})
    spec = LinkSpec.for_channel(s)
    assert (spec.lanes, spec.max_ticks) == (0, 1)
    d, w = Schedule(spec, s.sim.dt, links.seed(s, "channel")).emit(5)
    assert d.shape == w.shape == (0,)


LONG = {
    "delay_model": ["random-walk"] * 3 + ["constant"] * 3,
    "delay_min": 0.1,
    "delay_max": 0.4,
    "delay": 0.2,
    "delay_period": 0.01,
    "loss": [0.3, 0.3, 0.5, 0.3, 0.2, 0.0],
    "loss_burst": [400.0, 3.0, 1.5, 2000.0, 1.0, 1.0],
    "send_every": [1, 2000, 3, 1, 1, 5],
}


@pytest.mark.parametrize("start", [5 * CHUNK, 20 * CHUNK + 1, 70 * CHUNK + 9])
def test_long_bursts_rare_messages_and_far_walks_start_anywhere(start: int) -> None:
    # Bursts far longer than a chunk (the chain's last fresh draw lies chunks back), a
    # message every 2000 ticks (chunks that send nothing), and walks past 64 blocks of knots.
    s = scenario(LONG, sim={"plant": "kinematic", "dt": DT, "seed": 11, "duration": 1000.0})
    ticks = 2 * CHUNK
    whole, within = run(s, start + ticks)
    late, late_within = run(s, ticks, start=start)
    assert np.array_equal(whole[start:], late)
    assert np.array_equal(within[start:], late_within)
    assert (whole[:, [0, 3]] == LOST).any() and (whole[:, [0, 3]] != LOST).any()


def test_the_human_links_specs_are_one_constant_lane() -> None:
    s = scenario(display={"delay": 0.2, "jitter": 0.01, "loss": 0.3, "command_delay": 0.05})
    frames = LinkSpec.for_display(s)
    assert frames.model == ("constant",)
    assert [frames.delay.tolist(), frames.jitter.tolist(), frames.loss.tolist()] == [
        [0.2],
        [0.01],
        [0.3],
    ]
    assert frames.delay_min.tolist() == frames.delay_max.tolist() == [0.2]
    assert frames.delay_walk.tolist() == [0.0] and frames.delay_period.tolist() == [1.0]
    assert frames.loss_burst.tolist() == [1.0] and frames.send_every.tolist() == [1]
    assert [t.shape for t in frames.table] == [(0, 2)]
    sch = schedule(s, stream="display")
    got = np.array([sch.emit(k)[0][0] for k in range(20_000)])
    assert abs((got == LOST).mean() - 0.3) < 0.02
    commands = LinkSpec.for_commands(s)
    assert commands.delay.tolist() == [0.05] and commands.loss.tolist() == [0.0]


def test_mixed_models_leave_the_other_lanes_alone() -> None:
    models = ["uniform", "constant", "uniform", "constant", "constant", "constant"]
    s = scenario({"delay_model": models, "delay": 0.2, "delay_min": 0.5, "delay_max": 0.9})
    offsets, _ = run(s, 500)
    constant = np.array([m == "constant" for m in models] * 2)
    assert (offsets[:, constant] == 20).all()
    assert (offsets[:, ~constant] >= 50).all() and (offsets[:, ~constant] <= 90).all()


def test_parse_edge_takes_two_ids_joined_by_a_dash() -> None:
    assert links.parse_edge(" 12 - 3 ") == (12, 3)
    for bad in ("1-x", "x-2", "12", "1-2-3", "-2", "a"):
        with pytest.raises(ValueError) as exc:
            links.parse_edge(bad)
        assert str(exc.value) == f"an edge is written 'i-j' with 1-based robot ids, got {bad!r}"


@pytest.mark.parametrize(("loss", "burst"), [(0.4, 1.2), (0.3, 5.0)])
def test_the_chain_steps_alike_inside_a_chunk_and_across_chunks(loss: float, burst: float) -> None:
    # A chunk picks up the state of the one before it: its transition probabilities
    # at chunk boundaries are the chain's, P(bad -> bad) = 1 - b and P(good -> bad) = a.
    data = {
        "field": {"width": 30.0, "height": 30.0},
        "reference": {"position": [1.0, 1.0]},
        "robots": {"count": 60, "initial": [15.0, 15.0]},
        "sim": {"plant": "kinematic", "dt": DT, "seed": 3},
        "channel": {"loss": loss, "loss_burst": burst},
    }
    s = Scenario.parse(data)
    sch = schedule(s)
    size = sch.chunk
    assert size == 1024
    chunks = 60
    lost = np.array([sch.emit(k)[0] == LOST for k in range(chunks * size)])
    before, after = lost[size - 1 : -1 : size], lost[size::size]
    b = 1 / burst
    a = loss * b / (1 - loss)
    for prior, p in ((before, 1 - b), (~before, a)):
        n = int(prior.sum())
        k = int((after & prior).sum())
        assert stats.binomtest(k, n, p).pvalue > 1e-3, (n, k, p)


def test_the_time_within_the_tick_is_where_the_message_lands() -> None:
    # A constant delay of 0.3 s lands in the middle of its arrival tick's window.
    offsets, within = run(scenario({"delay": 0.3, "loss": 0.1}), 50)
    assert np.allclose(within, 0.005) and (offsets[offsets != LOST] == 30).all()
    # A delay of exactly 2.5 ticks rounds to 2 (halves to even) and lands at the very end
    # of the window, still inside [0, h).
    for channel in (
        {"delay": 0.625, "loss": 0.1},
        {"delay_model": "steps", "delay_steps": [[0.0, 0.625]]},
    ):
        s = Scenario.parse({"sim": {"plant": "kinematic", "dt": 0.25}, "channel": channel})
        sch = Schedule(LinkSpec.for_channel(s), 0.25, links.seed(s, "channel"))
        d, w = sch.emit(0)
        assert (d[d != LOST] == 2).all()
        assert (w < 0.25).all() and (w > 0.2499).all(), channel


def test_the_chain_starts_in_its_stationary_state() -> None:
    bad = 0
    for seed in range(400):
        s = scenario({"loss": 0.3, "loss_burst": 50.0}, sim={"plant": "kinematic", "seed": seed})
        bad += int(
            (
                Schedule(LinkSpec.for_channel(s), DT, links.seed(s, "channel")).emit(0)[0] == LOST
            ).sum()
        )
    assert stats.binomtest(bad, 400 * 12, 0.3).pvalue > 1e-3


def test_a_block_is_emit_tick_by_tick_across_chunks() -> None:
    s = scenario({"jitter": 0.02, "loss": 0.2, "loss_burst": 3.0, "send_every": 2})
    ahead, ticks = schedule(s), schedule(s)
    off, within = ahead.block(CHUNK - 5, 12)
    assert off.shape == within.shape == (12, 12)
    for i in range(12):
        o, w = ticks.emit(CHUNK - 5 + i)
        assert off[i].tolist() == o.tolist()
        assert within[i].tolist() == w.tolist()
    off2, _ = ahead.block(3, 1)
    assert off2[0].tolist() == ticks.emit(3)[0].tolist()
    with pytest.raises(ValueError, match="expected a tick >= 0 and >= 1 ticks, got -1, 3"):
        ahead.block(-1, 3)
    with pytest.raises(ValueError, match="got 0, 0"):
        ahead.block(0, 0)
